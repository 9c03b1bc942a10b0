# spectro on the robot PC: the Ocean Insight spectrometer over USB (docs/hardware.md, step 4).
# Start: drs-spectro --config deploy/cell/spectro.yaml --zenoh-config deploy/cell/zenoh-robot-pc.json5
backend: seabreeze
integration_time_us: 20000     # MEASURE: white tile at ~80 % of full scale
discard_after_change: 2        # stale exposures after an integration change
seabreeze:
  backend: cseabreeze          # or pyseabreeze (pure Python over pyusb/libusb)
  serial: ''                   # the device's serial (empty: the first one found)
  lamp_on_open: true
  strobe_period_us: 0
