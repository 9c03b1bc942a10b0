"""``drs bench robot-io``: robot_io on the twin, measured from a bus client over real Zenoh.

The service (the real ``bootstrap``) runs in this process on its own Zenoh session; a second
session plays servo: it holds servo's liveliness token and sends a constant twist (5 mm/s along
x) paced on the robot clock, reacting to RobotState, then stops sending. Everything is measured
on robot time from the messages the client receives:

- ``twist_tracking_error_pct``: mean |v_tip - v_cmd| / |v_cmd| over the motion, after 0.2 s settling;
- ``orientation_error_deg``: largest angle between the tip orientation and the held reference
  (straight down, start yaw) during the motion;
- ``watchdog_stop_ms``: from the robot time the last twist was taken in to the tip speed staying
  below 0.1 mm/s;
- ``scene_fps`` / ``wrist_fps`` / ``state_hz``: message rates on robot time;
- ``real_time_factor``: robot time / wall time over the run, both cameras rendering.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.bus import BusConfig, QoS, ZenohBus
from common.codec import decode
from common.config import load_config, to_dict
from common.errors import BusError, DrsError
from common.keys import Keys
from common.schemas import Image, Request, RobotState, Twist

from ._bench_registry import add_bench, emit_json

log = logging.getLogger(__name__)

DEPLOY_YAML = Path(__file__).resolve().parents[2] / "deploy" / "robot_io.yaml"
TARGETS = {"twist_tracking_error_pct": ("<=", 5.0), "orientation_error_deg": ("<=", 0.5),
           "watchdog_stop_ms": ("<=", 150.0), "scene_fps": ("within5%", 30.0), "wrist_fps": ("within5%", 30.0),
           "state_hz": (">=", 100.0)}


@dataclass
class Recording:
    """What the client received: states, and (stamp, seq) of each camera's images, with wall times."""

    states: list[RobotState] = field(default_factory=list)
    state_wall_s: list[float] = field(default_factory=list)
    images: dict[str, list[tuple[int, int]]] = field(default_factory=lambda: {"scene": [], "wrist": []})
    image_meta: dict[str, tuple[int, int, str]] = field(default_factory=dict)


class ServoStandIn:
    """A minimal servo on the bus: liveliness token, twists on robot time, and recording."""

    def __init__(self, bus: ZenohBus, keys: Keys) -> None:
        self.bus, self.keys = bus, keys
        self.rec = Recording()
        self._states = bus.subscribe(keys.robot_state, capacity=100_000)
        self._images = {"scene": bus.subscribe(keys.camera_scene, capacity=1000),
                        "wrist": bus.subscribe(keys.camera_wrist, capacity=1000)}
        self.seq = 0
        bus.declare_token(keys.alive("servo"))

    def pump(self, timeout_s: float = 0.05) -> RobotState | None:
        """Collect everything received; return the newest state (None if none arrived)."""
        newest = None
        first = self._states.recv(timeout_s)
        items = ([first] if first is not None else []) + self._states.drain()
        for item in items:
            st = decode(item.payload, RobotState)
            self.rec.states.append(st)
            self.rec.state_wall_s.append(item.wall_ns / 1e9)
            newest = st
        for name, inbox in self._images.items():
            for item in inbox.drain():
                img = decode(item.payload, Image)
                self.rec.images[name].append((img.stamp_ns, img.seq))
                self.rec.image_meta[name] = (img.width, img.height, img.encoding)
        return newest

    def wait_robot_time(self, until_ns: int, wall_timeout_s: float) -> RobotState:
        """Pump until a state at or after robot time ``until_ns`` arrives."""
        deadline = time.monotonic() + wall_timeout_s
        while time.monotonic() < deadline:
            st = self.pump()
            if st is not None and st.stamp_ns >= until_ns:
                return st
        raise BusError(f"no RobotState reached robot time {until_ns / 1e9:.3f} s within {wall_timeout_s} s")

    def drive(self, v_m_s: list[float], seconds: float, period_s: float, wall_timeout_s: float) -> tuple[int, int]:
        """Send ``v_m_s`` every ``period_s`` of robot time for ``seconds``; returns (first, last) seq."""
        st = self.wait_robot_time(0, wall_timeout_s)
        t_end = st.stamp_ns + int(seconds * 1e9)
        next_ns = st.stamp_ns
        first = self.seq
        deadline = time.monotonic() + wall_timeout_s
        while st.stamp_ns < t_end:
            if time.monotonic() > deadline:
                raise BusError("benchmark motion did not finish in time")
            if st.stamp_ns >= next_ns:
                self.bus.publish(self.keys.twist, Twist(stamp_ns=st.stamp_ns, seq=self.seq, linear_m_s=list(v_m_s)),
                                 QoS.CONTROL)
                self.seq += 1
                next_ns = st.stamp_ns + int(period_s * 1e9)
            st = self.pump() or st
        return first, self.seq - 1


