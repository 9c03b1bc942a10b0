"""Publication of a real camera source on the robot clock, and CameraInfo messages.

:class:`SourceStream` has the interface of robot_io's ``CameraStream`` (``poll(now_ns)``,
``reset()``, ``name``, ``key``): a live source is read in its own thread and its newest frame is
published once new, at most ``hz`` of robot time, stamped ``ClockMap.to_robot(host capture
time)``; a file or recording is read when a frame is due and stamped with that robot time.
"""

from __future__ import annotations

import logging
from typing import Any

from common.rate import StampRate
from common.schemas import CameraInfo, Image

from .base import ClockMap, FrameSource, Intrinsics, ThreadedReader
from .config import CameraConfig

log = logging.getLogger(__name__)


def camera_info(name: str, intr: Intrinsics, *, stamp_ns: int, seq: int, backend: str, device: str,
                clock: ClockMap | None) -> CameraInfo:
    """A :class:`CameraInfo` message of camera ``name``."""
    return CameraInfo(stamp_ns=stamp_ns, seq=seq, camera=name, width=intr.width, height=intr.height,
                      fx_px=intr.fx_px, fy_px=intr.fy_px, cx_px=intr.cx_px, cy_px=intr.cy_px,
                      distortion_model=intr.distortion_model, distortion=list(intr.distortion),
                      backend=backend, device=device,
                      clock_offset_ns=clock.offset_ns if clock is not None else 0,
                      clock_spread_ns=clock.spread_ns if clock is not None else 0)


class SourceStream:
    """One real camera's frames as :class:`Image` messages on robot time."""

    def __init__(self, name: str, source: FrameSource, cfg: CameraConfig, key: str, clock: ClockMap,
                 encode: Any) -> None:
        self.name, self.source, self.cfg, self.key, self.clock = name, source, cfg, key, clock
        self._encode = encode
        self.seq = 0
        self.period_ns = int(round(1e9 / cfg.hz))
        self._last_stamp: int | None = None
        self.rate = StampRate(cfg.hz)
        self.reader = ThreadedReader(source) if source.live else None
        self.stale = 0
        """Live frames dropped because their mapped stamp was not after the previous one."""
        self.ended = False

    def _image(self, pixels: Any, stamp_ns: int) -> Image:
        img = self._encode(pixels, self.cfg, stamp_ns=stamp_ns, seq=self.seq, name=self.name)
        self.seq += 1
        self._last_stamp = stamp_ns
        return img

    def poll(self, now_ns: int) -> list[Image]:
        """Frames to publish at robot time ``now_ns``."""
        if self.reader is not None:
            return self._poll_live(now_ns)
        if not self.rate.due(now_ns):
            return []
        frame = self.source.read()
        if frame is None:
            if not self.ended:
                log.info("camera %s: source ended", self.name)
            self.ended = True
            return []
        return [self._image(frame.image, now_ns)]

    def _poll_live(self, now_ns: int) -> list[Image]:
        assert self.reader is not None
        if not self.clock.synced:
            return []
        if self._last_stamp is not None and now_ns - self._last_stamp < int(self.period_ns * 0.9):
            return []
        frame = self.reader.take()
        if frame is None:
            return []
        stamp = min(self.clock.to_robot(frame.host_ns), now_ns)
        if self._last_stamp is not None and stamp <= self._last_stamp:
            self.stale += 1
            return []
        return [self._image(frame.image, stamp)]

    def reset(self) -> None:
        """After a robot-clock reset: forget the previous stamp."""
        self._last_stamp = None

    def close(self) -> None:
        """Stop reading and release the device."""
        if self.reader is not None:
            self.reader.close()
        else:
            self.source.close()
