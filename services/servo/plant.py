"""A fake plant for testing servo without the twin: a probe tip moving under twist commands, seen
by a pinhole scene camera, with perception-like outputs (features and height at 30 Hz, with noise
and latency) and robot-like state at 100 Hz, all on its own simulated robot clock.

It is deliberately simple (no arm, no contact physics): the tip follows the commanded velocity
through a first-order lag and a transport delay, capped in speed, with a command watchdog; the
surface is a gently uneven height field; the light centre is where the probe axis (straight
down) meets the surface, or the tip itself when it is pressed in (the tissue follows the tip).

:class:`FakePlant` is pure (step it, read its outputs); :class:`PlantNode` connects one to a bus
(publishes RobotState/Features/Height, follows Twist, answers ``place``/``reset`` queries).
"""

from __future__ import annotations

import collections
import logging
import math
from dataclasses import dataclass, field

import numpy as np

from common.bus import Bus, QoS
from common.clock import NS_PER_S, s_to_ns
from common.codec import DecodeCounter
from common.keys import Keys
from common.schemas import Features, Height, Reply, RobotMode, RobotState, Twist

from .camera import PinholeCamera
from .config import CameraConfig

log = logging.getLogger(__name__)


@dataclass
class PlantConfig:
    """Parameters of the fake plant (all assumptions of a test fixture, not measurements)."""

    camera: CameraConfig = field(default_factory=CameraConfig)
    surface_z_m: float = 0.1
    bump_mm: float = 1.5  # amplitude of the surface's unevenness
    bump_period_m: float = 0.06
    start_pos_m: list[float] = field(default_factory=lambda: [0.58, -0.02, 0.135])
    step_s: float = 0.005
    lag_s: float = 0.03  # first-order velocity response
    delay_s: float = 0.01  # transport delay of a command
    watchdog_s: float = 0.1
    max_speed_m_s: float = 0.06
    state_hz: float = 100.0
    feature_hz: float = 30.0
    feature_latency_s: float = 0.04
    feature_noise_px: float = 0.3
    height_noise_mm: float = 0.05
    height_bias_mm: float = 0.0
    drop_light_after_s: float | None = None  # test hook: light centre invalid from this time on
    sample_id: str = "liver_phantom"
    seed: int = 0


class FakePlant:
    """The plant's state and its sensors on a simulated clock (``t_ns``)."""

    def __init__(self, cfg: PlantConfig) -> None:
        self.cfg = cfg
        c = cfg.camera
        self.camera = PinholeCamera.look_at(fx_px=c.fx_px, fy_px=c.fy_px, cx_px=c.cx_px, cy_px=c.cy_px,
                                            position_m=np.array(c.position_m), target_m=np.array(c.look_at_m))
        self.rng = np.random.default_rng(cfg.seed)
        self.t_ns = 0
        self.pos = np.array(cfg.start_pos_m, float)
        self.vel = np.zeros(3)
        self._cmds: collections.deque[tuple[int, np.ndarray]] = collections.deque()
        self._cmd = np.zeros(3)
        self._cmd_ns = -(10**18)
        self._next_state_ns = 0
        self._next_feat_ns = 0
        self._pending: list[tuple[int, object]] = []  # (deliver at, message)
        self._seq: collections.Counter[str] = collections.Counter()
        self.last_cmd_seq = -1

    # -------------------------------------------------------------- world

    def surface_z(self, x: float, y: float) -> float:
        """Rest height of the surface below (x, y), m."""
        c = self.cfg
        k = 2 * math.pi / c.bump_period_m
        return c.surface_z_m + c.bump_mm / 1000.0 * math.sin(k * x) * math.cos(0.7 * k * y)

    def height_mm(self) -> float:
        """True contact height of the tip (mm, negative pressed in)."""
        return (self.pos[2] - self.surface_z(self.pos[0], self.pos[1])) * 1000.0

    def ideal_features(self) -> np.ndarray:
        """Noise-free (u_tip, v_tip, u_light, v_light)."""
        x, y, z = self.pos
        light = np.array([x, y, min(z, self.surface_z(x, y))])
        return np.concatenate([self.camera.project(self.pos), self.camera.project(light)])

    def pixel_to_surface(self, px: np.ndarray) -> np.ndarray:
        """World point on the (flat, mean) surface seen at pixel ``px`` (test helper)."""
        ray = self.camera.R.T @ np.linalg.solve(self.camera.K, np.array([px[0], px[1], 1.0]))
        o = self.camera.position_m
        lam = (self.cfg.surface_z_m - o[2]) / ray[2]
        return o + lam * ray

    # -------------------------------------------------------------- dynamics

    def command(self, v_m_s: np.ndarray, seq: int = -1) -> None:
        """A twist command arriving now (applied after the transport delay)."""
        self._cmds.append((self.t_ns + s_to_ns(self.cfg.delay_s), np.asarray(v_m_s, float)))
        self.last_cmd_seq = seq

    def place(self, pos_m: np.ndarray) -> None:
        """Teleport the tip (at rest)."""
        self.pos = np.asarray(pos_m, float).copy()
        self.vel = np.zeros(3)
        self._cmds.clear()
        self._cmd = np.zeros(3)

    def step(self) -> None:
        """Advance one physics step."""
        c = self.cfg
        while self._cmds and self._cmds[0][0] <= self.t_ns:
            self._cmd_ns, self._cmd = self._cmds.popleft()
        target = self._cmd if self.t_ns - self._cmd_ns <= s_to_ns(c.watchdog_s) else np.zeros(3)
        n = float(np.linalg.norm(target))
        if n > c.max_speed_m_s:
            target = target * (c.max_speed_m_s / n)
        a = c.step_s / (c.lag_s + c.step_s)
        self.vel = self.vel + a * (target - self.vel)
        self.pos = self.pos + self.vel * c.step_s
        self.t_ns += s_to_ns(c.step_s)
        self._sense()

    def _next(self, name: str) -> int:
        n = self._seq[name]
        self._seq[name] += 1
        return n

    def _sense(self) -> None:
        c = self.cfg
        if self.t_ns >= self._next_state_ns:
            self._next_state_ns += int(NS_PER_S / c.state_hz)
            self._pending.append((self.t_ns, self.robot_state()))
        if self.t_ns >= self._next_feat_ns:
            self._next_feat_ns += int(NS_PER_S / c.feature_hz)
            s = self.ideal_features() + self.rng.normal(0.0, c.feature_noise_px, 4)
            light_ok = c.drop_light_after_s is None or self.t_ns < s_to_ns(c.drop_light_after_s)
            f = Features(self.t_ns, self._next("f"), [float(s[0]), float(s[1])], [float(s[2]), float(s[3])],
                         [c.feature_noise_px**2, 0.0, 0.0, c.feature_noise_px**2],
                         [c.feature_noise_px**2, 0.0, 0.0, c.feature_noise_px**2], True, light_ok)
            h = Height(self.t_ns, self._next("h"),
                       float(self.height_mm() + c.height_bias_mm + self.rng.normal(0.0, c.height_noise_mm)),
                       c.height_noise_mm, True)
            due = self.t_ns + s_to_ns(c.feature_latency_s)
            self._pending += [(due, f), (due, h)]

    def robot_state(self) -> RobotState:
        """The RobotState of this instant."""
        return RobotState(self.t_ns, self._next("rs"), [0.0] * 7, [0.0] * 7, [float(x) for x in self.pos],
                          [0.0, 1.0, 0.0, 0.0], [float(x) for x in self.vel], [float(x) for x in self._cmd],
                          RobotMode.SERVO, [], False, 0.0, self.last_cmd_seq, self.cfg.sample_id)

    def outputs(self) -> list[object]:
        """Messages whose delivery time has come (RobotState, Features, Height), oldest first."""
        due = [m for t, m in self._pending if t <= self.t_ns]
        self._pending = [(t, m) for t, m in self._pending if t > self.t_ns]
        return due


