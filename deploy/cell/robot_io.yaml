# robot_io on the robot PC of the real cell: only what differs from deploy/robot_io.yaml (the
# dataclass defaults fill the rest). Start: drs-robot-io --config deploy/cell/robot_io.yaml
#   --zenoh-config deploy/cell/zenoh-robot-pc.json5   (docs/hardware.md, step 6)
backend: iiwa
real_time_factor: 0.0          # the controller's FRI cycle paces the loop
safety:
  speed_cap_m_s: 0.01          # first runs: 10 mm/s at most (raise to 0.05 after the checks)
  force_limit_n: 3.0
  workspace_min_m: [0.45, -0.15, 0.02]   # MEASURE: a box around the sample tray, tip frame, base metres
  workspace_max_m: [0.75, 0.15, 0.40]
  require_servo_liveliness: true
iiwa:
  hostname: ''                 # '' = accept the controller on the KONI link; or its KONI address
  port: 30200
  probe_length_m: 0.12         # MEASURE: flange face to the probe tip along flange z
  send_period_ms: 5.0          # must equal the Sunrise app's FRI send period
  joint_limit_margin_rad: 0.035
  bridge_modules: [pyfri, pyFRI, pyFRIClient]
scene:
  encoding: jpeg               # frames cross the link to the GPU host
wrist:
  encoding: jpeg
