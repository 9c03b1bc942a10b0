"""Typed configuration of perception: the network specs (one width setting scales each network
from the slim CPU build to the full GPU build) and the service settings (``deploy/perception.yaml``).

Pixel coordinates are ``(u, v)`` in the 640×480 scene image (u right, v down); sizes are
``[height, width]`` in pixels unless named otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from common.errors import ConfigError


@dataclass
class TipSpec:
    """Tip detector (YOLO-v5 style). The coarse stage sees the whole frame resized to
    ``input_hw``; the fine stage (``refine``) sees a full-resolution ``fine_crop_px`` square
    around the coarse point and sets the sub-pixel tip."""

    width_mult: float = 0.125
    depth_mult: float = 0.33
    head_stride: int = 4
    input_hw: list[int] = field(default_factory=lambda: [120, 160])
    refine: bool = True
    fine_crop_px: int = 64


@dataclass
class LightSpec:
    """UNet/ResNet-34 light segmenter on a full-resolution crop of ``crop_hw``, centred on the
    light track's estimate when there is one, else at the tip plus ``crop_offset_px`` (u, v;
    set from the training data so that the crop covers the light at every height)."""

    width_mult: float = 0.125
    crop_hw: list[int] = field(default_factory=lambda: [128, 96])
    crop_offset_px: list[float] = field(default_factory=lambda: [0.0, 0.0])
    input_norm: bool = False
    """Standardise each crop per channel inside the network (see ``UNetResNet34``)."""


@dataclass
class HeightSpec:
    """ResNet-50 height regressor on the wrist image resized to ``input_hw``; output ×
    ``scale_mm`` + ``offset_mm`` is the contact height in mm."""

    width_mult: float = 0.125
    input_hw: list[int] = field(default_factory=lambda: [96, 96])
    crop_yxhw: list[int] = field(default_factory=lambda: [16, 32, 96, 96])
    """Region of the 160×120 wrist frame the spot stays in at every height (top, left, height,
    width; empty = the whole frame), taken before resizing to ``input_hw``."""
    scale_mm: float = 10.0
    offset_mm: float = 0.0
    members: int = 1
    """Networks of this spec averaged into one height (a deep ensemble of separately trained
    regressors, built with ``drs perception ensemble``); 1 = a single network."""


@dataclass
class SpectralSpec:
    """1-D ResNet baseline: spectrum resampled to ``n_bins`` on ``[wl_min_nm, wl_max_nm]``."""

    width_mult: float = 0.25
    n_bins: int = 128
    wl_min_nm: float = 468.0
    wl_max_nm: float = 720.0
    scale_mm: float = 10.0
    offset_mm: float = 0.0


@dataclass
class ModelSpecs:
    """Every network's spec. :data:`PROFILES` holds the slim (default, 2 CPU cores) and full
    (GPU) settings; a trained checkpoint carries its own spec."""

    tip: TipSpec = field(default_factory=TipSpec)
    light: LightSpec = field(default_factory=LightSpec)
    height: HeightSpec = field(default_factory=HeightSpec)
    spectral: SpectralSpec = field(default_factory=SpectralSpec)


def full_profile() -> ModelSpecs:
    """The seed-sized networks (width 1: ResNet-34/50 with 64…512 planes), for a GPU host."""
    return ModelSpecs(
        tip=TipSpec(width_mult=0.5, depth_mult=0.33, head_stride=4, input_hw=[480, 640], refine=False),
        light=LightSpec(width_mult=1.0, crop_hw=[256, 256]),
        height=HeightSpec(width_mult=1.0, input_hw=[120, 160], crop_yxhw=[]),
        spectral=SpectralSpec(width_mult=1.0, n_bins=256),
    )


PROFILES = {"slim": ModelSpecs, "full": full_profile}


@dataclass
class KalmanConfig:
    """Constant-velocity Kalman filters (dt from image stamps).

    ``accel_*`` is the white-noise acceleration density (px/s² or mm/s²) driving the process
    noise; ``meas_sigma_*`` the measurement standard deviation; ``gate_sigma`` the Mahalanobis
    gate (0 = off) beyond which a measurement is rejected, ``reinit_after`` rejections in a row
    restart the filter at the new measurement; predictions go at most ``max_extrapolation_s``
    past the last accepted measurement (then hold).
    """

    accel_px_s2: float = 400.0
    meas_sigma_tip_px: float = 0.8
    meas_sigma_light_px: float = 0.8
    accel_mm_s2: float = 50.0
    meas_sigma_height_mm: float = 0.05
    init_vel_sigma_px_s: float = 50.0
    init_vel_sigma_mm_s: float = 10.0
    gate_sigma: float = 6.0
    reinit_after: int = 5
    max_extrapolation_s: float = 0.15


@dataclass
class ContactFusionConfig:
    """In contact the tip and the light spot's centre are one point of the surface (the probe
    stands on it, pointing down), so the tip's measurement there is fused with the light's,
    which the networks place better (held-out centre error 0.26 px against the tip's 0.44 /
    0.97 px, docs/perception.md; the tip detector's error also depends on the relief around the
    tip on the stomach phantom). The tip measurement becomes ``(1 - w) tip + w light`` with
    ``w = light_weight * max(0, 1 - max(h, 0) / band_mm)``, ``h`` the filtered contact height at
    the frame's stamp (mm, 0 at the standard contact plane, < 0 pressed in): full weight at and
    below the contact plane (servo scans 0.3 mm pressed in), none from ``band_mm`` above it
    (where the spot lies below the tip and apart from it in the image).
    """

    enabled: bool = True
    light_weight: float = 0.9
    """Weight of the light at the contact plane: about ``σ_tip² / (σ_tip² + σ_light²)`` with the
    held-out errors above (0.93)."""
    band_mm: float = 1.0


RUNTIMES = ("onnxruntime", "openvino", "torch")
"""Inference runtimes the service can run the networks with (``PerceptionConfig.runtime``)."""


@dataclass
class PerceptionConfig:
    """The perception service (``deploy/perception.yaml``)."""

    runtime: str = "onnxruntime"
    """What runs the networks (``services.perception.runtime``): ``onnxruntime`` (default; the
    exported ``<kind>.onnx`` files beside the checkpoints, no torch imported), ``openvino`` (the
    same files) or ``torch`` (the checkpoints themselves, eager; for training-side tools)."""
    providers: list[str] = field(default_factory=lambda: ["CPUExecutionProvider"])
    """ONNX Runtime execution providers in order of preference, e.g. ``[CUDAExecutionProvider,
    CPUExecutionProvider]`` or ``[TensorrtExecutionProvider, CUDAExecutionProvider,
    CPUExecutionProvider]`` on a GPU host (with the ``onnxruntime-gpu`` package in place of
    ``onnxruntime``); each must be available in the installed build."""
    provider_options: dict[str, dict[str, str]] = field(default_factory=dict)
    """Options per provider name (ONNX Runtime's own keys, e.g. ``{CUDAExecutionProvider:
    {device_id: "0"}}``)."""
    device: str = "cpu"
    """``runtime: torch`` only: torch device (``cpu``, ``cuda``, ``cuda:0``); ``openvino``: its
    device name (``CPU``, ``GPU``) when not ``cpu``."""
    num_threads: int = 1
    """Intra-op threads of the runtime (torch, ONNX Runtime, OpenVINO). The service is pinned to 2
    cores, but it shares them with the twin's rendering and the other services: two intra-op
    threads then wait for each other at every op (the second core is busy), and one thread halved
    the loop's frame → twist latency (p99 50 → 33 ms with torch, ``drs bench latency
    --perception-set num_threads=1``); alone on its cores, two are ~20 % faster."""
    num_interop_threads: int = 1
    """Inter-op threads: with ONNX Runtime ≥ 2 runs independent branches of a graph in parallel
    (the height ensemble's members; ``ExecutionMode.ORT_PARALLEL``); 1 runs them one after the
    other, which is faster for the shipped ensemble (1.2 against 3.4 ms, docs/perception.md)."""
    models_dir: str = "models/perception"
    wrist_after_scene: bool = True
    """A wrist frame waits for the scene frame of its stamp to be processed first (unless the
    scene camera is more than 1.5 frame periods behind): the one inference thread then never
    runs the height network while a scene frame servo waits for is on its way."""
    publish_hz: float = 30.0
    lost_timeout_s: float = 0.3
    tip_conf_threshold: float = 0.5
    tip_track_frames: int = 10
    """Scene frames in a row whose tip is measured by the fine stage alone, on the square around
    the last tip measurement (``Pipeline.track_tip``), before the full coarse + fine detection
    runs again; it also runs whenever the fine stage misses or the last measurement is older
    than ``tip_hint_max_age_s``. 0: the full detection on every frame. Saves the coarse stage,
    a third of a scene frame's CPU time, which the one inference thread needs at 30 + 30 Hz
    beside the twin's rendering (docs/index.md, latency)."""
    tip_hint_max_age_s: float = 0.1
    """Robot time after a tip measurement during which it is a hint (at the approach's image
    speeds the tip moves a few px in that time; the fine square is 64 px)."""
    light_threshold: float = 0.5
    light_min_area_px: float = 12.0
    light_open_px: int = 3
    light_centre: str = "image"
    """``image``: the centre of mass of the light's mask in the image (the seed's); ``surface``:
    the image of the mask's centroid on the plane ``z = surface_z_m`` seen through the scene
    camera's calibration ``scene_camera_path`` (:mod:`.surface`; removes the perspective offset
    of the image centroid)."""
    scene_camera_path: str = "models/jacobian/analytic.npz"
    surface_z_m: float = 0.07
    """Height of the tissue surface for ``light_centre: surface`` (world, m; the twin's samples
    lie 0.068-0.075 m up)."""
    scene_width: int = 640
    scene_height: int = 480
    kalman: KalmanConfig = field(default_factory=KalmanConfig)
    contact_fusion: ContactFusionConfig = field(default_factory=ContactFusionConfig)
    stats_period_s: float = 10.0

    def __post_init__(self) -> None:
        if self.runtime not in RUNTIMES:
            raise ConfigError(f"runtime must be one of {', '.join(RUNTIMES)}, got {self.runtime!r}")
        if not self.providers:
            raise ConfigError("providers must name at least one ONNX Runtime execution provider")
        if self.tip_track_frames < 0 or self.tip_hint_max_age_s < 0:
            raise ConfigError(f"tip_track_frames and tip_hint_max_age_s must be >= 0, "
                              f"got {self.tip_track_frames}, {self.tip_hint_max_age_s}")
