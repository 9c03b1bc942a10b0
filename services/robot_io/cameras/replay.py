"""``replay``: camera frames from a session recording (MCAP), in recorded order.

Two payloads are read: ``foxglove.CompressedImage`` (the recorder's frames, JPEG in base64; the
recording's robot-time stamp is in ``timestamp``) and ``drs.Image`` (a message written with
:meth:`common.mcap_log.McapLog.write_message`; rgb8/mono8 exact). The frames are republished
as if taken now: stamped with the robot time at which robot_io publishes them (``live`` false).
:attr:`ReplayCamera.recorded_stamps_ns` keeps their original stamps.
"""

from __future__ import annotations

import base64
import logging
from typing import Any

import numpy as np

from common.mcap_log import McapLogError, read_messages

from .base import CameraFrame, Intrinsics, host_ns
from .config import ReplayConfig
from .errors import BackendUnavailableError

log = logging.getLogger(__name__)


def _decode(schema: str, body: dict[str, Any]) -> tuple[np.ndarray, int]:
    """(pixels, recorded robot stamp) of one recorded frame."""
    if schema == "drs.Image":
        from common.schemas import Image

        img = Image(int(body["stamp_ns"]), int(body["seq"]), str(body["camera"]), int(body["width"]),
                    int(body["height"]), str(body["encoding"]), base64.b64decode(body["data"]))
        return img.to_array().copy(), img.stamp_ns
    if schema == "foxglove.CompressedImage":
        import cv2

        arr = cv2.imdecode(np.frombuffer(base64.b64decode(body["data"]), np.uint8), cv2.IMREAD_UNCHANGED)
        if arr is None:
            raise ValueError("recorded JPEG cannot be decoded")
        if arr.ndim == 3:
            arr = cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)
        ts = body.get("timestamp", {})
        return arr, int(ts.get("sec", 0)) * 1_000_000_000 + int(ts.get("nsec", 0))
    raise ValueError(f"not a camera frame schema: {schema!r}")


class ReplayCamera:
    """:class:`~services.robot_io.cameras.base.FrameSource` over a recording's frames."""

    live = False

    def __init__(self, name: str, cfg: ReplayConfig, prefix: str = "drs") -> None:
        if not cfg.file:
            raise BackendUnavailableError(f"camera {name}: replay.file is empty (name a session MCAP file)")
        self.name, self.cfg = name, cfg
        self.topic = cfg.topic or f"{prefix}/camera/{name}"
        try:
            self._messages = [m for m in read_messages(cfg.file, {self.topic})
                              if m.schema_name in ("drs.Image", "foxglove.CompressedImage")]
        except McapLogError as exc:
            raise BackendUnavailableError(f"camera {name}: cannot read recording {cfg.file}: {exc}") from exc
        if not self._messages:
            raise BackendUnavailableError(f"camera {name}: no frames on {self.topic!r} in {cfg.file}")
        self._next = 0
        self.recorded_stamps_ns: list[int] = []
        first, _ = _decode(self._messages[0].schema_name, self._messages[0].json())
        self.height, self.width = first.shape[:2]

    def read(self) -> CameraFrame | None:
        """The next recorded frame (None at the end unless ``loop``); a frame that does not
        decode is logged and skipped."""
        while True:
            if self._next >= len(self._messages):
                if not self.cfg.loop:
                    return None
                self._next = 0
            msg = self._messages[self._next]
            self._next += 1
            try:
                pixels, stamp = _decode(msg.schema_name, msg.json())
            except (ValueError, KeyError, TypeError) as exc:
                log.warning("camera %s: recorded frame %d skipped: %s", self.name, self._next - 1, exc)
                continue
            self.recorded_stamps_ns.append(stamp)
            return CameraFrame(pixels, host_ns())

    def intrinsics(self) -> Intrinsics:
        """The configured intrinsics (a recording of frames carries none)."""
        return Intrinsics.from_config(self.cfg.intrinsics, self.width, self.height)

    def describe(self) -> dict[str, Any]:
        """The file, topic, frame count and size."""
        return {"backend": "replay", "device": f"{self.cfg.file} [{self.topic}]", "version": "mcap",
                "frames": len(self._messages), "width": self.width, "height": self.height, "fps": 0.0}

    def close(self) -> None:
        """Nothing to release."""
