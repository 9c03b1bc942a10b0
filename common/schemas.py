"""Every message that crosses the bus, as a typed dataclass (the wire schemas).

Conventions:
- ``stamp_ns``: robot-clock time in nanoseconds (simulation time in the twin).
- ``seq``: per-publisher sequence number, starting at 0.
- Units are in field names (``_m``, ``_mm``, ``_m_s``, ``_px``, ``_n``, ``_nm``, ``_rad``).
- Frames: ``world`` is the robot base frame (x forward, y left, z up, metres). Pixel coordinates
  ``(u, v)`` are in the scene camera's image (u right, v down, origin top-left).

Each class has ``SCHEMA`` (its wire name) and ``VERSION``. The codec (:mod:`common.codec`)
checks both and the field types. Bump ``VERSION`` on any incompatible change.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np


class Stage:
    """Servo stages (DESIGN.md section 5)."""

    IDLE = "idle"
    APPROACH = "approach"
    SCAN = "scan"
    DONE = "done"
    ABORTED = "aborted"
    RETRACT = "retract"
    LIFT = "lift"  # an area scan lifting off between two of its passes (then approach again)
    ALL = (IDLE, APPROACH, SCAN, DONE, ABORTED, RETRACT, LIFT)


class Refusal(enum.StrEnum):
    """Why servo refused a target (``ServoStatus.refusal``; ``reason`` has the details)."""

    MALFORMED = "malformed"  # the payload does not decode (bad msgpack/JSON, wrong fields)
    INVALID = "invalid"  # a line target's content is unacceptable (outside the image, too short, ...)
    BUSY = "busy"  # a scan is active
    NO_ROBOT = "no_robot"  # robot_io absent, e-stopped, protective-stopped or hand-held
    BAD_POLYGON = "bad_polygon"  # fewer than 3 vertices, repeated or non-finite vertices
    SELF_CROSSING = "self_crossing"  # the polygon's edges cross
    OUTSIDE_IMAGE = "outside_image"  # a vertex outside the 640x480 scene image
    OFF_SURFACE = "off_surface"  # a vertex's sight line does not meet the contact plane
    TOO_SMALL = "too_small"  # no raster row of the minimum length fits
    TOO_LARGE = "too_large"  # region too large or outside servo's workspace, or too many rows
    BAD_SPACING = "bad_spacing"  # spacing_mm not finite or outside its limits
    BAD_SPEED = "bad_speed"  # speed_mm_s not finite or outside its limits
    BAD_ID = "bad_id"  # line_id / sample_id too long or not printable


class RowDirection(enum.StrEnum):
    """How an area scan orients its raster rows on the contact surface."""

    VIEW = "view"  # along the scene camera's sight line on the surface: rows spaced across it, so
    #              the spacing is least affected by the surface's relief (parallax)
    LONG = "long"  # along the region's longest extent: fewest rows and turns


class RobotMode:
    """robot_io modes reported in :class:`RobotState`."""

    IDLE = "idle"  # no fresh command: holding still
    SERVO = "servo"  # following twist commands from servo
    HANDHELD = "handheld"  # probe moved by the hand-held operator model
    PROTECTIVE_STOP = "protective_stop"  # force/workspace limit hit: retracting, then holding
    ESTOP = "estop"  # latched emergency stop
    ARM_FAULT = "arm_fault"  # the arm's own interface faulted (an ArmFault in faults): holding, reset needed


class ArmFault:
    """Faults of the real arm's interface (KUKA FRI), listed in :attr:`RobotState.faults` with
    ``mode == RobotMode.ARM_FAULT``. Each one latches: robot_io stops commanding in the FRI cycle
    it is seen and holds until an explicit reset (the ``clear`` command) while the session is
    back in COMMANDING_ACTIVE with connection quality GOOD or EXCELLENT."""

    SESSION = "fri_session"  # the FRI session left COMMANDING_ACTIVE
    QUALITY = "fri_quality"  # connection quality below GOOD
    MISSED_CYCLE = "fri_missed_cycle"  # an FRI cycle was missed (controller clock jumped > tolerance)
    CONTROLLER = "fri_controller_error"  # the controller or bridge failed (step failed, safety stop, error)
    ALL = (SESSION, QUALITY, MISSED_CYCLE, CONTROLLER)


@dataclass
class RobotState:
    """Arm state published by robot_io at >= 100 Hz of robot time.

    ``tip_*`` is the DRS probe tip in the world frame. ``ext_force_n`` is the measured external
    force along +z on the tip (torque sensors on the real arm, contact solver in the twin), an
    ordinary sensor reading. ``faults`` lists active safety conditions (e.g. ``"watchdog"``,
    ``"force_limit"``, ``"workspace"``, ``"no_servo_liveliness"``, ``"singularity"``, or an
    :class:`ArmFault` of the real arm).
    """

    SCHEMA: ClassVar[str] = "drs.RobotState"
    VERSION: ClassVar[int] = 1
    stamp_ns: int
    seq: int
    q_rad: list[float]
    dq_rad_s: list[float]
    tip_pos_m: list[float]
    tip_quat_wxyz: list[float]
    tip_vel_m_s: list[float]
    cmd_vel_m_s: list[float]
    mode: str
    faults: list[str] = field(default_factory=list)
    estop: bool = False
    ext_force_n: float = 0.0
    last_cmd_seq: int = -1
    sample_id: str = ""
    handheld_phase: str = ""
    """The hand-held run's phase in ``mode == "handheld"`` (``lead_in``, ``scan``, ``lift``), else ""."""


