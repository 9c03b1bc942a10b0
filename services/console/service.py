"""The console service: wires the core to the bus (the web server is :mod:`.web`).

Subscribes ``keys.robot_state``, ``keys.servo_status``, ``keys.features``, ``keys.target`` (any
sender's lines, shown as the planned path), ``keys.spectrum``, and ``keys.camera_scene`` and
``keys.camera_wrist`` once a page first watches them (newest frame wins); watches
``keys.alive("*")``; publishes ``Target`` on ``keys.target`` and ``EStop`` on ``keys.estop`` (``QoS.CONTROL``); asks
``keys.servo_cmd("abort")``; declares ``keys.alive("console")``. Malformed input is logged and
counted, never fatal.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

from common.bus import Bus, BusConfig, QoS, Received, open_bus
from common.codec import DecodeCounter
from common.errors import ConfigError, DecodeError, QueryError
from common.keys import Keys
from common.schemas import EStop, Features, Image, Request, RobotState, ServoStatus, Spectrum

from .config import ConsoleConfig
from .core import (
    AccessPolicy,
    CommandError,
    CommandKind,
    CommandLog,
    ConsoleState,
    ReleaseGate,
    area_from_command,
    command_kind,
    parse_area,
    target_from_command,
)
from .reports import list_reports
from .video import VideoHub

log = logging.getLogger(__name__)
ABORT_TIMEOUT_S = 3.0


def read_token(cfg: ConsoleConfig) -> str:
    """The access token: ``token_file``'s content (stripped) if given, else ``token``."""
    if not cfg.token_file:
        return cfg.token
    try:
        token = Path(cfg.token_file).read_text().strip()
    except OSError as exc:
        raise ConfigError(f"console: cannot read token_file {cfg.token_file}: {exc}") from exc
    if not token:
        raise ConfigError(f"console: token_file {cfg.token_file} is empty")
    return token


