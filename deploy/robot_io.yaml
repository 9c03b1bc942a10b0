# robot_io: the arm and its cameras on the bus, and the last line of safety.
# Mirrors the defaults of services/robot_io/config.py (a unit test checks it); override with
# `--set a.b=value` (e.g. --set backend=kinematic --set real_time_factor=0.5).

backend: sim               # sim (MuJoCo twin) | kinematic (no physics) | iiwa (real arm, FRI) | iiwa-twin | cameras (no arm: cameras only)
real_time_factor: 1.0      # robot time per wall time; 0 = as fast as possible (iiwa: the arm's clock paces)
state_hz: 200.0            # RobotState rate, robot time (>= 100)
truth_hz: 30.0             # SimTruth rate, robot time (sim only)
scene:                     # third-person camera -> drs/camera/scene
  enabled: true
  source: twin             # twin (backend sim) | uvc | realsense | replay (services/robot_io/cameras/)
  hz: 30.0
  encoding: raw            # raw (rgb8) on one host, jpeg across hosts
  jpeg_quality: 85
  mono: false
  info_hz: 1.0             # CameraInfo (intrinsics, clock offset) -> drs/robot/camera_info/<camera>
  uvc:                     # source uvc: OpenCV VideoCapture
    device: ''             # /dev/video0 | 0 | a video file | rtsp://...
    api: any               # any | v4l2 | ffmpeg | gstreamer
    width_px: 0            # 0 = the device's default
    height_px: 0
    fps: 0.0
    fourcc: ''             # e.g. MJPG
    auto_exposure: true
    exposure: 0.0          # CAP_PROP_EXPOSURE (driver units) when auto_exposure is false
    loop: false            # a video file starts again at its end
    latency_ms: 0.0        # exposure-to-read latency subtracted from the read time
    intrinsics: {fx_px: 0.0, fy_px: 0.0, cx_px: 0.0, cy_px: 0.0, distortion_model: none, distortion: []}
  realsense:               # source realsense: pyrealsense2 (the D405)
    serial: ''             # empty = the only RealSense connected
    stream: color          # color | infrared | depth
    infrared_index: 1
    width_px: 640
    height_px: 480
    fps: 30
    auto_exposure: true
    exposure_us: 8500.0    # manual exposure when auto_exposure is false
    gain: 16.0
    depth_max_mm: 500.0
    bag_file: ''           # play a recording (.db3/.bag) instead of a device
    timeout_ms: 1000
  replay:                  # source replay: frames of a session recording
    file: ''
    topic: ''              # default drs/camera/<camera>
    loop: false
    intrinsics: {fx_px: 0.0, fy_px: 0.0, cx_px: 0.0, cy_px: 0.0, distortion_model: none, distortion: []}
wrist:                     # wrist camera -> drs/camera/wrist
  enabled: true
  source: twin
  hz: 30.0
  encoding: raw
  jpeg_quality: 85
  mono: true               # grey (mono8)
  info_hz: 1.0             # CameraInfo (intrinsics, clock offset) -> drs/robot/camera_info/<camera>
  uvc:                     # source uvc: OpenCV VideoCapture
    device: ''             # /dev/video0 | 0 | a video file | rtsp://...
    api: any               # any | v4l2 | ffmpeg | gstreamer
    width_px: 0            # 0 = the device's default
    height_px: 0
    fps: 0.0
    fourcc: ''             # e.g. MJPG
    auto_exposure: true
    exposure: 0.0          # CAP_PROP_EXPOSURE (driver units) when auto_exposure is false
    loop: false            # a video file starts again at its end
    latency_ms: 0.0        # exposure-to-read latency subtracted from the read time
    intrinsics: {fx_px: 0.0, fy_px: 0.0, cx_px: 0.0, cy_px: 0.0, distortion_model: none, distortion: []}
  realsense:               # source realsense: pyrealsense2 (the D405)
    serial: ''             # empty = the only RealSense connected
    stream: color          # color | infrared | depth
    infrared_index: 1
    width_px: 640
    height_px: 480
    fps: 30
    auto_exposure: true
    exposure_us: 8500.0    # manual exposure when auto_exposure is false
    gain: 16.0
    depth_max_mm: 500.0
    bag_file: ''           # play a recording (.db3/.bag) instead of a device
    timeout_ms: 1000
  replay:                  # source replay: frames of a session recording
    file: ''
    topic: ''              # default drs/camera/<camera>
    loop: false
    intrinsics: {fx_px: 0.0, fy_px: 0.0, cx_px: 0.0, cy_px: 0.0, distortion_model: none, distortion: []}