@dataclass
class Image:
    """A camera frame. ``encoding`` is ``rgb8`` (H×W×3), ``mono8`` (H×W) or ``jpeg``.

    ``stamp_ns`` is the robot time at which the frame was rendered (exposure time).
    """

    SCHEMA: ClassVar[str] = "drs.Image"
    VERSION: ClassVar[int] = 1
    stamp_ns: int
    seq: int
    camera: str
    width: int
    height: int
    encoding: str
    data: bytes

    def to_array(self) -> np.ndarray:
        """Decode to a uint8 array (H×W×3 for colour, H×W for grey)."""
        if self.encoding == "rgb8":
            return np.frombuffer(self.data, np.uint8).reshape(self.height, self.width, 3)
        if self.encoding == "mono8":
            return np.frombuffer(self.data, np.uint8).reshape(self.height, self.width)
        if self.encoding == "jpeg":
            import cv2

            arr = cv2.imdecode(np.frombuffer(self.data, np.uint8), cv2.IMREAD_UNCHANGED)
            if arr is None:
                raise ValueError("JPEG payload could not be decoded")
            return cv2.cvtColor(arr, cv2.COLOR_BGR2RGB) if arr.ndim == 3 else arr
        raise ValueError(f"unknown image encoding {self.encoding!r}")

    @classmethod
    def from_array(cls, arr: np.ndarray, *, stamp_ns: int, seq: int, camera: str) -> Image:
        """Wrap a uint8 array (H×W×3 RGB or H×W grey) without compression."""
        arr = np.ascontiguousarray(arr, dtype=np.uint8)
        enc = "rgb8" if arr.ndim == 3 else "mono8"
        return cls(stamp_ns, seq, camera, arr.shape[1], arr.shape[0], enc, arr.tobytes())


@dataclass
class CameraInfo:
    """A camera's intrinsics and clock mapping, robot_io → perception and tools, at ``info_hz``
    (1 Hz) on ``drs/robot/camera_info/<camera>``.

    Pinhole model of the published image (pixels; u right, v down, pixel centres at integers):
    ``u = fx_px * x / z + cx_px``; all zero = unknown (a ``uvc`` camera without a calibration).
    ``distortion_model`` is ``none``, ``plumb_bob`` (OpenCV k1 k2 p1 p2 k3) or ``brown_conrady``
    (RealSense), with its ``distortion`` coefficients. ``backend`` is the camera source (``twin``,
    ``uvc``, ``realsense``, ``replay``); ``clock_offset_ns`` is ``robot time - host monotonic time``
    on the camera's host as robot_io maps it, ``clock_spread_ns`` the scatter of its observations
    (0 where frames are stamped with robot time directly: twin, files, recordings).
    """

    SCHEMA: ClassVar[str] = "drs.CameraInfo"
    VERSION: ClassVar[int] = 1
    stamp_ns: int
    seq: int
    camera: str
    width: int
    height: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    distortion_model: str = "none"
    distortion: list[float] = field(default_factory=list)
    backend: str = ""
    device: str = ""
    clock_offset_ns: int = 0
    clock_spread_ns: int = 0


@dataclass
class Twist:
    """Commanded linear velocity of the probe tip in the world frame (m/s), servo → robot_io.

    Orientation is held by robot_io (probe pointing straight down). ``stamp_ns`` is the robot
    time of the newest input the command was computed from.
    """

    SCHEMA: ClassVar[str] = "drs.Twist"
    VERSION: ClassVar[int] = 1
    stamp_ns: int
    seq: int
    linear_m_s: list[float]
    source: str = "servo"
    source_stamp_ns: int = 0


@dataclass
class Features:
    """Image features in the scene camera, perception → servo, at 30 Hz.

    ``stamp_ns`` is the stamp of the source image (for predicted outputs: the robot time the
    prediction is for). ``*_cov_px2`` is the row-major 2×2 covariance of the filtered estimate.
    An invalid feature carries its last estimate but must not be used for control.
    """

    SCHEMA: ClassVar[str] = "drs.Features"
    VERSION: ClassVar[int] = 1
    stamp_ns: int
    seq: int
    tip_px: list[float]
    light_px: list[float]
    tip_cov_px2: list[float]
    light_cov_px2: list[float]
    tip_valid: bool
    light_valid: bool
    predicted: bool = False
    tip_conf: float = 0.0
    light_area_px: float = 0.0