class ConsoleService:
    """One console on a bus: feeds :class:`ConsoleState` and the :class:`VideoHub` from the bus's
    delivery threads, and carries out the pages' commands (:meth:`command`)."""

    def __init__(self, cfg: ConsoleConfig, bus: Bus, keys: Keys, token: str = "",
                 command_sink: Callable[[str], None] | None = None,
                 wall_clock: Callable[[], float] = time.monotonic,
                 epoch_ms: Callable[[], float] = lambda: time.time() * 1000.0) -> None:
        self.cfg = cfg
        self.access = AccessPolicy(cfg.host, token)
        self.bus = bus
        self.keys = keys
        self.wall_clock = wall_clock
        self.epoch_ms = epoch_ms
        self.state = ConsoleState(cfg)
        self.video = VideoHub(cfg.video)
        self.commands = CommandLog(command_sink)
        self.gate = ReleaseGate(cfg.release_confirm_s, wall_clock)
        self.decoder = DecodeCounter(log)
        self._inboxes = [
            bus.subscribe(keys.robot_state, 8, self._feed(RobotState, self.state.on_robot_state)),
            bus.subscribe(keys.servo_status, 32, self._feed(ServoStatus, self.state.on_servo_status)),
            bus.subscribe(keys.features, 8, self._feed(Features, self.state.on_features)),
            bus.subscribe(keys.spectrum, 32, self._feed(Spectrum, self.state.on_spectrum)),
            bus.subscribe(keys.target, 16, self._on_target),
        ]
        self._camera_keys = {"scene": keys.camera_scene, "wrist": keys.camera_wrist}
        self._cameras_lock = threading.Lock()
        self.video.on_first_listener = self._subscribe_camera
        self.alive_watch = bus.watch_liveliness(keys.alive("*"))
        self.token = bus.declare_token(keys.alive("console"))

    # ------------------------------------------------------------------ bus feeds

    def _feed(self, cls: type, sink: Callable[[Any], None]) -> Callable[[Received], None]:
        def handle(rx: Received) -> None:
            msg = self.decoder.decode(rx.key, rx.payload, cls)
            if msg is not None:
                sink(msg)
        return handle

    def _on_target(self, rx: Received) -> None:
        from services.servo.target import parse_target  # the one parser of targets (msgpack or JSON)

        try:
            t = parse_target(rx.payload)
        except DecodeError as exc:
            area = parse_area(rx.payload)  # an area target (issue 24) shares the key
            if area is None:
                self.decoder.reject(rx.key, str(exc))
            elif area.line_id:
                self.state.on_target(area)
            return
        if t.line_id:  # servo names an unnamed line itself; its status shows it then
            self.state.on_target(t)

    def _subscribe_camera(self, camera: str) -> None:
        """Subscribe to a camera when a page first watches it: until then no frame crosses the
        link to the console (robot_io sends each subscriber its own copy, ~28 MB/s of rgb8 for
        the scene camera alone)."""
        with self._cameras_lock:
            key = self._camera_keys.pop(camera, None)
            if key is not None:
                self._inboxes.append(self.bus.subscribe(key, 2, self._on_frame(camera)))

    def _on_frame(self, camera: str) -> Callable[[Received], None]:
        def handle(rx: Received) -> None:
            rx_ms = self.epoch_ms()
            if not self.video.due(camera, rx_ms):
                return  # nobody watches, or over the rate: not even decoded
            img = self.decoder.decode(rx.key, rx.payload, Image)
            if img is not None:
                self.video.on_image(camera, img, rx_ms, self.state.overlay(), self.state.robot_stamp_ns())
        return handle

    # ------------------------------------------------------------------ views

    def snapshot(self) -> dict[str, Any]:
        """Everything a page shows but the video."""
        snap = self.state.snapshot()
        self.state.set_alive([k.rsplit("/", 1)[-1] for k in self.alive_watch.alive_keys()])
        snap["commands"] = self.commands.recent()[-15:]
        snap["rejected_payloads"] = dict(self.decoder.counts)
        snap["tissues"] = list(self.cfg.tissues)
        snap["token_required"] = self.access.required
        return snap

    def reports(self) -> list[dict[str, Any]]:
        """Past sessions' reports (newest first)."""
        return list_reports(Path(self.cfg.reports_dir)) if self.cfg.reports_dir else []

    # ------------------------------------------------------------------ commands

    def command(self, body: Any, origin: str) -> dict[str, Any]:
        """Carry out one page command (``{"type": ..., ...}``) from ``origin`` (the client's
        address); returns ``{"ok": True, ...}`` or ``{"ok": False, "error": why}``. Every command
        is logged with its origin and outcome."""
        kind_name = body.get("type") if isinstance(body, dict) else None
        args = {k: v for k, v in body.items() if k not in ("type", "id")} if isinstance(body, dict) else {}
        try:
            kind = command_kind(body)
            reply = self._dispatch(kind, body, origin)
        except (CommandError, QueryError) as exc:
            self.commands.record(origin, str(kind_name), False, str(exc), self.wall_clock(),
                                 self.state.robot_stamp_ns(), args)
            return {"ok": False, "error": str(exc)}
        self.commands.record(origin, kind.value, True, reply.pop("detail", ""), self.wall_clock(),
                             self.state.robot_stamp_ns(), args)
        return {"ok": True, **reply}

    def _dispatch(self, kind: CommandKind, body: dict[str, Any], origin: str) -> dict[str, Any]:
        if kind is CommandKind.ESTOP:
            self.state.on_estop_command()
            reason = str(body.get("reason") or "operator")
            self.bus.publish(self.keys.estop, EStop(True, f"console: {reason}", f"console {origin}",
                                                    self.state.robot_stamp_ns() or 0), QoS.CONTROL)
            return {"detail": "e-stop engaged"}
        if kind is CommandKind.LINE:
            t = target_from_command(body, f"console-{uuid.uuid4().hex[:8]}")
            self.state.on_target(t, from_console=True)
            self.bus.publish(self.keys.target, t)
            return {"line_id": t.line_id, "detail": f"line {t.line_id} {t.start_px} -> {t.end_px} "
                                                    f"at {t.speed_mm_s} mm/s, tissue {t.sample_id or '(robot)'}"}
        if kind is CommandKind.AREA:
            area = area_from_command(body, f"console-area-{uuid.uuid4().hex[:8]}")
            self.state.on_target(area, from_console=True)
            self.bus.publish(self.keys.target, area.payload())
            return {"line_id": area.line_id, "detail": f"area {area.line_id} of {len(area.polygon_px)} vertices, "
                                                       f"{area.spacing_mm} mm spacing at {area.speed_mm_s} mm/s, "
                                                       f"tissue {area.sample_id or '(robot)'}"}
        if kind is CommandKind.ABORT:
            reply = self.bus.query(self.keys.servo_cmd("abort"),
                                   Request("abort", {"reason": f"operator abort from the console ({origin})"}),
                                   timeout_s=ABORT_TIMEOUT_S)
            if not reply.ok:
                raise CommandError(f"servo refused the abort: {reply.error}")
            return {"servo": reply.data, "detail": f"abort: {reply.data}"}
        if kind is CommandKind.RELEASE_REQUEST:
            return {"nonce": self.gate.request(), "confirm_s": self.cfg.release_confirm_s,
                    "detail": "release requested (awaiting confirmation)"}
        # RELEASE_CONFIRM
        self.gate.confirm(body.get("nonce"))
        self.bus.publish(self.keys.estop, EStop(False, "released from the console (confirmed)", f"console {origin}",
                                                self.state.robot_stamp_ns() or 0), QoS.CONTROL)
        return {"detail": "e-stop released (confirmed)"}

    def close(self) -> None:
        """Stop taking bus input (the bus itself belongs to the caller)."""
        for box in self._inboxes:
            box.close()


def bootstrap(cfg: ConsoleConfig, *, bus: Bus, keys: Keys | None = None, token: str = "",
              command_sink: Callable[[str], None] | None = None,
              wall_clock: Callable[[], float] = time.monotonic) -> ConsoleService:
    """Build the service on ``bus`` (tests pass a FakeBus)."""
    return ConsoleService(cfg, bus, keys or Keys(), token, command_sink, wall_clock)


def run(cfg: ConsoleConfig, bus_cfg: BusConfig) -> int:
    """The process: check access, open the bus, serve the page until SIGINT/SIGTERM."""
    import uvicorn

    from .web import build_app

    token = read_token(cfg)
    AccessPolicy(cfg.host, token)  # refuse to start before anything is opened
    log_file = None
    if cfg.command_log:
        Path(cfg.command_log).parent.mkdir(parents=True, exist_ok=True)
        log_file = open(cfg.command_log, "a", encoding="utf-8", buffering=1)  # noqa: SIM115 - closed below

    def sink(line: str) -> None:
        if log_file is not None:
            log_file.write(line + "\n")

    try:
        with open_bus(bus_cfg) as bus:
            svc = bootstrap(cfg, bus=bus, keys=Keys(bus_cfg.key_prefix), token=token, command_sink=sink)
            server = uvicorn.Server(uvicorn.Config(build_app(svc), host=cfg.host, port=cfg.port, log_config=None,
                                                   ws="websockets-sansio", lifespan="off", access_log=False))
            log.info("console on http://%s:%d/%s", cfg.host, cfg.port, " (token required)" if token else "")
            try:
                server.run()  # handles SIGINT/SIGTERM itself
            finally:
                svc.close()
    finally:
        if log_file is not None:
            log_file.close()
    log.info("console stopped")
    return 0
