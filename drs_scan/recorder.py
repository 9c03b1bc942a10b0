"""The session recorder: every key of a session into one MCAP file.

Messages are stored as JSON with their JSON Schema (channel per key). Camera frames become
``foxglove.CompressedImage`` (JPEG) so Foxglove shows them; they are thinned to ``image_hz`` of
robot time (0 keeps every frame). Malformed payloads are counted and logged, never fatal.
Run as ``python -m drs_scan.recorder`` (the supervisor's ``recorder`` program) or ``drs record``.
"""

from __future__ import annotations

import base64
import json
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2

from common import codec
from common.bus import Bus, BusConfig, open_bus
from common.keys import Keys
from common.mcap_log import McapLog
from common.rate import StampRate
from common.schemas import Image, Target
from common.service import service_main, stop_event_on_signals

log = logging.getLogger(__name__)

COMPRESSED_IMAGE_SCHEMA = {
    "title": "foxglove.CompressedImage",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
}


@dataclass
class RecorderConfig:
    """Session recorder settings."""

    out_dir: str = "runs/current/recordings"
    file_name: str = ""  # default: session-<wall time>.mcap
    image_hz: float = 5.0  # robot-time rate of recorded camera frames per camera (0 = all)
    jpeg_quality: int = 85
    fsync: bool = False


def compressed_image_json(img: Image, quality: int) -> bytes:
    """An :class:`Image` as a foxglove.CompressedImage JSON payload (JPEG)."""
    if img.encoding == "jpeg":
        data = img.data
    else:
        arr = img.to_array()
        bgr = cv2.cvtColor(arr, cv2.COLOR_RGB2BGR) if arr.ndim == 3 else arr
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise ValueError("JPEG encoding failed")
        data = buf.tobytes()
    body = {"timestamp": {"sec": img.stamp_ns // 1_000_000_000, "nsec": img.stamp_ns % 1_000_000_000},
            "frame_id": img.camera, "format": "jpeg", "data": base64.b64encode(data).decode("ascii")}
    return json.dumps(body, separators=(",", ":")).encode()


class Recorder:
    """Drains the bus into an :class:`McapLog` (call :meth:`poll` from one thread)."""

    def __init__(self, cfg: RecorderConfig, bus: Bus, keys: Keys, out: McapLog) -> None:
        self.cfg = cfg
        self.out = out
        self.decoder = codec.DecodeCounter(log)
        # images in small rings (latest wins), everything else in deep ones
        self.image_box = bus.subscribe(f"{keys.prefix}/camera/**", capacity=8)
        self.data_boxes = [bus.subscribe(f"{keys.prefix}/{area}/**", capacity=8192)
                           for area in ("robot", "perception", "servo", "spectro", "sim")]
        self.image_rates: dict[str, StampRate] = {}
        self.target_key = keys.target

    def poll(self) -> int:
        """Write everything waiting; return how many messages were written."""
        n = 0
        for box in self.data_boxes:
            for rx in box.drain():
                msg = self._decode(rx.key, rx.payload)
                if msg is not None:
                    self.out.write_message(rx.key, msg, log_time_ns=rx.wall_ns)
                    n += 1
        for rx in self.image_box.drain():
            n += self._write_image(rx.key, rx.payload, rx.wall_ns)
        return n

    def close(self) -> None:
        """Write what the recording lacks as its ``recorder`` metadata record (``messages``
        written; per key, as JSON, ``malformed`` payloads and ``missed`` messages: gaps in the
        publishers' sequence numbers, lost before they reached the recorder), then close the file."""
        if self.out.closed:
            return
        self.out.add_metadata("recorder", {
            "messages": str(self.out.count),
            "malformed": json.dumps(dict(self.decoder.counts), sort_keys=True),
            "missed": json.dumps(dict(self.decoder.missed), sort_keys=True),
        })
        self.out.close()

    def _decode(self, key: str, payload: bytes) -> object | None:
        try:
            if key == self.target_key:  # people type targets as JSON
                return codec.decode_text_or_msgpack(payload, Target)
            msg = codec.decode(payload)
        except codec.DecodeError as exc:
            self.decoder.reject(key, str(exc))
            return None
        self.decoder.track(key, msg)
        return msg

    def _write_image(self, key: str, payload: bytes, wall_ns: int) -> int:
        img = self.decoder.decode(key, payload, Image)
        if img is None:
            return 0
        if self.cfg.image_hz > 0:
            rate = self.image_rates.setdefault(key, StampRate(self.cfg.image_hz))
            if not rate.due(img.stamp_ns):
                return 0
        try:
            data = compressed_image_json(img, self.cfg.jpeg_quality)
        except ValueError as exc:
            self.decoder.reject(key, str(exc))
            return 0
        self.out.write(key, "foxglove.CompressedImage", COMPRESSED_IMAGE_SCHEMA, data,
                       log_time_ns=wall_ns, publish_time_ns=img.stamp_ns)
        return 1


def recording_path(cfg: RecorderConfig) -> Path:
    """Where this session's file goes."""
    name = cfg.file_name or time.strftime("session-%Y%m%d-%H%M%S.mcap")
    return Path(cfg.out_dir) / name


def bootstrap(cfg: RecorderConfig, *, bus: Bus, keys: Keys | None = None,
              out: McapLog | None = None) -> Recorder:
    """Wire a recorder to a bus (tests pass a FakeBus and a temporary McapLog)."""
    keys = keys or Keys()
    out = out or McapLog(recording_path(cfg), fsync=cfg.fsync)
    bus.declare_token(keys.alive("recorder"))
    return Recorder(cfg, bus, keys, out)


def run(cfg: RecorderConfig, bus_cfg: BusConfig, stop: threading.Event | None = None) -> int:
    """Record until SIGINT/SIGTERM (or ``stop``)."""
    stop = stop or stop_event_on_signals()
    with open_bus(bus_cfg) as bus:
        rec = bootstrap(cfg, bus=bus, keys=Keys(bus_cfg.key_prefix))
        log.info("recording to %s", rec.out.path)
        try:
            while not stop.is_set():
                if rec.poll() == 0:
                    stop.wait(0.02)
            rec.poll()
        finally:
            rec.close()
            log.info("recorded %d messages to %s (%d malformed, %d never arrived: %s)", rec.out.count,
                     rec.out.path, rec.decoder.total, sum(rec.decoder.missed.values()), dict(rec.decoder.missed))
    return 0


def main() -> int:
    return service_main("recorder", RecorderConfig, run)


if __name__ == "__main__":
    raise SystemExit(main())
