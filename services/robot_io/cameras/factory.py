"""The one factory of camera sources, and the probe ``drs rig check`` runs on each camera."""

from __future__ import annotations

import logging
from typing import Any

from .base import CameraProbe, FrameSource, Intrinsics
from .config import SOURCES, CameraConfig
from .errors import BackendUnavailableError

log = logging.getLogger(__name__)


def make_source(name: str, cfg: CameraConfig, *, prefix: str = "drs") -> FrameSource:
    """Open the real camera source named by ``cfg.source`` (``uvc``, ``realsense``, ``replay``);
    each library is imported here, lazily. Raises :class:`BackendUnavailableError` naming the
    fix when the library, the device or the file is missing. ``twin`` cameras come from the
    twin itself (:func:`twin_camera`)."""
    if cfg.source == "uvc":
        from .uvc import UvcCamera

        return UvcCamera(name, cfg.uvc)
    if cfg.source == "realsense":
        from .realsense import RealsenseCamera

        return RealsenseCamera(name, cfg.realsense)
    if cfg.source == "replay":
        from .replay import ReplayCamera

        return ReplayCamera(name, cfg.replay, prefix)
    if cfg.source == "twin":
        raise BackendUnavailableError(f"camera {name}: source twin renders in the MuJoCo twin: run robot_io "
                                      "with backend sim (or choose uvc, realsense or replay)")
    raise BackendUnavailableError(f"camera {name}: unknown source {cfg.source!r} (one of {', '.join(SOURCES)})")


def twin_camera(name: str, twin: Any) -> Any:
    """The twin's own camera ``name`` (its render path untouched), or BackendUnavailableError."""
    cams = getattr(twin, "cameras", None) or {}
    if name not in cams:
        raise BackendUnavailableError(f"camera {name}: the twin has no camera {name!r} (has {sorted(cams)})")
    return cams[name]


def twin_intrinsics(name: str, twin: Any, cam: Any) -> Intrinsics:
    """Intrinsics of a twin camera: a pinhole of the model camera's vertical field of view
    (MuJoCo's cameras have square pixels and no distortion); zeros if the twin has no model."""
    model = getattr(twin, "model", None)
    if model is None:
        return Intrinsics(int(cam.width), int(cam.height))
    fovy = float(model.cam_fovy[model.camera(name).id])
    return Intrinsics.from_fovy(int(cam.width), int(cam.height), fovy)


def probe_camera(name: str, cfg: CameraConfig, *, twin: Any = None, prefix: str = "drs",
                 frames: int = 5) -> CameraProbe:
    """Open camera ``name``, read up to ``frames`` frames and measure their host-clock rate;
    the camera is closed again. A missing library or device gives ``found=False`` and its fix."""
    if not cfg.enabled:
        return CameraProbe(name, cfg.source, False, fix="disabled in the configuration (enabled: false)")
    if cfg.source == "twin":
        if twin is None:
            return CameraProbe(name, "twin", False, fix="source twin needs backend sim")
        cam = twin_camera(name, twin)
        intr = twin_intrinsics(name, twin, cam)
        return CameraProbe(name, "twin", True, device=f"MuJoCo camera {name!r}", version=_mujoco_version(),
                           width=int(cam.width), height=int(cam.height), fps=cfg.hz,
                           details={"intrinsics": intr.__dict__, "rate": "rendered at hz of robot time"})
    try:
        src = make_source(name, cfg, prefix=prefix)
    except BackendUnavailableError as exc:
        return CameraProbe(name, cfg.source, False, fix=str(exc))
    try:
        stamps = []
        for _ in range(frames):
            frame = src.read()
            if frame is None:
                break
            stamps.append(frame.host_ns)
        desc = src.describe()
        fps = float(desc.get("fps") or 0.0)
        if src.live and len(stamps) >= 2 and stamps[-1] > stamps[0]:
            fps = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1e9)
        found = bool(stamps)
        return CameraProbe(name, cfg.source, found, device=str(desc.get("device", "")),
                           version=str(desc.get("version", "")), width=src.width, height=src.height, fps=fps,
                           fix="" if found else "opened but delivered no frame: check the cable, exposure and trigger",
                           details={"intrinsics": src.intrinsics().__dict__, "frames_read": len(stamps)})
    finally:
        src.close()


def _mujoco_version() -> str:
    try:
        import mujoco

        return f"mujoco {mujoco.__version__}"
    except ImportError:
        return "mujoco not installed"
