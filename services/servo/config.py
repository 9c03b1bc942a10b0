"""Typed configuration of the servo service (defaults mirrored in ``deploy/servo.yaml``).

Units are in the field names. Times are robot time unless a name says ``wall``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

IMAGE_WIDTH_PX = 640
IMAGE_HEIGHT_PX = 480


@dataclass
class CameraConfig:
    """A configured pinhole scene camera (used by the analytic Jacobian when no calibrated
    model file is given). Pose given as a position and a point the optical axis passes through,
    world frame (m). Defaults: the twin's scene camera as its configuration describes it
    (vertical field of view 28° over 480 px, so f = 240 / tan(14°) = 962.6 px); a real cell
    would put its measured camera here, or calibrate one from data (``drs jacobian fit
    --method analytic``)."""

    fx_px: float = 962.6
    fy_px: float = 962.6
    cx_px: float = 319.5  # MuJoCo's principal point: the centre of the 640×480 pixel grid
    cy_px: float = 239.5
    position_m: list[float] = field(default_factory=lambda: [0.59, -0.40, 0.40])
    look_at_m: list[float] = field(default_factory=lambda: [0.60, 0.0, 0.13])
    depth_m: float = 0.0  # estimated depth of the features; 0 = distance position → look_at


@dataclass
class JacobianConfig:
    """Which inverse-Jacobian estimator servo uses.

    ``method``: ``gmm-lls`` | ``kmeans-lls`` | ``analytic``. ``model_path``: a fitted model file
    (``drs jacobian fit``); for ``analytic`` it is optional (empty = the configured camera).
    ``allow_analytic_fallback``: when the model file is missing, use the analytic model on the
    configured camera (logged as an error) instead of refusing to start.
    ``temperature``: softmax temperature of the GMM-LLS blend (1.0 = the seed's eq. 4).
    ``light_model``: how the analytic model moves the light centre: ``surface`` (it slides on a
    horizontal surface below the tip: no z response) or ``rigid`` (the textbook point rigidly
    attached to the tool, the seed's analytic baseline).
    """

    method: str = "gmm-lls"
    model_path: str = "models/jacobian/gmm_lls.npz"
    allow_analytic_fallback: bool = True
    temperature: float = 1.0
    light_model: str = "surface"
    camera: CameraConfig = field(default_factory=CameraConfig)


@dataclass
class IbvsConfig:
    """``v = -lambda(|e|) J⁺ e`` with the adaptive gain
    ``lambda(x) = (l0 - linf) exp(-slope0 x / (l0 - linf)) + linf`` (x = |e| in px): ``l0`` at
    zero error, ``linf`` far away, ``slope0`` the slope at zero. ``ki_per_s2``/``kd`` add the
    integral/derivative terms of the visual-servo PID (on the Cartesian error ``J⁺ e``)."""

    gain_zero_per_s: float = 8.0
    gain_inf_per_s: float = 1.5
    gain_slope_per_s_px: float = 0.5
    ki_per_s2: float = 0.0
    kd: float = 0.0
    integral_limit_m: float = 0.01
    max_speed_m_s: float = 0.03


@dataclass
class HeightPidConfig:
    """Height compensation: PID on ``h* - h`` (mm) giving a vertical tip velocity (m/s)."""

    kp_m_s_per_mm: float = 0.004
    ki_m_s2_per_mm: float = 0.002
    kd_m_per_mm: float = 0.0
    integral_limit_mm_s: float = 5.0
    max_speed_m_s: float = 0.012
    d_filter_s: float = 0.05
    integrate_band_mm: float = 2.0  # the integral runs only while |h* - h| <= this (anti-windup)
    reset_at_touch_down: bool = True  # drop the integral's downward part when h first reaches h*


@dataclass
class SampleTuning:
    """Mixer settings of one sample: settle height ``h*`` (mm), visual-servo floor ``alpha`` and
    the distance scale ``k`` (mm) of ``beta = alpha + (1 - alpha)(1 - exp(-d / k))``."""

    h_star_mm: float = 0.0
    alpha: float = 0.2
    k_mm: float = 4.0


FIRM_CONTACT_MM = -0.3
"""Our settle height on every sample (mm below the standard contact plane): firm contact with
minimal force, as the seed's operator was instructed to scan and as its robot was set ("the
optimal contact plane"). The twin's contact plane (h = 0) is where the probe face just touches
the rest surface, the verge of contact: at h* = 0 the scan's own height spread (p5-p95 about
±0.2 mm over session 7's campaign) left about half of the automatic spectra in a 0.05-0.4 mm air
gap. 0.3 mm keeps the probe on the tissue through that spread, at 0.21 / 0.13 / 0.08 / 0.013 N
(6.5 / 4.1 / 2.5 / 0.4 kPa) held still on the four samples (scripts/contact_force_at_depth.py),
below the ~6.9-9 kPa of light probe pressure (REFERENCE.md, Contact pressure)."""


def _twin_tuning() -> dict[str, SampleTuning]:
    # Ours, for the digital twin: h* = FIRM_CONTACT_MM everywhere (the twin's height estimator is
    # trained on the twin's own contact plane, so the seed's per-sample offsets, which calibrated
    # their estimator, are not needed); alpha as the seed (it sets how gently VS acts on tissue).
    return {
        "liver_phantom": SampleTuning(FIRM_CONTACT_MM, 0.2, 4.0),
        "stomach_phantom": SampleTuning(FIRM_CONTACT_MM, 0.3, 4.0),
        "rump_steak": SampleTuning(FIRM_CONTACT_MM, 0.4, 4.0),
        "lamb_liver": SampleTuning(FIRM_CONTACT_MM, 0.2, 4.0),
    }


SEED_TUNING: dict[str, SampleTuning] = {
    # Deng et al. 2025 (seed paper, sec. IV-B): h* = 0, -2, 0, 1 mm; alpha = 0.2, 0.3, 0.4, 0.2.
    # The seed gives no k; 4 mm is ours.
    "liver_phantom": SampleTuning(0.0, 0.2, 4.0),
    "stomach_phantom": SampleTuning(-2.0, 0.3, 4.0),
    "rump_steak": SampleTuning(0.0, 0.4, 4.0),
    "lamb_liver": SampleTuning(1.0, 0.2, 4.0),
}
"""The seed's settings, kept beside ours (select with ``mixer.use_seed_tuning: true``)."""


@dataclass
class MixerConfig:
    """Blend of visual servo and height compensation. ``samples`` maps sample id → tuning;
    ``default`` is used for an unknown or empty sample id. ``beta_min`` = None clamps beta to
    ``[alpha, 1]`` (pressing in, ``d < 0``, hands the most control to height compensation while
    keeping the alpha floor); a number clamps to ``[beta_min, 1]`` instead.
    ``descent_*`` limit the downward speed near contact: ``|v_z down| <= descent_min_m_s +
    descent_gain_per_s * max(d, 0)``. ``height_compensation: false`` switches height
    compensation off (``beta = 1``: visual servo alone; the seed's ablation).
    ``surface_xy``: with height compensation on, the visual servo's horizontal command comes
    more and more (weight ``(1 - beta) / (1 - alpha)``, 1 in contact) from a fit of the feature
    error by horizontal motion alone, instead of the full least squares ``J⁺ e`` (see
    ``services.servo.ibvs.surface_inverse``)."""

    samples: dict[str, SampleTuning] = field(default_factory=_twin_tuning)
    default: SampleTuning = field(default_factory=lambda: SampleTuning(FIRM_CONTACT_MM))
    use_seed_tuning: bool = False
    beta_min: float | None = None
    descent_min_m_s: float = 0.002
    descent_gain_per_s: float = 1.5
    height_compensation: bool = True
    surface_xy: bool = True
    consistent_px: float = 1.5
    """In contact (same weight as ``surface_xy``) the tip is weighed against the light centre
    by ``services.servo.ibvs.tip_weight``: ``w = (consistent_px / d)²`` once the two are
    ``d > consistent_px`` apart; the approach's settle check weighs the tip's error by ``w``
    too. At rest the fit leaves ``e_light = w d / (1 + w)`` and ``w e_tip`` the same, at most
    ``consistent_px / 2`` (at ``d = consistent_px``): keep it below ``stages.approach_tol_px``
    or a disagreement of that size can never settle. 0 = off."""

    def tuning_for(self, sample_id: str) -> SampleTuning:
        """Settings of ``sample_id`` (the seed's table with ``use_seed_tuning``; ``default`` for an
        unknown or empty id)."""
        table = SEED_TUNING if self.use_seed_tuning else self.samples
        return table.get(sample_id, self.default)


@dataclass
class StageConfig:
    """Stage machine. Approach ends when both features are within ``approach_tol_px`` of the
    line start and ``|h - h*| <= height_band_mm`` for ``dwell_s``; the feature error of that
    check is low-passed over ``settle_filter_s`` (noise of single frames does not reset the
    dwell). In the scan a feed-forward moves the tip along the line at the target's
    ``speed_mm_s`` (a speed loop scales it) and the image target rides with the tip's progress.
    """

    approach_tol_px: float = 1.0
    height_band_mm: float = 0.4
    dwell_s: float = 0.3
    settle_filter_s: float = 0.1  # low-pass (robot time) on the feature error for the settle check
    approach_timeout_s: float = 30.0
    scan_gain_scale: float = 0.5  # visual-servo feedback gain during the scan, relative to the approach
    scan_along_gain: float = 0.3  # weight of the along-line (Cartesian) part of that feedback
    scan_lead_px: float = 0.0  # the image target leads the tip's progress along the line by this
    scan_abort_err_px: float = 60.0  # tracking error that aborts a scan ...
    scan_abort_after_s: float = 0.2  # ... when it lasts this long (a glitch of one feature frame does not)
    scan_speed_kp: float = 0.5  # speed loop on the feed-forward's scale (per unit relative error)
    scan_speed_ki_per_s: float = 0.5
    scan_speed_filter_s: float = 0.3  # low-pass on the measured tip speed
    scan_speed_3d: bool = True  # the speed loop measures the 3-D tip speed (else horizontal only)
    scan_speed_warmup_s: float = 0.5  # feed-forward only for this long after the scan starts
    scan_ff_min_scale: float = 0.3
    scan_ff_max_scale: float = 3.0
    end_tol_px: float = 1.5  # the scan is complete when the features' mean is this close to the line's end ...
    end_dwell_s: float = 0.1  # ... (along the line) for this long
    end_timeout_s: float = 3.0  # ... or this long after its progress reached the end
    scan_stall_s: float = 5.0  # abort when the tip's progress along the line stops for this long
    max_press_mm: float = 5.0  # abort when h < h* - this
    retract_mm: float = 20.0
    retract_speed_m_s: float = 0.01
    retract_timeout_s: float = 5.0


@dataclass
class SafetyConfig:
    """Input freshness (robot time) and robot_io presence.

    Features/height older than ``hold_after_s`` → hold (zero twist); no fresh (younger than
    ``hold_after_s``) features and height for ``abort_after_s`` → abort and retract (a stream
    that keeps arriving late is as lost as one that stopped). No RobotState for ``robot_lost_s``
    of robot time (or ``robot_lost_wall_s`` of wall time: the robot clock itself stopped), two
    RobotStates servo processes more than ``robot_lost_s`` apart (servo itself stalled: what it
    would command is based on a world it did not watch), or robot_io's liveliness token gone →
    stop commanding and abort (no retract possible). A RobotState stamped ``clock_jump_s`` behind
    the previous one is a robot clock restart (reset); perception stamps that far ahead of the
    robot state are ignored.
    """

    hold_after_s: float = 0.2
    abort_after_s: float = 0.45
    robot_lost_s: float = 0.3
    robot_lost_wall_s: float = 1.0
    require_robot_liveliness: bool = True
    clock_jump_s: float = 1.0  # a RobotState this far behind the last = robot clock restart


@dataclass
class TargetLimits:
    """Validation of incoming targets."""

    min_length_px: float = 5.0
    min_speed_mm_s: float = 0.5
    max_speed_mm_s: float = 20.0
    max_id_len: int = 64


@dataclass
class AreaConfig:
    """Area targets (``services.servo.area``): limits of a region and its raster, and how servo
    executes it. The contact plane's height is taken at the target's arrival from the robot's
    tip z less perception's height (the tissue below the tip), else ``surface_z_m``."""

    max_vertices: int = 64  # a longer outline is refused (the planner's cost grows with it)
    min_spacing_mm: float = 0.5
    max_spacing_mm: float = 10.0
    min_row_mm: float = 3.0  # refused as too small when no raster row is this long
    min_piece_mm: float = 0.5  # row pieces shorter than this (at a pointed end) are not scanned
    max_area_mm2: float = 2500.0
    max_extent_mm: float = 80.0
    max_rows: int = 200
    max_join_mm: float = 20.0  # longest in-contact join between two rows; beyond it servo lifts
    tracking_margin_mm: float = 0.15
    """Rows are planned at most ``spacing_mm - 2 tracking_margin_mm`` apart, so that rows tracked
    this far to one side still leave every point within ``spacing_mm / 2`` of one (on the twin,
    with the plan's direction feed-forward, rows sat 0.0-0.17 mm off their plan)."""
    workspace_min_xy_m: list[float] = field(default_factory=lambda: [0.30, -0.40])
    workspace_max_xy_m: list[float] = field(default_factory=lambda: [0.90, 0.40])
    surface_z_m: float = 0.07  # contact plane when no height measurement is at hand (world z, m)
    lift_mm: float = 5.0  # lift between two passes of a region


@dataclass
class ServoConfig:
    """Everything the servo service needs."""

    jacobian: JacobianConfig = field(default_factory=JacobianConfig)
    ibvs: IbvsConfig = field(default_factory=IbvsConfig)
    height_pid: HeightPidConfig = field(default_factory=HeightPidConfig)
    mixer: MixerConfig = field(default_factory=MixerConfig)
    stages: StageConfig = field(default_factory=StageConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    targets: TargetLimits = field(default_factory=TargetLimits)
    area: AreaConfig = field(default_factory=AreaConfig)
    twist_hz: float = 30.0  # minimum twist rate while active (robot time); features drive it
    status_hz: float = 10.0  # minimum status rate (robot time and wall time)
    poll_s: float = 0.005  # wall-time wait for the next features before servicing other inputs
