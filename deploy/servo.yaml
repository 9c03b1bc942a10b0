# servo service configuration (defaults of services/servo/config.py; a test checks they agree).
# Units are in the field names; times are robot time unless the name says wall.
# Override any field: drs-servo --set ibvs.max_speed_m_s=0.02 --set mixer.use_seed_tuning=true
#
# mixer.samples are OUR settings for the twin (h* = 0: the twin's height estimator is trained on
# the twin's own contact plane). The seed's (Deng et al. 2025), selectable with
# mixer.use_seed_tuning=true:  liver_phantom h*=0 alpha=0.2; stomach_phantom h*=-2 alpha=0.3;
#                              rump_steak h*=0 alpha=0.4; lamb_liver h*=1 alpha=0.2 (k not given: 4 mm)
# jacobian.model_path: no fitted model ships yet (the twin and perception are still being
# written); until then servo logs an error and uses the analytic model on jacobian.camera.
jacobian:
  method: gmm-lls
  model_path: models/jacobian/gmm_lls.npz
  allow_analytic_fallback: true
  temperature: 1.0
  light_model: surface
  camera:
    fx_px: 962.6
    fy_px: 962.6
    cx_px: 319.5
    cy_px: 239.5
    position_m: [0.59, -0.4, 0.4]
    look_at_m: [0.6, 0.0, 0.13]
    depth_m: 0.0
ibvs:
  gain_zero_per_s: 8.0
  gain_inf_per_s: 1.5
  gain_slope_per_s_px: 0.5
  ki_per_s2: 0.0
  kd: 0.0
  integral_limit_m: 0.01
  max_speed_m_s: 0.03
height_pid:
  kp_m_s_per_mm: 0.004
  ki_m_s2_per_mm: 0.002
  kd_m_per_mm: 0.0
  integral_limit_mm_s: 5.0
  max_speed_m_s: 0.012
  d_filter_s: 0.05
  integrate_band_mm: 2.0
  reset_at_touch_down: true
mixer:
  samples:
    liver_phantom:
      h_star_mm: -0.3
      alpha: 0.2
      k_mm: 4.0
    stomach_phantom:
      h_star_mm: -0.3
      alpha: 0.3
      k_mm: 4.0
    rump_steak:
      h_star_mm: -0.3
      alpha: 0.4
      k_mm: 4.0
    lamb_liver:
      h_star_mm: -0.3
      alpha: 0.2
      k_mm: 4.0
  default:
    h_star_mm: -0.3
    alpha: 0.2
    k_mm: 4.0
  use_seed_tuning: false
  beta_min: null
  descent_min_m_s: 0.002
  descent_gain_per_s: 1.5
  height_compensation: true
  surface_xy: true
  consistent_px: 1.5
stages:
  approach_tol_px: 1.0
  height_band_mm: 0.4
  dwell_s: 0.3
  settle_filter_s: 0.1
  approach_timeout_s: 30.0
  scan_gain_scale: 0.5
  scan_along_gain: 0.3
  scan_lead_px: 0.0
  scan_abort_err_px: 60.0
  scan_abort_after_s: 0.2
  scan_speed_kp: 0.5
  scan_speed_ki_per_s: 0.5
  scan_speed_filter_s: 0.3
  scan_speed_3d: true
  scan_speed_warmup_s: 0.5
  scan_ff_min_scale: 0.3
  scan_ff_max_scale: 3.0
  end_tol_px: 1.5
  end_dwell_s: 0.1
  end_timeout_s: 3.0
  scan_stall_s: 5.0
  max_press_mm: 5.0
  retract_mm: 20.0
  retract_speed_m_s: 0.01
  retract_timeout_s: 5.0
safety:
  hold_after_s: 0.2
  abort_after_s: 0.45
  robot_lost_s: 0.3
  robot_lost_wall_s: 1.0
  require_robot_liveliness: true
  clock_jump_s: 1.0
targets:
  min_length_px: 5.0
  min_speed_mm_s: 0.5
  max_speed_mm_s: 20.0
  max_id_len: 64
area:
  max_vertices: 64
  min_spacing_mm: 0.5
  max_spacing_mm: 10.0
  min_row_mm: 3.0
  min_piece_mm: 0.5
  max_area_mm2: 2500.0
  max_extent_mm: 80.0
  max_rows: 200
  max_join_mm: 20.0
  tracking_margin_mm: 0.15
  workspace_min_xy_m: [0.3, -0.4]
  workspace_max_xy_m: [0.9, 0.4]
  surface_z_m: 0.07
  lift_mm: 5.0
twist_hz: 30.0
status_hz: 10.0
poll_s: 0.005
