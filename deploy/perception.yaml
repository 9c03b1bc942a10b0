# perception service configuration (defaults of services/perception/config.py: PerceptionConfig;
# a unit test checks they agree). Units are in the field names; times are robot time.
# Override any field: drs-perception --set device=cuda --set kalman.gate_sigma=0
#
# The networks' own settings (input sizes, widths, crop placement) travel inside their
# checkpoints in models_dir; see docs/perception.md.
runtime: onnxruntime        # onnxruntime (the exported models/perception/*.onnx; no torch), openvino, or torch (eager)
providers:                  # ONNX Runtime execution providers, in order; a GPU host (onnxruntime-gpu installed):
  - CPUExecutionProvider    #   [CUDAExecutionProvider, CPUExecutionProvider] or TensorrtExecutionProvider first
provider_options: {}        # per provider, e.g. {CUDAExecutionProvider: {device_id: "0"}}
device: cpu                 # runtime torch: cpu or cuda (cuda:0, ...); runtime openvino: CPU unless set (GPU, ...)
num_threads: 1              # intra-op threads: 1 beats 2 on 2 shared cores (docs/index.md, e2e p99 50 -> 33 ms)
num_interop_threads: 1      # inter-op threads: >= 2 runs the height ensemble's members in parallel (slower on ONNX Runtime)
models_dir: models/perception
wrist_after_scene: true     # a wrist frame waits for its stamp's scene frame to be processed first (scene camera alive)
publish_hz: 30.0            # predictions for skipped frames are not published closer than 0.9/publish_hz
lost_timeout_s: 0.3         # a feature with no accepted detection for this long is published invalid
tip_conf_threshold: 0.5     # tip detector objectness needed for a detection
tip_track_frames: 10        # frames measured by the fine tip stage alone at the last tip, then a full detection (0: always full)
tip_hint_max_age_s: 0.1     # robot time a tip measurement stays a hint for the next frames
light_threshold: 0.5        # light UNet probability threshold
light_min_area_px: 12.0     # smaller largest component: no light detection
light_open_px: 3            # morphological opening kernel (px, elliptical)
light_centre: image         # image: mask centroid in the image (seed); surface: centroid on the tissue plane
scene_camera_path: models/jacobian/analytic.npz   # scene camera calibration for light_centre: surface
surface_z_m: 0.07           # tissue surface height for light_centre: surface (world, m)
scene_width: 640            # scene frames of any other size are rejected (counted)
scene_height: 480
stats_period_s: 10.0        # robot-time period of the stats log line
kalman:
  accel_px_s2: 400.0        # white-noise acceleration (process noise) of the tip and light tracks
  meas_sigma_tip_px: 0.8
  meas_sigma_light_px: 0.8
  accel_mm_s2: 50.0         # of the height track
  meas_sigma_height_mm: 0.05
  init_vel_sigma_px_s: 50.0
  init_vel_sigma_mm_s: 10.0
  gate_sigma: 6.0           # Mahalanobis gate (0: off)
  reinit_after: 5           # rejections in a row that restart a track at the new measurement
                            # (a detector glitch of a few frames is ignored)
  max_extrapolation_s: 0.15 # predictions hold beyond this past the last accepted measurement
contact_fusion:             # near the contact plane the tip is where the light spot's centre is
  enabled: true
  light_weight: 0.9         # weight of the light at h = 0 (about sigma_tip^2 / (sigma_tip^2 + sigma_light^2))
  band_mm: 1.0              # the weight falls to 0 at |h| = band_mm