class PlantNode:
    """A :class:`FakePlant` on a bus: publishes its outputs, follows ``keys.twist`` and answers
    ``place`` (``{"x_m", "y_m", "height_mm"}``) and ``reset`` queries. Driven by :meth:`advance`."""

    def __init__(self, plant: FakePlant, bus: Bus, keys: Keys | None = None) -> None:
        self.plant = plant
        self.bus = bus
        self.keys = keys or Keys()
        self.twists = bus.subscribe(self.keys.twist, capacity=32)
        self.queries = {c: bus.queryable(self.keys.robot_cmd(c)) for c in ("place", "reset")}
        self.decoder = DecodeCounter(log)
        self.token = bus.declare_token(self.keys.alive("robot_io"))
        self.twists_received = 0

    def advance(self, duration_s: float) -> None:
        """Step the plant for ``duration_s`` of its time, exchanging messages every step."""
        n = max(1, int(round(duration_s / self.plant.cfg.step_s)))
        for _ in range(n):
            self.poll()
            self.plant.step()
            for msg in self.plant.outputs():
                key = {RobotState: self.keys.robot_state, Features: self.keys.features,
                       Height: self.keys.height}[type(msg)]
                self.bus.publish(key, msg, QoS.DATA)

    def poll(self) -> None:
        """Take twist commands and answer queries."""
        for item in self.twists.drain():
            tw = self.decoder.decode(item.key, item.payload, Twist)
            if tw is not None:
                self.twists_received += 1
                self.plant.command(np.array(tw.linear_m_s), tw.seq)
        for name, box in self.queries.items():
            for q in box.drain():
                q.reply(self._answer(name, q.request().args))

    def _answer(self, name: str, args: dict) -> Reply:
        if name == "reset":
            self.plant.place(np.array(self.plant.cfg.start_pos_m))
            return Reply(True)
        try:
            x, y, h = float(args["x_m"]), float(args["y_m"]), float(args["height_mm"])
        except (KeyError, TypeError, ValueError) as exc:
            return Reply(False, f"place needs x_m, y_m, height_mm: {exc}")
        self.plant.place(np.array([x, y, self.plant.surface_z(x, y) + h / 1000.0]))
        return Reply(True, data={"tip_pos_m": [float(v) for v in self.plant.pos]})
