"""``uvc``: a camera through OpenCV's ``cv2.VideoCapture`` (a V4L2 device such as the scene
camera, a video file, or a stream URL). OpenCV is imported when the camera is opened.

A device (``/dev/videoN`` or a number) is live: read in a thread, each frame stamped with the
host time ``cv2.VideoCapture.read`` returned it at, minus ``latency_ms``. A file or URL is read
frame by frame when robot_io wants one (``live`` false)."""

from __future__ import annotations

import logging
import os
import re
from typing import Any

import numpy as np

from .base import CameraFrame, Intrinsics, host_ns
from .config import UvcConfig
from .errors import BackendUnavailableError, import_library

log = logging.getLogger(__name__)

_APIS = {"any": "CAP_ANY", "v4l2": "CAP_V4L2", "ffmpeg": "CAP_FFMPEG", "gstreamer": "CAP_GSTREAMER"}


def import_cv2() -> Any:
    """OpenCV, or BackendUnavailableError naming the fix."""
    return import_library("cv2", "uvc camera", "pip install opencv-python-headless (in drs-scan's base install)")


def _device_index(device: str) -> int | None:
    """The V4L2 index of ``/dev/videoN`` or ``N``, else None (a file or URL)."""
    m = re.fullmatch(r"(?:/dev/video)?(\d+)", device.strip())
    return int(m.group(1)) if m else None


def device_fix(device: str) -> str:
    """What to do when ``device`` does not open."""
    index = _device_index(device)
    if index is not None:
        return (f"connect the camera and check /dev/video{index} exists (v4l2-ctl --list-devices); "
                "add your user to group 'video' (sudo usermod -aG video $USER) or a udev rule "
                'SUBSYSTEM=="video4linux", MODE="0666" in /etc/udev/rules.d/99-drs-camera.rules')
    if "://" in device:
        return f"check the stream URL {device!r} is reachable from this host"
    return f"check the video file {device!r} exists and is readable"


class UvcCamera:
    """:class:`~services.robot_io.cameras.base.FrameSource` on ``cv2.VideoCapture``."""

    def __init__(self, name: str, cfg: UvcConfig) -> None:
        if not cfg.device:
            raise BackendUnavailableError(f"camera {name}: uvc.device is empty (set /dev/videoN, a file or a URL)")
        self.name, self.cfg = name, cfg
        self._cv2 = cv2 = import_cv2()
        index = _device_index(cfg.device)
        self.live = index is not None
        api = getattr(cv2, _APIS.get(cfg.api, "CAP_ANY"))
        if index is None and "://" not in cfg.device and not os.path.exists(cfg.device):
            raise BackendUnavailableError(f"camera {name}: {device_fix(cfg.device)}")
        self._cap = cv2.VideoCapture(index if index is not None else cfg.device, api)
        if not self._cap.isOpened():
            raise BackendUnavailableError(f"camera {name}: cannot open {cfg.device!r}: {device_fix(cfg.device)}")
        if self.live:
            self._configure()
        self.width = int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        self.height = int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self.fps = float(self._cap.get(cv2.CAP_PROP_FPS))
        self.backend_name = str(self._cap.getBackendName())
        self.frames = 0

    def _configure(self) -> None:
        cv2, cap, cfg = self._cv2, self._cap, self.cfg
        if cfg.fourcc:
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*cfg.fourcc.ljust(4)[:4]))
        if cfg.width_px:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, cfg.width_px)
        if cfg.height_px:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, cfg.height_px)
        if cfg.fps:
            cap.set(cv2.CAP_PROP_FPS, cfg.fps)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # the newest frame, not a queue of old ones
        if not cfg.auto_exposure:
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)  # V4L2: 1 = manual, 3 = aperture priority
            if not cap.set(cv2.CAP_PROP_EXPOSURE, cfg.exposure):
                log.warning("camera %s: the device refused exposure %s", self.name, cfg.exposure)

    def read(self) -> CameraFrame | None:
        """The next frame as RGB (or grey for a one-channel device); None at the end of a file."""
        ok, bgr = self._cap.read()
        stamp = host_ns() - int(self.cfg.latency_ms * 1e6)
        if not ok and not self.live and self.cfg.loop and self.frames > 0:
            self._cap.set(self._cv2.CAP_PROP_POS_FRAMES, 0)
            ok, bgr = self._cap.read()
        if not ok or bgr is None:
            return None
        self.frames += 1
        image = bgr if bgr.ndim == 2 else self._cv2.cvtColor(bgr, self._cv2.COLOR_BGR2RGB)
        self.width, self.height = image.shape[1], image.shape[0]
        return CameraFrame(np.ascontiguousarray(image), stamp)

    def intrinsics(self) -> Intrinsics:
        """The configured intrinsics (OpenCV cannot read a UVC camera's)."""
        return Intrinsics.from_config(self.cfg.intrinsics, self.width, self.height)

    def describe(self) -> dict[str, Any]:
        """OpenCV version and capture backend, device, frame size and rate."""
        return {"backend": "uvc", "device": self.cfg.device, "version": f"opencv {self._cv2.__version__}",
                "api": self.backend_name, "width": self.width, "height": self.height, "fps": self.fps}

    def close(self) -> None:
        """Release the capture."""
        self._cap.release()