@dataclass
class Height:
    """Contact height of the probe tip, perception → servo (mm; 0 = standard contact plane,
    negative = pressed in). ``stamp_ns`` is the source wrist image's stamp. ``predicted``: the
    filter's prediction for this frame, not a fused network measurement of it."""

    SCHEMA: ClassVar[str] = "drs.Height"
    VERSION: ClassVar[int] = 1
    stamp_ns: int
    seq: int
    height_mm: float
    sigma_mm: float
    valid: bool
    predicted: bool = False


@dataclass
class Target:
    """A target line in the scene image, CLI → servo. ``speed_mm_s`` is the tip's Cartesian
    scan speed. ``line_id`` names the line in status, spectra and recordings."""

    SCHEMA: ClassVar[str] = "drs.Target"
    VERSION: ClassVar[int] = 1
    start_px: list[float]
    end_px: list[float]
    speed_mm_s: float = 5.0
    line_id: str = ""
    sample_id: str = ""


@dataclass
class AreaTarget:
    """A region to raster-scan in contact, CLI → servo on ``keys.target`` (the same key as
    :class:`Target`: servo dispatches on the schema name).

    ``polygon_px``: the region's outline, ``[[u, v], ...]`` (>= 3 vertices, scene-image pixels,
    not closed: the last vertex joins the first). ``spacing_mm``: the largest distance between
    neighbouring raster rows on the contact surface (servo spreads the rows evenly, so the
    plan's spacing is <= this). ``speed_mm_s``: the tip's speed along the rows and the segments
    joining them. ``line_id`` names the area in status, spectra and recordings (rows are told
    apart by ``ServoStatus.row``). ``sample_id``: the tissue (selects the mixer tuning, as for a
    line). ``row_direction``: a :class:`RowDirection` value."""

    SCHEMA: ClassVar[str] = "drs.AreaTarget"
    VERSION: ClassVar[int] = 1
    polygon_px: list[list[float]]
    spacing_mm: float = 2.0
    speed_mm_s: float = 5.0
    line_id: str = ""
    sample_id: str = ""
    row_direction: str = RowDirection.VIEW.value


@dataclass
class AreaPlan:
    """servo's raster plan of an accepted :class:`AreaTarget`, servo → all on ``keys.servo_plan``
    (published when the target is accepted and again when servo re-plans at touch-down on the
    measured contact height; also in the ``servo/cmd/status`` reply under ``"plan"``).

    The plan is a list of *passes*; each pass is scanned in contact without lifting: a pixel
    polyline ``passes_px[p] = [u0, v0, u1, v1, ...]`` in scan order (its segments alternate raster
    rows and the short segments joining them along the region's boundary) and the same
    polyline on the contact plane in the world frame, ``passes_xy_m[p] = [x0, y0, x1, y1, ...]``
    (m, at ``surface_z_m``). ``segment_rows[p][i]`` is the raster row of segment ``i`` (from
    vertex i to i+1) of pass ``p``, or -1 for a joining segment. Between passes servo lifts
    (stage ``lift``) and approaches the next pass's start. Rows are numbered 0..rows-1 across
    the region in scan order. ``polygon_xy_m``: the region on the contact plane (world, m);
    ``area_mm2`` its area; ``spacing_mm``: the spacing actually planned (<= the target's)."""

    SCHEMA: ClassVar[str] = "drs.AreaPlan"
    VERSION: ClassVar[int] = 1
    stamp_ns: int
    seq: int
    line_id: str
    sample_id: str
    polygon_px: list[list[float]]
    polygon_xy_m: list[list[float]]
    surface_z_m: float
    spacing_mm: float
    speed_mm_s: float
    rows: int
    area_mm2: float
    path_mm: float
    passes_px: list[list[float]]
    passes_xy_m: list[list[float]]
    segment_rows: list[list[int]]
    row_direction: str = RowDirection.VIEW.value


