"""Collecting the Jacobian data set: exploratory motions over the workspace, above and on the
tissue, recording features, their rates and the tip velocity.

Each episode places the tip at a random start (x, y, height above the surface) and then moves it
in constant-velocity segments of random direction, speed and duration, reflected at the
exploration box so it stays inside. Heights are relative to the surface below the tip as
perception measures it (``Height``): the surface estimate is renewed after every segment, and a
segment ends early when the measured height leaves the box by more than ``height_guard_mm``
(moving further out), so an uneven sample is neither pressed in too far nor left behind.

The loop runs on the robot clock of whatever it is linked to: robot_io over the bus
(:class:`BusLink`: twists on ``keys.twist``, ``place`` queries; robot_io must be configured not
to require servo's liveliness) or the in-process fake plant (:class:`PlantLink`, for tests and
offline checks). Only robot state and perception outputs (features, height) are used, as on the
real system.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from common.bus import Bus, QoS
from common.clock import NS_PER_S, s_to_ns
from common.codec import DecodeCounter
from common.errors import BusError, QueryError, SafetyError
from common.keys import Keys
from common.schemas import Features, Height, RobotMode, RobotState, Twist

from ..plant import FakePlant
from .dataset import JacobianData, RawRecording, build_samples

log = logging.getLogger(__name__)


@dataclass
class ExploreConfig:
    """Exploration ranges (world frame, m; heights mm above the surface)."""

    episodes: int = 30
    segments_per_episode: int = 10
    segment_s: list[float] = field(default_factory=lambda: [0.5, 1.0])
    speed_m_s: list[float] = field(default_factory=lambda: [0.005, 0.02])
    x_m: list[float] = field(default_factory=lambda: [0.55, 0.65])
    y_m: list[float] = field(default_factory=lambda: [-0.05, 0.05])
    height_mm: list[float] = field(default_factory=lambda: [-1.0, 35.0])
    vertical_share: float = 0.7  # scale of the vertical component of a random direction
    settle_s: float = 0.3
    height_guard_mm: float = 1.0  # a segment ends when the measured height leaves the box by this
    twist_hz: float = 50.0
    window_s: float = 0.2
    skip_s: float = 0.15
    seed: int = 0


class Link(Protocol):
    """Where the exploration runs: the real robot_io over the bus, or the fake plant."""

    def place(self, x_m: float, y_m: float, height_mm: float) -> None:
        """Teleport the tip (data generation only)."""

    def send(self, v_m_s: np.ndarray) -> None:
        """Command a tip velocity."""

    def inputs(self) -> list[object]:
        """New RobotState/Features/Height messages (waits a little for some to arrive)."""


class Explorer:
    """Random starts and velocity segments, reflected at the box (deterministic for a seed)."""

    def __init__(self, cfg: ExploreConfig) -> None:
        self.cfg = cfg
        self.rng = np.random.default_rng(cfg.seed)

    def start(self) -> tuple[float, float, float]:
        """A start (x_m, y_m, height_mm)."""
        c = self.cfg
        return (float(self.rng.uniform(c.x_m[0], c.x_m[1])), float(self.rng.uniform(c.y_m[0], c.y_m[1])),
                float(self.rng.uniform(c.height_mm[0], c.height_mm[1])))

    def segment(self, pos_m: np.ndarray, surface_z_m: float) -> tuple[np.ndarray, float]:
        """A velocity (m/s) and duration (s) that keep the tip in the box."""
        c = self.cfg
        d = self.rng.normal(size=3) * np.array([1.0, 1.0, c.vertical_share])
        d /= np.linalg.norm(d)
        v = d * float(self.rng.uniform(c.speed_m_s[0], c.speed_m_s[1]))
        dur = float(self.rng.uniform(c.segment_s[0], c.segment_s[1]))
        end = np.asarray(pos_m, float) + v * dur
        h_end_mm = (end[2] - surface_z_m) * 1000.0
        lo = np.array([c.x_m[0], c.y_m[0], c.height_mm[0]])
        hi = np.array([c.x_m[1], c.y_m[1], c.height_mm[1]])
        probe = np.array([end[0], end[1], h_end_mm])
        flip = (probe < lo) | (probe > hi)
        v[flip] = -v[flip]
        return v, dur


def collect(link: Link, cfg: ExploreConfig, progress: Iterator[int] | None = None) -> tuple[JacobianData, RawRecording]:
    """Run ``cfg.episodes`` exploration episodes on ``link`` and build the data set."""
    ex = Explorer(cfg)
    raw = RawRecording()
    state: dict[str, Any] = {"rs": None, "h": None}
    episodes = progress if progress is not None else iter(range(cfg.episodes))
    for ep in episodes:
        x, y, h = ex.start()
        link.place(x, y, h)
        state["h"] = None
        rs = _run_for(link, raw, state, None, cfg.settle_s, cfg, record=False)
        for _ in range(cfg.segments_per_episode):
            h_now = state["h"].height_mm if state["h"] is not None else h
            surface_z = rs.tip_pos_m[2] - h_now / 1000.0  # the surface below the tip, as measured
            v, dur = ex.segment(np.asarray(rs.tip_pos_m), surface_z)
            t0 = rs.stamp_ns
            rs = _run_for(link, raw, state, v, dur, cfg, record=True)
            raw.segments.append((ep, t0, rs.stamp_ns))
        link.send(np.zeros(3))
    return build_samples(raw, cfg.window_s, cfg.skip_s), raw


def _leaving_box(h_mm: float, h_start_mm: float | None, cfg: ExploreConfig) -> bool:
    """True when the measured height is outside the box by the guard and still moving out."""
    lo, hi = cfg.height_mm[0] - cfg.height_guard_mm, cfg.height_mm[1] + cfg.height_guard_mm
    ref = h_start_mm if h_start_mm is not None else h_mm
    return (h_mm < lo and h_mm < ref) or (h_mm > hi and h_mm > ref)


def _run_for(link: Link, raw: RawRecording, state: dict[str, Any], v: np.ndarray | None,
             duration_s: float, cfg: ExploreConfig, record: bool) -> RobotState:
    """Command ``v`` (or nothing) for ``duration_s`` of robot time; record inputs if asked. A
    moving segment ends early when the measured height leaves the box (see the module doc)."""
    period = int(NS_PER_S / cfg.twist_hz)
    t_start: int | None = None
    last_sent: int | None = None
    h_start = state["h"].height_mm if state["h"] is not None else None
    while True:
        for msg in link.inputs():
            if isinstance(msg, Height):
                if msg.valid and np.isfinite(msg.height_mm):
                    state["h"] = msg
                continue
            if isinstance(msg, RobotState):
                _check_robot(msg)
                state["rs"] = msg
                if record:
                    raw.state_stamp_ns.append(msg.stamp_ns)
                    raw.state_pos_m.append(list(msg.tip_pos_m))
                    raw.state_vel_m_s.append(list(msg.tip_vel_m_s))
            elif isinstance(msg, Features) and record and msg.tip_valid and msg.light_valid:
                raw.feat_stamp_ns.append(msg.stamp_ns)
                raw.feat_s.append(list(msg.tip_px) + list(msg.light_px))
        rs = state["rs"]
        if rs is None:
            continue
        now = rs.stamp_ns
        if t_start is None:
            t_start = now
        if now - t_start >= s_to_ns(duration_s):
            return rs
        if v is not None and state["h"] is not None and _leaving_box(state["h"].height_mm, h_start, cfg):
            return rs
        if v is not None and (last_sent is None or now - last_sent >= period):
            link.send(v)
            last_sent = now


def _check_robot(rs: RobotState) -> None:
    if rs.estop or rs.mode in (RobotMode.ESTOP, RobotMode.PROTECTIVE_STOP):
        raise SafetyError(f"robot_io is in {rs.mode} ({', '.join(rs.faults)}): collection stopped")
    if "no_servo_liveliness" in rs.faults:
        raise SafetyError("robot_io refuses motion without servo's liveliness token: start it with "
                          "servo liveliness not required (its config) for data collection")


class BusLink:
    """robot_io over the bus. ``place`` queries ``keys.robot_cmd("place")`` with
    ``{"x_m", "y_m", "height_mm"}``; twists go out with ``QoS.CONTROL`` and source ``servo``
    (robot_io obeys one owner; do not run the servo service at the same time)."""

    def __init__(self, bus: Bus, keys: Keys, query_timeout_s: float = 10.0, wait_s: float = 0.05,
                 lost_wall_s: float = 5.0) -> None:
        self.bus, self.keys = bus, keys
        self.states = bus.subscribe(keys.robot_state, capacity=256)
        self.features = bus.subscribe(keys.features, capacity=64)
        self.heights = bus.subscribe(keys.height, capacity=64)
        self.decoder = DecodeCounter(log)
        self.timeout_s, self.wait_s = query_timeout_s, wait_s
        self.seq = 0
        self.last_stamp_ns = 0
        self.lost_wall_s = lost_wall_s
        self._last_wall = time.monotonic()

    def reset(self) -> None:
        """Ask robot_io to reset (robot clock restarts)."""
        self._ask("reset", {})

    def _ask(self, command: str, args: dict) -> None:
        from common.schemas import Request

        reply = self.bus.query(self.keys.robot_cmd(command), Request(command, args), self.timeout_s)
        if not reply.ok:
            raise QueryError(f"robot_io {command} failed: {reply.error}")

    def place(self, x_m: float, y_m: float, height_mm: float) -> None:
        self._ask("place", {"x_m": x_m, "y_m": y_m, "height_mm": height_mm})
        self.states.drain()
        self.features.drain()
        self.heights.drain()
        self._last_wall = time.monotonic()

    def send(self, v_m_s: np.ndarray) -> None:
        self.bus.publish(self.keys.twist, Twist(self.last_stamp_ns, self.seq, [float(x) for x in v_m_s],
                                                "servo"), QoS.CONTROL)
        self.seq += 1

    def inputs(self) -> list[object]:
        first = self.states.recv(self.wait_s)
        out: list[object] = []
        for item in ([first] if first else []) + self.states.drain():
            rs = self.decoder.decode(item.key, item.payload, RobotState)
            if rs is not None:
                self.last_stamp_ns = rs.stamp_ns
                self._last_wall = time.monotonic()
                out.append(rs)
        if time.monotonic() - self._last_wall > self.lost_wall_s:  # wall time: the robot clock stopped
            raise BusError(f"no robot state from robot_io for {self.lost_wall_s} s (is it running?)")
        for item in self.features.drain():
            f = self.decoder.decode(item.key, item.payload, Features)
            if f is not None:
                out.append(f)
        for item in self.heights.drain():
            h = self.decoder.decode(item.key, item.payload, Height)
            if h is not None:
                out.append(h)
        out.sort(key=lambda m: m.stamp_ns)  # type: ignore[attr-defined]
        return out


class PlantLink:
    """The in-process fake plant: stepping it is waiting."""

    def __init__(self, plant: FakePlant, steps_per_call: int = 2) -> None:
        self.plant = plant
        self.steps = steps_per_call

    def place(self, x_m: float, y_m: float, height_mm: float) -> None:
        self.plant.place(np.array([x_m, y_m, self.plant.surface_z(x_m, y_m) + height_mm / 1000.0]))

    def send(self, v_m_s: np.ndarray) -> None:
        self.plant.command(v_m_s)

    def inputs(self) -> list[object]:
        out: list[object] = []
        for _ in range(self.steps):
            self.plant.step()
            out += self.plant.outputs()
        return out
