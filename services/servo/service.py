"""The servo service: wires the controller to the bus.

Subscribes ``keys.features``, ``keys.height``, ``keys.robot_state``, ``keys.target``,
``keys.estop``; watches robot_io's liveliness; publishes ``Twist`` on ``keys.twist``
(``QoS.CONTROL``, a fresh command whenever new features arrive and at least ``twist_hz`` of robot
time while active), ``ServoStatus`` on ``keys.servo_status`` (at every stage change and at least
``status_hz`` of robot time and of wall time) and an accepted area target's ``AreaPlan`` on
``keys.servo_plan``; answers ``keys.servo_cmd("status")`` and ``keys.servo_cmd("abort")`` (abort the active line or
area and retract; ``args.reason`` says why); declares
``keys.alive("servo")``. Malformed input is logged and counted, never fatal.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from common.bus import Bus, BusConfig, IncomingQuery, QoS, open_bus
from common.clock import NS_PER_S
from common.codec import DecodeCounter, to_jsonable
from common.errors import ConfigError, DecodeError, ValidationError
from common.keys import Keys
from common.schemas import (
    AreaPlan,
    AreaTarget,
    EStop,
    Features,
    Height,
    Refusal,
    Reply,
    RobotState,
    ServoStatus,
    Stage,
    Twist,
)
from common.service import stop_event_on_signals

from .area import AreaRejected
from .camera import configured_camera
from .config import JacobianConfig, ServoConfig
from .controller import ACTIVE, ServoController
from .jacobian import InverseJacobian, load_estimator
from .jacobian.analytic import AnalyticJacobian
from .target import parse_any, validate_target

log = logging.getLogger(__name__)
REPO_ROOT = Path(__file__).resolve().parents[2]


def configured_camera_estimator(cfg: JacobianConfig) -> AnalyticJacobian:
    """The analytic estimator on the camera given in the configuration."""
    c = cfg.camera
    pos, at = np.array(c.position_m, float), np.array(c.look_at_m, float)
    cam = configured_camera(c)
    depth = c.depth_m if c.depth_m > 0 else float(np.linalg.norm(at - pos))
    return AnalyticJacobian(cam, depth, cfg.light_model)


def build_estimator(cfg: JacobianConfig) -> InverseJacobian:
    """The estimator the configuration asks for (model file, or the configured camera)."""
    path = Path(cfg.model_path) if cfg.model_path else None
    if path is not None and not path.is_absolute():
        path = REPO_ROOT / path
    if cfg.method == "analytic" and path is None:
        return configured_camera_estimator(cfg)
    if path is None or not path.exists():
        if cfg.allow_analytic_fallback:
            log.error("Jacobian model %s not found: falling back to the analytic model on the "
                      "configured camera (fit one with `drs jacobian fit`)", path)
            return configured_camera_estimator(cfg)
        raise ConfigError(f"Jacobian model {path} not found and analytic fallback is off")
    est = load_estimator(path)
    if est.method != cfg.method:
        raise ConfigError(f"{path} holds a {est.method} model, config asks for {cfg.method}")
    if hasattr(est, "temperature"):
        est.temperature = cfg.temperature  # type: ignore[attr-defined]
    log.info("Jacobian: %s from %s", est.method, path)
    return est


class ServoService:
    """One servo instance on a bus. :meth:`spin_once` handles everything that has arrived (tests
    call it directly); :meth:`run` loops until stopped."""

    def __init__(self, cfg: ServoConfig, bus: Bus, keys: Keys, estimator: InverseJacobian,
                 wall_clock: Callable[[], float] = time.monotonic) -> None:
        self.cfg = cfg
        self.bus = bus
        self.keys = keys
        self.wall_clock = wall_clock
        self.controller = ServoController(cfg, estimator, wall_clock)
        self.decoder = DecodeCounter(log)
        self.features = bus.subscribe(keys.features, capacity=16)
        self.height = bus.subscribe(keys.height, capacity=16)
        self.robot_state = bus.subscribe(keys.robot_state, capacity=8)  # 40 ms at 200 Hz: a stall shows as a gap
        self.targets = bus.subscribe(keys.target, capacity=16)
        self.estops = bus.subscribe(keys.estop, capacity=16)
        self.status_queries = bus.queryable(keys.servo_cmd("status"))
        self.abort_queries = bus.queryable(keys.servo_cmd("abort"))
        self.robot_watch = bus.watch_liveliness(keys.alive("robot_io"))
        self.token = bus.declare_token(keys.alive("servo"))
        self.twist_seq = 0
        self.status_seq = 0
        self._last_twist_ns: int | None = None
        self._last_status: tuple[str, str, int] | None = None
        self._last_status_ns = 0
        self._last_status_wall = -1e18
        self.last_status: ServoStatus | None = None
        self._auto_ids = 0
        self._rejected_in_pass = False
        self.plan: AreaPlan | None = None  # the last accepted area's plan

    # ------------------------------------------------------------------ loop

    def run(self, stop: threading.Event) -> None:
        """Serve until ``stop`` is set."""
        log.info("servo running (Jacobian: %s)", self.controller.estimator.method)
        while not stop.is_set():
            self.spin_once(self.cfg.poll_s if self.controller.stage in ACTIVE else 0.02)

    def spin_once(self, timeout_s: float = 0.0) -> None:
        """Wait up to ``timeout_s`` for features, then process every input that has arrived and
        publish what is due."""
        first = self.features.recv(timeout_s) if timeout_s > 0 else self.features.try_recv()
        ctl = self.controller
        ctl.set_robot_alive(self.robot_watch.alive())
        for item in self.estops.drain():
            e = self.decoder.decode(item.key, item.payload, EStop)
            if e is not None:
                ctl.on_estop(e)
        for item in self.robot_state.drain():
            rs = self.decoder.decode(item.key, item.payload, RobotState)
            if rs is not None:
                ctl.observe_robot_state(rs)
        for item in self.height.drain():
            h = self.decoder.decode(item.key, item.payload, Height)
            if h is not None:
                ctl.observe_height(h)
        for item in ([first] if first is not None else []) + self.features.drain():
            f = self.decoder.decode(item.key, item.payload, Features)
            if f is not None:
                ctl.observe_features(f)
        for item in self.targets.drain():
            self._on_target(item.key, item.payload)
        for q in self.abort_queries.drain():
            self._on_abort(q)
        v, fresh = ctl.tick()
        self._publish_twist(v, fresh)
        self._publish_status()
        for q in self.status_queries.drain():
            q.reply(Reply(True, data=self.snapshot()))

    # ------------------------------------------------------------------ pieces

    def _on_target(self, key: str, payload: bytes) -> None:
        ctl = self.controller
        try:
            t = parse_any(payload)
        except DecodeError as exc:
            self._reject(key, "?", str(exc), Refusal.MALFORMED)
            return
        if isinstance(t, AreaTarget):
            self._on_area(key, t)
            return
        try:
            validate_target(t, self.cfg.targets)
        except ValidationError as exc:
            self._reject(key, t.line_id or "?", str(exc), Refusal.INVALID)
            return
        t.line_id = t.line_id or self._auto_id("line")
        refusal = ctl.submit_target(t)
        if refusal:
            self._reject(key, t.line_id, refusal, ctl.refused_for)
        else:
            log.info("target %s accepted: %s -> %s at %.1f mm/s", t.line_id, t.start_px, t.end_px, t.speed_mm_s)

    def _auto_id(self, kind: str) -> str:
        self._auto_ids += 1
        return f"{kind}-{self._auto_ids}"

    def _on_area(self, key: str, t: AreaTarget) -> None:
        t.line_id = t.line_id or self._auto_id("area")
        try:
            refusal, plan = self.controller.submit_area(t)
        except AreaRejected as exc:
            self._reject(key, t.line_id, str(exc), exc.refusal)
            return
        if refusal or plan is None:
            self._reject(key, t.line_id, refusal or "not planned", self.controller.refused_for)
            return
        log.info("area %s accepted: %d rows in %d passes at %.2f mm spacing, %.0f mm², %.0f mm of path",
                 t.line_id, plan.rows, len(plan.passes_px), plan.spacing_mm, plan.area_mm2, plan.path_mm)
        self.bus.publish(self.keys.servo_plan, plan, QoS.DATA)
        self.plan = plan

    def _on_abort(self, q: IncomingQuery) -> None:
        """An operator's abort (the console's button): the active line aborts and retracts."""
        ctl = self.controller
        try:
            reason = str(q.request().args.get("reason") or "operator abort")
        except DecodeError as exc:
            q.reply(Reply(False, error=f"malformed abort request: {exc}"))
            return
        was = ctl.stage
        ctl.abort(reason)
        q.reply(Reply(True, data={"was_active": was in ACTIVE, "line_id": ctl.line.line_id if ctl.line else "",
                                  "stage": ctl.stage}))

    def _reject(self, key: str, line_id: str, why: str, refusal: Refusal) -> None:
        ctl = self.controller
        ctl.rejected += 1
        ctl.refusal = refusal.value
        ctl.refused_line_id = line_id
        ctl.notice = f"target {line_id!r} rejected: {why}"
        self.decoder.reject(key, why)
        self._rejected_in_pass = True  # one status per pass says so (a flood must not stall control)

    def _publish_twist(self, v: np.ndarray | None, fresh: bool) -> None:
        if v is None:
            return
        now = self.controller.now_ns()
        period = int(NS_PER_S / self.cfg.twist_hz) // 2  # a held command is repeated at 2× the minimum rate
        if not fresh and self._last_twist_ns is not None and now - self._last_twist_ns < period:
            return
        f = self.controller.features
        self.bus.publish(self.keys.twist, Twist(now, self.twist_seq, [float(x) for x in v], "servo",
                                                f.stamp_ns if f else 0), QoS.CONTROL)
        self.twist_seq += 1
        self._last_twist_ns = now

    def _next_status_seq(self) -> int:
        seq = self.status_seq
        self.status_seq += 1
        return seq

    def _publish_status(self) -> None:
        ctl = self.controller
        now, wall = ctl.now_ns(), self.wall_clock()
        key = (ctl.stage, ctl.reason, ctl.rejected)
        if self._rejected_in_pass:
            self._rejected_in_pass = False
            status = ctl.status(self._next_status_seq())
            status.reason = ctl.notice
            self._last_status = key
            self._send_status(status)
            return
        due = (key != self._last_status or now - self._last_status_ns >= NS_PER_S / self.cfg.status_hz
               or now < self._last_status_ns or wall - self._last_status_wall >= 1.0 / self.cfg.status_hz)
        if due:
            self._last_status = key
            self._send_status(ctl.status(self._next_status_seq()))

    def _send_status(self, status: ServoStatus) -> None:
        self.bus.publish(self.keys.servo_status, status, QoS.DATA)
        self.last_status = status
        self._last_status_ns = status.stamp_ns
        self._last_status_wall = self.wall_clock()

    def snapshot(self) -> dict:
        """Status and counters (the ``servo/cmd/status`` reply)."""
        ctl = self.controller
        return {
            "status": to_jsonable(ctl.status(self.status_seq)),
            "jacobian": ctl.estimator.method,
            "twists": self.twist_seq,
            "rejected_payloads": dict(self.decoder.counts),
            "missed_messages": dict(self.decoder.missed),
            "robot_alive": ctl.robot_alive,
            "implausible_stamps": ctl.implausible,
            "active": ctl.stage in ACTIVE,
            "stage_terminal": ctl.stage in (Stage.DONE, Stage.ABORTED),
            "plan": to_jsonable(self.plan) if self.plan is not None and ctl.area is not None else None,
        }

    def close(self) -> None:
        """Withdraw the liveliness token (the bus itself belongs to the caller)."""
        for box in (self.features, self.height, self.robot_state, self.targets, self.estops):
            box.close()


def bootstrap(cfg: ServoConfig, *, bus: Bus, estimator: InverseJacobian | None = None,
              keys: Keys | None = None, wall_clock: Callable[[], float] = time.monotonic) -> ServoService:
    """Build the service on ``bus`` (tests pass a FakeBus and a known estimator)."""
    return ServoService(cfg, bus, keys or Keys(), estimator or build_estimator(cfg.jacobian), wall_clock)


def run(cfg: ServoConfig, bus_cfg: BusConfig) -> int:
    """The process: open the bus, serve until SIGINT/SIGTERM, close cleanly."""
    stop = stop_event_on_signals()
    estimator = build_estimator(cfg.jacobian)
    with open_bus(bus_cfg) as bus:
        svc = bootstrap(cfg, bus=bus, estimator=estimator, keys=Keys(bus_cfg.key_prefix))
        try:
            svc.run(stop)
        finally:
            svc.close()
    log.info("servo stopped")
    return 0