@dataclass
class ServoStatus:
    """Servo's stage and errors at >= 10 Hz. ``reason`` explains an abort or a rejected target;
    ``refusal`` is the :class:`Refusal` value of the last refused target ("" if none since the
    last accepted one) and ``refused_line_id`` that target's id: :meth:`refuses` tells whether a
    given target was refused (never match ``reason``'s text, which is for people).

    Area scans (``rows > 0``): ``row`` is the raster row being scanned (0-based; -1 on a joining
    segment, in approach, lift and retract), ``rows`` the plan's number of rows, ``pass_index``
    / ``passes`` the same for passes (-1 / 0 for a line), ``area_done`` the fraction of the plan's
    row length scanned (0..1), ``plan_seq`` the ``seq`` of the :class:`AreaPlan` in force (-1
    for a line). ``progress`` is the fraction of the current segment (line: of the line)."""

    SCHEMA: ClassVar[str] = "drs.ServoStatus"
    VERSION: ClassVar[int] = 2
    stamp_ns: int
    seq: int
    stage: str
    line_id: str = ""
    reason: str = ""
    error_px: list[float] = field(default_factory=list)
    height_err_mm: float = 0.0
    beta: float = 1.0
    progress: float = 0.0
    rejected: int = 0
    refusal: str = ""
    refused_line_id: str = ""
    row: int = -1
    rows: int = 0
    pass_index: int = -1
    passes: int = 0
    area_done: float = 0.0
    plan_seq: int = -1

    def refuses(self, line_id: str) -> bool:
        """Whether this status says servo refused the target ``line_id`` (its last refusal)."""
        return bool(self.refusal) and self.refused_line_id == line_id


@dataclass
class EStop:
    """Emergency stop: ``engage=True`` latches it; only ``engage=False`` (an explicit release)
    clears it."""

    SCHEMA: ClassVar[str] = "drs.EStop"
    VERSION: ClassVar[int] = 1
    engage: bool
    reason: str = ""
    source: str = ""
    stamp_ns: int = 0


@dataclass
class Spectrum:
    """A calibrated DRS spectrum, spectro → all.

    ``mu_drs`` is ``(R - D) / (W - D)`` after Savitzky–Golay smoothing on ``wavelength_nm``
    (468–720 nm). ``intensity`` is ``mu_i`` (mean of ``mu_drs``). ``tip_pos_m`` is the probe
    tip in the world frame at ``stamp_ns``; ``stage`` and ``line_id`` come from servo status.

    Registration (version 2; :mod:`services.spectro.registration`, from the kinematics, the
    calibrated scene camera and the cell description, never simulation truth): ``tip_px`` the
    tip's scene pixel (u, v) with ``tip_px_sigma`` (px, 1 sigma); ``sample_frame`` the sample
    whose frame ``surface_xy_mm`` is in (the surface point below the tip, mm, origin at the
    sample centre, world axes) with ``surface_sigma_mm`` (1 sigma). Empty lists / "" where unknown.
    """

    SCHEMA: ClassVar[str] = "drs.Spectrum"
    VERSION: ClassVar[int] = 2
    stamp_ns: int
    seq: int
    wavelength_nm: np.ndarray
    mu_drs: np.ndarray
    intensity: float
    stage: str
    line_id: str
    tip_pos_m: list[float]
    integration_time_us: int
    device: str
    saturated: bool = False
    sample_id: str = ""
    tip_px: list[float] = field(default_factory=list)
    tip_px_sigma: float = 0.0
    sample_frame: str = ""
    surface_xy_mm: list[float] = field(default_factory=list)
    surface_sigma_mm: float = 0.0


@dataclass
class SimTruth:
    """Simulation truth (``drs/sim/**``), robot_io sim → spectro sim and evaluation only.

    perception and servo never read it. ``contact_height_mm`` is 0 at the standard contact plane
    of the rest surface below the tip and negative when pressed in; ``contact_force_n`` is the
    normal contact force on the probe.
    """

    SCHEMA: ClassVar[str] = "drs.SimTruth"
    VERSION: ClassVar[int] = 1
    stamp_ns: int
    seq: int
    tip_px: list[float]
    light_px: list[float]
    tip_pos_m: list[float]
    light_pos_m: list[float]
    contact_height_mm: float
    contact_force_n: float
    in_contact: bool
    sample_id: str
    surface_xy_m: list[float] = field(default_factory=list)


@dataclass
class Request:
    """Body of a query to a service's queryable (reset, sample, place, calibrate, ...).

    ``args`` holds the command's arguments; each queryable documents its own.
    """

    SCHEMA: ClassVar[str] = "drs.Request"
    VERSION: ClassVar[int] = 1
    command: str
    args: dict[str, Any] = field(default_factory=dict)


@dataclass
class Reply:
    """Answer of a queryable: ``ok`` with ``data``, or not ok with a clear ``error``."""

    SCHEMA: ClassVar[str] = "drs.Reply"
    VERSION: ClassVar[int] = 1
    ok: bool
    error: str = ""
    data: dict[str, Any] = field(default_factory=dict)


MESSAGE_TYPES: tuple[type, ...] = (
    RobotState,
    Image,
    CameraInfo,
    Twist,
    Features,
    Height,
    Target,
    AreaTarget,
    AreaPlan,
    ServoStatus,
    EStop,
    Spectrum,
    SimTruth,
    Request,
    Reply,
)
"""Every wire type, in one tuple (the codec registry and the round-trip test use it)."""