def since_last_clock_reset(stamps_ns: list[int]) -> int:
    """Index of the first stamp after the last backwards jump of the robot clock (a reset)."""
    start = 0
    for i in range(1, len(stamps_ns)):
        if stamps_ns[i] < stamps_ns[i - 1]:
            start = i
    return start


def _rate(stamps_ns: list[int]) -> float:
    if len(stamps_ns) < 2:
        return 0.0
    return (len(stamps_ns) - 1) / ((stamps_ns[-1] - stamps_ns[0]) / 1e9)


def analyse(rec: Recording, v_cmd: np.ndarray, first_seq: int, last_seq: int, settle_s: float = 0.2) -> dict[str, Any]:
    """Metrics of a run (module docstring) from the recording."""
    from services.robot_io.kinematics import rotation_from_quat_wxyz, rotvec, straight_down_rotation

    i0 = since_last_clock_reset([s.stamp_ns for s in rec.states])
    st = rec.states[i0:]
    t = np.array([s.stamp_ns for s in st])
    seqs = np.array([s.last_cmd_seq for s in st])
    vel = np.array([s.tip_vel_m_s for s in st])
    i_first = int(np.argmax(seqs >= first_seq))
    i_last = int(np.argmax(seqs >= last_seq))
    if seqs[i_first] < first_seq or seqs[i_last] < last_seq:
        raise BusError("the service never took the benchmark's twists in (check liveliness and rates)")
    t_first, t_last = t[i_first], t[i_last]
    window = (t >= t_first + settle_s * 1e9) & (t <= t_last)
    err = np.linalg.norm(vel[window] - v_cmd, axis=1) / np.linalg.norm(v_cmd)
    ref = straight_down_rotation(rotation_from_quat_wxyz(st[i_first].tip_quat_wxyz))
    motion = (t >= t_first) & (t <= t_last)
    ori = [np.linalg.norm(rotvec(ref @ rotation_from_quat_wxyz(s.tip_quat_wxyz).T))
           for s, m in zip(st, motion, strict=True) if m]
    speed = np.linalg.norm(vel, axis=1)
    after = np.flatnonzero(t > t_last)
    moving_after = after[speed[after] >= 1e-4]
    i_stop = (moving_after[-1] + 1) if moving_after.size else (after[0] if after.size else len(st))
    if i_stop >= len(st):
        raise BusError("the tip never came to rest after the last twist")
    wall = np.array(rec.state_wall_s[i0:])
    images = {n: v[since_last_clock_reset([s for s, _ in v]):] for n, v in rec.images.items()}
    return {
        "twist_tracking_error_pct": float(err.mean() * 100.0),
        "twist_tracking_error_p95_pct": float(np.percentile(err, 95) * 100.0),
        "tip_speed_along_cmd_mm_s": float(np.mean(vel[window] @ (v_cmd / np.linalg.norm(v_cmd))) * 1000.0),
        "orientation_error_deg": float(np.rad2deg(max(ori))),
        "watchdog_stop_ms": float((t[i_stop] - t_last) / 1e6),
        "scene_fps": _rate([s for s, _ in images["scene"]]),
        "wrist_fps": _rate([s for s, _ in images["wrist"]]),
        "state_hz": _rate(list(t)),
        "real_time_factor": float((t[-1] - t[0]) / 1e9 / (wall[-1] - wall[0])),
        "images_lost": {n: int(v[-1][1] - v[0][1] + 1 - len(v)) if v else 0 for n, v in images.items()},
        "motion_robot_s": float((t_last - t_first) / 1e9),
        "run_robot_s": float((t[-1] - t[0]) / 1e9),
        "run_wall_s": float(wall[-1] - wall[0]),
    }


