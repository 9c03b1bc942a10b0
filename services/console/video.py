"""Camera frames for the pages: the newest frame of each camera as a JPEG packet, encoded once
for every page that watches it, at most ``max_fps`` (wall), and only while a page watches.

A packet is ``[4-byte big-endian header length][JSON header][JPEG]``; the header holds the camera,
the frame's ``seq`` and ``stamp_ns`` (robot time), ``rx_ms`` (wall clock, ms since the epoch, when
the console received it: the page measures the frame-to-screen delay against it on one host),
``age_ms`` (robot time from the frame's render to its receipt, against the newest robot state), the
image size and the overlay (tip and light centre) current when it was encoded.
"""

from __future__ import annotations

import json
import logging
import struct
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from common.schemas import Image

from .config import VideoConfig

log = logging.getLogger(__name__)
CAMERAS = ("scene", "wrist")


@dataclass(frozen=True)
class Frame:
    """One encoded frame (``seq`` counts the hub's packets of that camera)."""

    seq: int
    packet: bytes


def encode_jpeg(img: Image, quality: int) -> bytes:
    """The frame as JPEG bytes (a JPEG frame is passed through as it is)."""
    if img.encoding == "jpeg":
        return bytes(img.data)
    arr = img.to_array()
    if arr.ndim == 3:
        arr = cv2.cvtColor(arr, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(arr), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"JPEG encoding of a {img.width}x{img.height} {img.encoding} frame failed")
    return buf.tobytes()


def pack(header: dict[str, Any], jpeg: bytes) -> bytes:
    """A packet (see the module doc)."""
    head = json.dumps(header, separators=(",", ":")).encode()
    return struct.pack(">I", len(head)) + head + jpeg


def unpack(packet: bytes) -> tuple[dict[str, Any], bytes]:
    """Header and JPEG of a packet (tests and tools)."""
    (n,) = struct.unpack(">I", packet[:4])
    return json.loads(packet[4:4 + n]), packet[4 + n:]


class VideoHub:
    """The newest frame per camera, thread-safe. The bus's delivery thread calls
    :meth:`on_image`; each watching page registers a ``notify`` callable with :meth:`listen`."""

    def __init__(self, cfg: VideoConfig) -> None:
        self.cfg = cfg
        self._lock = threading.Lock()
        self._frames: dict[str, Frame] = {}
        self._listeners: dict[str, set[Callable[[], None]]] = {c: set() for c in CAMERAS}
        self._last_ms: dict[str, float] = {}
        self.encoded = dict.fromkeys(CAMERAS, 0)
        self.failed = 0
        self.on_first_listener: Callable[[str], None] | None = None
        """Called (outside the lock) when a camera gets its first listener ever."""
        self._ever: set[str] = set()

    def max_fps(self, camera: str) -> float:
        return self.cfg.scene_max_fps if camera == "scene" else self.cfg.wrist_max_fps

    def listen(self, camera: str, notify: Callable[[], None]) -> None:
        """Call ``notify()`` (from the bus's thread) whenever a new frame of ``camera`` is ready."""
        with self._lock:
            self._listeners[camera].add(notify)
            first = camera not in self._ever
            self._ever.add(camera)
        if first and self.on_first_listener is not None:
            self.on_first_listener(camera)

    def unlisten(self, camera: str, notify: Callable[[], None]) -> None:
        with self._lock:
            self._listeners[camera].discard(notify)

    def watched(self, camera: str) -> bool:
        """True while at least one page watches ``camera``."""
        with self._lock:
            return bool(self._listeners[camera])

    def due(self, camera: str, rx_ms: float) -> bool:
        """True if a frame of ``camera`` arriving at ``rx_ms`` would be sent (a page watches it and
        the rate allows): the caller skips decoding the others."""
        if not self.watched(camera):
            return False
        fps = self.max_fps(camera)
        last = self._last_ms.get(camera)
        return fps > 0 and (last is None or rx_ms - last >= 1000.0 / fps * 0.9)

    def on_image(self, camera: str, img: Image, rx_ms: float, overlay: dict[str, Any],
                 robot_now_ns: int | None = None) -> bool:
        """Encode ``img`` if a page watches and the rate allows; True if a packet was made.
        ``robot_now_ns``: the newest robot time when it arrived (the header's ``age_ms``: robot
        time from render to the console)."""
        if not self.due(camera, rx_ms):
            return False
        try:
            jpeg = encode_jpeg(img, self.cfg.jpeg_quality)
        except ValueError as exc:  # a malformed frame is dropped, never fatal
            self.failed += 1
            log.warning("%s frame %d dropped: %s", camera, img.seq, exc)
            return False
        self._last_ms[camera] = rx_ms
        header = {"camera": camera, "seq": img.seq, "stamp_ns": img.stamp_ns, "rx_ms": rx_ms,
                  "width": img.width, "height": img.height, "overlay": overlay,
                  "age_ms": round((robot_now_ns - img.stamp_ns) / 1e6, 2) if robot_now_ns is not None else None}
        with self._lock:
            n = self.encoded[camera] = self.encoded[camera] + 1
            self._frames[camera] = Frame(n, pack(header, jpeg))
            listeners = list(self._listeners[camera])
        for notify in listeners:
            notify()
        return True

    def latest(self, camera: str) -> Frame | None:
        """The newest packet of ``camera`` (None before the first)."""
        with self._lock:
            return self._frames.get(camera)