control:                   # Cartesian velocity -> joint velocity (damped least squares)
  orientation_gain_1_s: 5.0
  max_angular_rad_s: 0.5
  damping_max: 0.02
  damping_sigma: 0.02
  cond_slow: 17.0          # slow down as the Jacobian condition number passes this (MoveIt Servo)
  cond_stop: 30.0          # halt motion toward the singularity here
  joint_margin_rad: 0.1
  joint_velocity_fraction: 0.5
  joint_accel_rad_s2: 10.0
safety:
  watchdog_ms: 100.0       # robot time without a fresh twist -> zero velocity
  speed_cap_m_s: 0.05
  reject_above_m_s: 1.0
  max_command_age_ms: 500.0
  max_command_future_ms: 5.0
  workspace_min_m: [0.3, -0.4, 0.0]
  workspace_max_m: [0.9, 0.4, 0.6]
  workspace_brake_s: 0.05
  force_limit_n: 3.0       # protective stop + retract above this contact force (1 N ~ 32 kPa on the probe)
  retract_mm: 10.0
  retract_speed_m_s: 0.01
  require_servo_liveliness: true   # false for tests and data generation
handheld:                  # operator model: every value is an assumption (see handheld.py)
  speed_mean_mm_s: 5.0
  speed_min_mm_s: 3.0
  speed_max_mm_s: 8.0
  speed_sd_mm_s: 1.5
  speed_tau_s: 2.0
  tremor_freq_min_hz: 8.0
  tremor_freq_max_hz: 12.0
  tremor_freq_tau_s: 1.0
  tremor_amp_min_mm: 0.1
  tremor_amp_max_mm: 0.3
  tremor_amp_tau_s: 0.5
  tremor_vertical_ratio: 0.5
  drift_sd_mm: 0.7
  drift_tau_s: 3.0
  height_sd_mm: 0.3
  height_tau_s: 1.0
  contact_offset_mm: -0.3
  excursion_rate_hz: 0.15
  excursion_min_mm: 1.0
  excursion_max_mm: 2.0
  excursion_min_s: 0.5
  excursion_max_s: 1.5
  lift_probability: 0.5
  lead_in_speed_mm_s: 10.0
  lead_in_height_mm: 10.0
  lift_off_mm: 10.0
  ramp_s: 0.5
  sample_rate_hz: 1000.0
  tracking_gain_1_s: 20.0
kinematic:                 # backend "kinematic"
  control_period_s: 0.002
  probe_length_m: 0.12
  surface_z_m: 0.1
  surface_stiffness_n_m: 1000.0
  velocity_time_constant_s: 0.0
  home_q_rad: [0.0, 0.7853981633974483, 0.0, -1.5707963267948966, 0.0, 0.7853981633974483, 0.0]
iiwa:                      # backend "iiwa" (needs the pyfri bridge on the robot host; docs/hardware.md)
  hostname: ''
  port: 30200
  probe_length_m: 0.12
  max_step_rad: 0.002      # largest joint-position step sent in one FRI cycle
  bridge_modules: [pyfri, pyFRI, pyFRIClient]   # FRI bindings tried in order
  send_period_ms: 5.0      # FRI send period of the Sunrise app (5-10 ms); the controller must match
  joint_limit_margin_rad: 0.035   # commands stay this far inside the controller's joint limits
  missed_cycle_tolerance: 0.5     # a clock step > (1 + this) periods is a missed cycle (fault)
sim: {}                    # keyword arguments of the MuJoCo twin
seed: 0
threads: 2
max_queries_per_step: 4
status_rtf_window_s: 1.0