def _verdicts(metrics: dict[str, Any]) -> dict[str, bool]:
    out = {}
    for name, (op, target) in TARGETS.items():
        v = metrics[name]
        out[name] = bool(v <= target if op == "<=" else v >= target if op == ">=" else abs(v - target) <= 0.05 * target)
    return out


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run_bench(args: argparse.Namespace) -> dict[str, Any]:
    """Start robot_io in-process, play servo over loopback Zenoh, return the result dict."""
    from services.robot_io.config import RobotIoConfig
    from services.robot_io.service import bootstrap, limit_threads

    overrides = [f"backend={args.backend}", f"real_time_factor={args.rtf}", *args.set]
    cfg = load_config(RobotIoConfig, DEPLOY_YAML if DEPLOY_YAML.exists() else None, overrides)
    limit_threads(cfg.threads)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    keys = Keys()
    v_cmd = np.array([args.speed_mm_s / 1000.0, 0.0, 0.0])
    with ZenohBus(BusConfig(listen=[endpoint])) as svc_bus, ZenohBus(BusConfig(connect=[endpoint])) as cli_bus:
        svc = bootstrap(cfg, bus=svc_bus, keys=keys)
        try:
            servo = ServoStandIn(cli_bus, keys)
            svc.start()
            reply = cli_bus.query(keys.robot_cmd("reset"), Request("reset", {"seed": args.seed}), timeout_s=30.0)
            if not reply.ok:
                raise BusError(f"reset failed: {reply.error}")
            servo.wait_robot_time(int(0.3e9), args.wall_timeout_s)  # settle; liveliness seen
            first, last = servo.drive(v_cmd.tolist(), args.move_s, args.twist_period_s, args.wall_timeout_s)
            t_last = servo.rec.states[-1].stamp_ns
            servo.wait_robot_time(t_last + int(args.tail_s * 1e9), args.wall_timeout_s)
            status = cli_bus.query(keys.robot_cmd("status"), Request("status"), timeout_s=10.0).data
        finally:
            svc.close()
    metrics = analyse(servo.rec, v_cmd, first, last)
    return {
        "bench": "robot-io",
        "command": " ".join(["drs", *sys.argv[1:]]),
        "backend": cfg.backend,
        "paced_real_time_factor": cfg.real_time_factor,
        "control_period_ms": float(svc.arm.control_period_s * 1e3),
        "cameras": {n: {"width": w, "height": h, "encoding": e} for n, (w, h, e) in servo.rec.image_meta.items()},
        **metrics,
        "targets": {k: f"{op} {v}" for k, (op, v) in TARGETS.items()},
        "meets_target": _verdicts(metrics),
        "service_status": {k: status.get(k) for k in ("rejected_twists", "decode_errors", "accepted_twists")},
        "config": to_dict(cfg)["safety"],
    }


def _bench(args: argparse.Namespace) -> int:
    try:
        result = run_bench(args)
    except DrsError as exc:
        log.error("robot-io benchmark failed: %s", exc)
        raise
    emit_json(result, args.json)
    return 0 if (all(result["meets_target"].values()) or not args.strict) else 1


def register(sub: argparse._SubParsersAction) -> None:
    """Register ``drs bench robot-io``."""
    p = add_bench(sub, "robot-io", "robot_io on the twin: twist tracking, orientation, watchdog, rates, RTF",
                  _bench)
    p.add_argument("--backend", default="sim", choices=["sim", "kinematic"], help="arm backend (default sim)")
    p.add_argument("--rtf", type=float, default=0.0, help="real-time factor to pace to (0 = as fast as possible)")
    p.add_argument("--speed-mm-s", type=float, default=5.0, help="commanded tip speed along x")
    p.add_argument("--move-s", type=float, default=1.5, help="robot time of the motion")
    p.add_argument("--tail-s", type=float, default=0.4, help="robot time recorded after the last twist")
    p.add_argument("--twist-period-s", type=float, default=0.02, help="twist period in robot time")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--wall-timeout-s", type=float, default=120.0, help="give up after this wall time per phase")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="robot_io config override")
    p.add_argument("--strict", action="store_true", help="exit 1 if a target is missed")
