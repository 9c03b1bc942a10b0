"""robot_io's camera-only mode (``backend: cameras``): the cameras whose cable reaches this host,
without an arm.

The robot clock comes from the RobotState that the arm's robot_io publishes: each received
state's stamp and its host arrival time are one :class:`ClockMap` observation (arrival is late
by the network latency, which the largest-offset estimate discards). Until the first state
arrives no frame is published (a frame cannot be stamped). A file or recording source is read
at its ``hz`` of the mapped robot time.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

from common.bus import Bus, BusConfig, QoS, open_bus
from common.codec import DecodeCounter
from common.keys import Keys
from common.rate import StampRate, WallRate
from common.schemas import RobotState
from common.service import stop_event_on_signals

from .base import ClockMap, host_ns
from .config import CameraConfig
from .errors import BackendUnavailableError
from .factory import make_source
from .stream import SourceStream, camera_info

log = logging.getLogger(__name__)

POLL_HZ = 500.0
"""How often (wall time) the node looks for new frames and states."""


class CameraNode:
    """Publishes the enabled non-twin cameras of a :class:`RobotIoConfig` on the robot clock."""

    def __init__(self, cfg: Any, bus: Bus, keys: Keys) -> None:
        self.cfg, self.bus, self.keys = cfg, bus, keys
        self.clock = ClockMap()
        self.decode_errors = DecodeCounter(log)
        self._states = bus.subscribe(keys.robot_state, capacity=64)
        self.streams: list[SourceStream] = []
        self._info_rates: dict[str, StampRate | None] = {}
        self._info_seq: dict[str, int] = {}
        for name in ("scene", "wrist"):
            cam_cfg: CameraConfig = getattr(cfg, name)
            if not cam_cfg.enabled:
                continue
            if cam_cfg.source == "twin":
                raise BackendUnavailableError(
                    f"camera {name}: a camera-only robot_io cannot render the twin (source twin); "
                    f"set {name}.source to uvc, realsense or replay, or {name}.enabled=false")
            key = keys.camera_scene if name == "scene" else keys.camera_wrist
            from ..service import encode_frame

            self.streams.append(SourceStream(name, make_source(name, cam_cfg, prefix=keys.prefix), cam_cfg, key,
                                             self.clock, encode_frame))
            self._info_rates[name] = StampRate(cam_cfg.info_hz) if cam_cfg.info_hz > 0 else None
        if not self.streams:
            raise BackendUnavailableError("backend cameras: no camera enabled (scene and wrist both disabled)")
        self._token = bus.declare_token(keys.alive("robot_io_cameras"))
        self._stop = threading.Event()
        log.info("robot_io camera-only: %s", {s.name: s.source.describe().get("device") for s in self.streams})

    def _take_states(self) -> None:
        for item in self._states.drain():
            msg = self.decode_errors.decode(item.key, item.payload, RobotState)
            if msg is not None:
                self.clock.observe(msg.stamp_ns, item.wall_ns or host_ns())

    def step_once(self) -> int:
        """Take states, publish due frames and camera infos; returns the frames published."""
        self._take_states()
        if not self.clock.synced:
            return 0
        now = self.clock.to_robot(host_ns())
        n = 0
        for stream in self.streams:
            for img in stream.poll(now):
                self.bus.publish(stream.key, img, QoS.IMAGE)
                n += 1
            rate = self._info_rates[stream.name]
            if rate is not None and rate.due(now):
                desc = stream.source.describe()
                seq = self._info_seq.get(stream.name, 0)
                self._info_seq[stream.name] = seq + 1
                live = stream.reader is not None
                self.bus.publish(self.keys.camera_info(stream.name),
                                 camera_info(stream.name, stream.source.intrinsics(), stamp_ns=now, seq=seq,
                                             backend=str(desc["backend"]), device=str(desc["device"]),
                                             clock=self.clock if live else None), QoS.DATA)
        return n

    def run_loop(self, stop: threading.Event | None = None) -> None:
        """Poll until ``stop`` (or :meth:`close`)."""
        stop = stop or self._stop
        pacer = WallRate(POLL_HZ)
        while not (stop.is_set() or self._stop.is_set()):
            self.step_once()
            pacer.sleep()

    def close(self) -> None:
        """Stop and release the cameras."""
        self._stop.set()
        for stream in self.streams:
            stream.close()


def run_cameras(cfg: Any, bus_cfg: BusConfig) -> int:
    """Run the camera-only node until SIGINT/SIGTERM; returns the exit code."""
    stop = stop_event_on_signals()
    with open_bus(bus_cfg) as bus:
        node = CameraNode(cfg, bus, Keys(bus_cfg.key_prefix))
        try:
            node.run_loop(stop)
        finally:
            node.close()
    log.info("robot_io camera-only stopped")
    return 0
