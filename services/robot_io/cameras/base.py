"""What every camera source gives robot_io: frames with their host capture time, intrinsics,
a description for ``drs rig check``; and the mapping of the host clock onto the robot clock.

Clock mapping (docs/robot_io.md, Cameras): a real camera timestamps a frame on the host's
monotonic clock (``time.monotonic_ns``; RealSense's ``global_time`` domain is converted to it).
:class:`ClockMap` keeps ``offset = robot_ns - host_ns`` from pairs observed at the same moment:
in robot_io with an arm, the robot time read after each control step and the host time of that
read; in a camera-only robot_io, each received RobotState's stamp and its host arrival time.
An observation comes late by its latency (the read, the network), which only lowers
``robot_ns - host_ns``, so the estimate is the *largest* offset of the last ``window``
observations (the least delayed one); ``spread_ns`` (largest - smallest) says how much the
observations scatter. A frame taken at host time ``h`` is stamped ``h + offset``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from .config import IntrinsicsConfig

log = logging.getLogger(__name__)


def host_ns() -> int:
    """The host clock every camera stamps on: ``time.monotonic_ns()``."""
    return time.monotonic_ns()


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the published image (pixels; u right, v down, pixel centres at
    integers); zeros = unknown."""

    width: int
    height: int
    fx_px: float = 0.0
    fy_px: float = 0.0
    cx_px: float = 0.0
    cy_px: float = 0.0
    distortion_model: str = "none"
    distortion: tuple[float, ...] = ()

    @staticmethod
    def from_config(cfg: IntrinsicsConfig, width: int, height: int) -> Intrinsics:
        """Intrinsics given in a camera's configuration, for a ``width`` x ``height`` image."""
        return Intrinsics(width, height, cfg.fx_px, cfg.fy_px, cfg.cx_px, cfg.cy_px,
                          cfg.distortion_model, tuple(cfg.distortion))

    @staticmethod
    def from_fovy(width: int, height: int, fovy_deg: float) -> Intrinsics:
        """A distortion-free pinhole with square pixels and vertical field of view ``fovy_deg``
        (the twin's cameras; optical centre at the image centre)."""
        f = 0.5 * height / float(np.tan(np.deg2rad(fovy_deg) / 2))
        return Intrinsics(width, height, f, f, (width - 1) / 2, (height - 1) / 2)


@dataclass(frozen=True)
class CameraFrame:
    """One frame of a real camera: uint8 (H, W, 3) RGB or (H, W) grey, and the host time
    (``host_ns`` clock) of its exposure."""

    image: np.ndarray
    host_ns: int


@dataclass
class CameraProbe:
    """What ``drs rig check`` reports about one camera."""

    name: str
    source: str
    found: bool
    device: str = ""
    version: str = ""
    width: int = 0
    height: int = 0
    fps: float = 0.0
    fix: str = ""
    details: dict[str, Any] = field(default_factory=dict)


class FrameSource(Protocol):
    """A real camera source (uvc, realsense, replay)."""

    name: str
    width: int
    height: int
    live: bool
    """True for a device that delivers frames on its own clock (read in a thread, stamped with
    its host capture time); false for files and recordings (read when a frame is due, stamped
    with the robot time it is published at)."""

    def read(self) -> CameraFrame | None:
        """The next frame (blocking up to the source's timeout); None at the end of a file."""

    def intrinsics(self) -> Intrinsics:
        """Intrinsics of the frames :meth:`read` returns."""

    def describe(self) -> dict[str, Any]:
        """Backend, device, library version, frame size and rate."""

    def close(self) -> None:
        """Release the device."""


class ClockMap:
    """``robot_ns = host_ns + offset``; offset = the largest ``robot - host`` of the last
    ``window`` observations (see the module docstring)."""

    def __init__(self, window: int = 200) -> None:
        self._obs: deque[int] = deque(maxlen=window)
        self._lock = threading.Lock()

    def observe(self, robot_ns: int, at_host_ns: int) -> None:
        """A robot time and the host time it was seen at."""
        with self._lock:
            if self._obs and robot_ns - at_host_ns < min(self._obs) - 1_000_000_000:
                self._obs.clear()  # the robot clock restarted (a reset): forget the old offsets
            self._obs.append(robot_ns - at_host_ns)

    @property
    def synced(self) -> bool:
        """Whether any observation has been made."""
        return bool(self._obs)

    @property
    def offset_ns(self) -> int:
        """Current estimate of ``robot - host`` (0 before any observation)."""
        with self._lock:
            return max(self._obs) if self._obs else 0

    @property
    def spread_ns(self) -> int:
        """Largest minus smallest offset in the window: how much the observations scatter."""
        with self._lock:
            return (max(self._obs) - min(self._obs)) if self._obs else 0

    def to_robot(self, at_host_ns: int) -> int:
        """Robot time of host time ``at_host_ns``."""
        return at_host_ns + self.offset_ns


class ThreadedReader:
    """Reads a live :class:`FrameSource` in its own thread and keeps only the newest frame, so
    the control loop never waits on a camera."""

    def __init__(self, source: FrameSource) -> None:
        self.source = source
        self.frames = 0
        self.errors = 0
        self._latest: CameraFrame | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"camera-{source.name}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                frame = self.source.read()
            except Exception:  # a device error is logged and counted; the reader keeps trying
                self.errors += 1
                log.exception("camera %s: read failed", self.source.name)
                self._stop.wait(0.1)
                continue
            if frame is None:
                self._stop.wait(0.01)
                continue
            with self._lock:
                self._latest = frame
                self.frames += 1

    def take(self) -> CameraFrame | None:
        """The newest frame not taken yet, or None."""
        with self._lock:
            frame, self._latest = self._latest, None
        return frame

    def close(self) -> None:
        """Stop the thread and release the device."""
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.source.close()
