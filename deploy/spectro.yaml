# spectro service (services/spectro/config.py: SpectroConfig). Values mirror the defaults.
# Override one with --set, e.g. --set backend=seabreeze --set recording.path=/tmp/s.mcap
backend: sim                 # sim (forward model fed by drs/sim/truth) | seabreeze (real device)
rate_hz: 20.0                # spectra per second of robot time
integration_time_us: 20000
discard_after_change: 2      # readings dropped after setting the integration time (stale exposures)
status_stale_s: 1.0          # servo status older than this (robot time): stage "unknown"
clock_reset_s: 1.0           # a stamp this far behind the robot clock = simulation reset
poll_s: 0.005                # wait for robot state per loop turn (wall time, pacing only)

sim:
  seed: 0                    # spatial fields of the samples, fixed pattern, noise
  model: SIM-FLAME-S
  serial: SIM0001
  pixels: 2048               # Flame-S (REFERENCE.md)
  wavelength_coeffs_nm: [339.5, 0.3798, -2.8e-05]   # lambda(p) = c0 + c1 p + c2 p^2
  resolution_fwhm_nm: 1.8
  electric_dark_first: 6     # masked pixels 6-21 (Flame-S)
  electric_dark_last: 21
  offset_counts: 1500.0
  offset_pattern_sigma_counts: 10.0
  gain_counts_per_e: 0.8
  read_noise_counts: 25.0
  dark_current_e_per_s: 2000.0
  max_counts: 65535.0
  min_integration_time_us: 1000
  max_integration_time_us: 655000000
  white_peak_counts: 48000.0          # brightest white pixel above offset at the reference time (assumption)
  reference_integration_time_us: 20000
  lamp_temperature_k: 2960.0          # halogen grey body (assumption, REFERENCE.md)
  response_centre_nm: 600.0           # fibre/grating/detector response (assumption)
  response_width_nm: 350.0
  noise: true
  stale_reads_after_change: 1
  model_step_nm: 2.0                  # optics computed on this grid, interpolated to pixels
  probe:
    fibre_core_radius_mm: 0.2
    source_detector_mm: 1.0           # assumption
    na: 0.22
    face_n: 1.46                      # probe face index (assumption); the Monte Carlo table is built for it
    tip_radius_mm: 3.175              # 6.35 mm tip: 1 N = 32 kPa
    points_per_fibre: 96              # quadrature points per fibre face
    pair_quantiles: 48                # representative source-detector distances
    specular_lobe_deg: 15.0           # assumption
    white_r_mm2: 0.06                 # Spectralon level at the probe (assumption, fitted)
    table_path: ''                    # Monte Carlo reflectance table; empty: the shipped one
  margin:                             # the margin scene: a tumour-like inclusion (docs/margin-map.md)
    enabled: false                    # drs eval --area turns it on (sim.margin.enabled=true)
    sample_id: lamb_liver
    centre_mm: [3.0, -2.0]            # sample frame (origin at the sample centre, world axes)
    radius_mm: 13.0
    harmonics: [[3.0, 0.15, 0.4], [5.0, 0.06, 1.9]]   # r(theta) = R (1 + sum a cos(k theta + phase))

seabreeze:
  backend: cseabreeze        # or pyseabreeze (pure Python over pyusb/libusb)
  serial: ''                 # empty: first available device
  correct_dark_counts: false
  correct_nonlinearity: false
  lamp_on_open: true         # devices with a strobe_lamp feature: lamp on at open
  strobe_period_us: 0        # continuous strobe period on the lamp-enable line; 0 = off

processing:
  band_min_nm: 468.0
  band_max_nm: 720.0
  savgol_window_px: 21
  savgol_polyorder: 3

calibration:
  dir: runs/spectro/calibration
  averages: 10
  load_on_start: true
  saturation_margin_counts: 0.0
  min_white_margin_counts: 50.0
  min_white_signal_counts: 2000.0
  max_dark_excess_counts: 300.0

recording:
  enabled: true
  dir: runs/spectro
  path: ''                   # empty: runs/spectro/spectro_<UTC>_<pid>.mcap
  fsync: false               # true: also survive power loss (slower)
  record_raw: false          # also record raw counts on /spectro/raw

registration:                # every spectrum's scene pixel and sample-frame point (never sim truth)
  enabled: true
  camera_model_path: models/jacobian/analytic.npz   # calibrated scene camera (K, R, t)
  samples:                   # cell description: id -> [centre_x_m, centre_y_m, half_size_m], robot frame
    liver_phantom: [0.555, 0.045, 0.035]
    stomach_phantom: [0.555, -0.045, 0.035]
    rump_steak: [0.645, 0.045, 0.035]
    lamb_liver: [0.645, -0.045, 0.035]
  tip_sigma_mm: 0.2          # kinematics + probe calibration, 1 sigma (assumption)
  placement_sigma_mm: 0.5    # sample placement in the cell description (assumption)
  camera_sigma_px: 0.5       # calibrated camera's reprojection, 1 sigma (assumption)
