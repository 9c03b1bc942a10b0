"""Fault injection for drs-scan: what the fault tests (``tests/faults``), the soak benchmark
(``benchmarks/soak.py``) and ``drs fault ...`` share.

- **Inputs**: :data:`SUBSCRIPTIONS` lists every key each service subscribes to (with a valid
  example message and whether JSON text is accepted); :func:`junk_payloads` draws malformed and
  hostile payloads for one of them (no Hypothesis needed: the property-based tests use
  ``tests/faults/strategies.py``); :func:`query_raw` sends raw bytes to a queryable.
- **Processes**: :func:`service_pid`, :func:`signal_service` (SIGKILL, SIGSTOP/SIGCONT) on a
  service run by the supervisor.
- **Network**: :class:`NetNs` drives ``scripts/netns.sh`` (two namespaces joined by a veth
  pair): cut and restore the link, starve it with ``tc tbf``.
- **Streams**: :class:`DelayingBus` wraps a :class:`~common.bus.Bus` and publishes chosen keys
  late (a perception whose features arrive stale); :func:`flood` publishes a burst.
- **Measurements on the robot clock**: :class:`StateTrace` keeps every ``RobotState`` and turns
  it into the outcomes the fault tests check (when the last command was accepted, when the tip
  stopped, whether it moved again).

Everything measured here comes from message stamps (robot time). Wall time only bounds how long
a client waits for a process.
"""

from __future__ import annotations

import bisect
import dataclasses
import heapq
import logging
import math
import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from common import codec
from common.bus import Bus, FakeBus, Inbox, IncomingQuery, LivelinessWatch, QoS, Received, key_matches
from common.clock import NS_PER_MS, NS_PER_S
from common.errors import DrsError
from common.keys import Keys
from common.schemas import (
    EStop,
    Features,
    Height,
    Image,
    Request,
    RobotState,
    ServoStatus,
    SimTruth,
    Spectrum,
    Target,
    Twist,
)

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parent.parent
NETNS_SCRIPT = ROOT / "scripts" / "netns.sh"
CLIENT_LOG = f"{__name__}.client"
"""Logger of the fault client's own decoding (it reads back junk that fault tests send)."""
STOPPED_M_S = 1e-4
"""Tip speed below which the arm counts as stopped (0.1 mm/s, the fault requirement)."""


class FaultError(DrsError):
    """A fault could not be injected or measured (no such process, no namespace, no data)."""


# ----------------------------------------------------------------------------- inputs


def example_messages() -> dict[type, Any]:
    """One valid, plausible message of each subscribed wire type (the base that junk damages)."""
    return {
        RobotState: RobotState(stamp_ns=1_000_000_000, seq=3, q_rad=[0.0, 0.7, 0.0, -1.5, 0.0, 0.9, 0.0],
                               dq_rad_s=[0.0] * 7, tip_pos_m=[0.6, 0.0, 0.12], tip_quat_wxyz=[0.0, 1.0, 0.0, 0.0],
                               tip_vel_m_s=[0.0, 0.0, 0.0], cmd_vel_m_s=[0.0, 0.0, 0.0], mode="idle",
                               sample_id="liver_phantom"),
        Twist: Twist(stamp_ns=1_000_000_000, seq=0, linear_m_s=[0.001, 0.0, 0.0]),
        EStop: EStop(engage=True, reason="fuzz", source="faults"),
        Features: Features(stamp_ns=1_000_000_000, seq=1, tip_px=[320.0, 240.0], light_px=[322.0, 250.0],
                           tip_cov_px2=[1.0, 0.0, 0.0, 1.0], light_cov_px2=[1.0, 0.0, 0.0, 1.0], tip_valid=True,
                           light_valid=True),
        Height: Height(stamp_ns=1_000_000_000, seq=1, height_mm=2.0, sigma_mm=0.1, valid=True),
        Target: Target(start_px=[300.0, 240.0], end_px=[360.0, 240.0], speed_mm_s=5.0, line_id="fuzz"),
        ServoStatus: ServoStatus(stamp_ns=1_000_000_000, seq=1, stage="scan", line_id="fuzz"),
        SimTruth: SimTruth(stamp_ns=1_000_000_000, seq=1, tip_px=[320.0, 240.0], light_px=[322.0, 250.0],
                           tip_pos_m=[0.6, 0.0, 0.1], light_pos_m=[0.6, 0.0, 0.1], contact_height_mm=0.5,
                           contact_force_n=0.1, in_contact=True, sample_id="liver_phantom",
                           surface_xy_m=[0.6, 0.0]),
        Image: Image.from_array(np.zeros((48, 64, 3), np.uint8), stamp_ns=1_000_000_000, seq=1, camera="scene"),
        Spectrum: Spectrum(stamp_ns=1_000_000_000, seq=1, wavelength_nm=np.linspace(468, 720, 8),
                           mu_drs=np.full(8, 0.2), intensity=0.2, stage="scan", line_id="fuzz",
                           tip_pos_m=[0.6, 0.0, 0.1], integration_time_us=20000, device="SIM"),
        Request: Request(command="status", args={}),
    }


@dataclass(frozen=True)
class Subscription:
    """One key a service subscribes to: the attribute of :class:`~common.keys.Keys` (or a
    ``robot_cmd:``/``spectro_cmd:``/``servo_cmd:`` queryable), the wire type, JSON accepted."""

    key: str
    msg_type: type
    text_ok: bool = False

    @property
    def is_query(self) -> bool:
        """True for a queryable (a request, answered with a Reply)."""
        return ":" in self.key

    def resolve(self, keys: Keys) -> str:
        """The concrete key expression under ``keys``' prefix."""
        if ":" in self.key:
            kind, command = self.key.split(":")
            return str(getattr(keys, kind)(command))
        return str(getattr(keys, self.key))


ROBOT_COMMANDS = ("reset", "sample", "place", "seed", "handheld", "status", "clear")
SUBSCRIPTIONS: dict[str, tuple[Subscription, ...]] = {
    "robot_io": (Subscription("twist", Twist), Subscription("estop", EStop, text_ok=True),
                 *(Subscription(f"robot_cmd:{c}", Request, text_ok=True) for c in ROBOT_COMMANDS)),
    "servo": (Subscription("features", Features), Subscription("height", Height),
              Subscription("robot_state", RobotState), Subscription("target", Target, text_ok=True),
              Subscription("estop", EStop), Subscription("servo_cmd:status", Request)),
    "spectro": (Subscription("robot_state", RobotState), Subscription("servo_status", ServoStatus),
                Subscription("sim_truth", SimTruth),
                *(Subscription(f"spectro_cmd:{c}", Request, text_ok=True)
                  for c in ("calibrate", "integration", "status"))),
    "perception": (Subscription("camera_scene", Image), Subscription("camera_wrist", Image)),
    "oracle": (Subscription("robot_state", RobotState), Subscription("sim_truth", SimTruth)),
    "recorder": (Subscription("robot_state", RobotState), Subscription("target", Target, text_ok=True),
                 Subscription("spectrum", Spectrum), Subscription("camera_scene", Image)),
}
"""Every key each service subscribes to (``docs/faults.md`` has the same table)."""


def _ext_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        return msgpack.ExtType(1, msgpack.packb([arr.dtype.str, list(arr.shape), arr.tobytes()]))
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot pack {type(obj).__name__}")


def pack_raw(value: Any) -> bytes:
    """msgpack bytes of any value (numpy arrays as the codec's array extension), no checks:
    the way to build payloads the codec itself would refuse to encode."""
    return msgpack.packb(value, default=_ext_default, use_bin_type=True)


def _body(msg: Any) -> dict[str, Any]:
    return {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)}


def _envelope(msg: Any, **changes: Any) -> dict[str, Any]:
    cls = type(msg)
    return {"_schema": cls.SCHEMA, "_v": cls.VERSION, **_body(msg), **changes}


HOSTILE_VALUES: tuple[Any, ...] = (math.nan, math.inf, -math.inf, 1e308, -1e308, 2**64 - 1, -(2**63), -1, 0,
                                   True, None, "", "x" * 5000, b"\x00" * 16, [], [math.nan] * 3, {"a": 1},
                                   [1e308, -1e308, 0.0], list(range(50)))


def junk_payloads(example: Any, rng: np.random.Generator, n: int, *, text_ok: bool = False) -> list[bytes]:
    """``n`` malformed or hostile payloads around ``example``'s wire type (deterministic for the
    generator): random bytes, truncated encodings, a field set to a hostile value (NaN, ±Inf,
    huge, wrong type), unknown schema/version, a stamp far in the past or future, JSON text."""
    good = codec.encode(example)
    names = [f.name for f in dataclasses.fields(example)]
    out: list[bytes] = []
    for _ in range(n):
        kind = int(rng.integers(0, 7 if text_ok else 6))
        if kind == 0:
            out.append(rng.bytes(int(rng.integers(0, 300))))
        elif kind == 1:
            out.append(good[: int(rng.integers(0, len(good)))])
        elif kind == 2:
            name = names[int(rng.integers(len(names)))]
            out.append(pack_raw(_envelope(example, **{name: HOSTILE_VALUES[int(rng.integers(len(HOSTILE_VALUES)))]})))
        elif kind == 3:
            out.append(pack_raw({**_envelope(example), "_schema": "drs.Nope", "_v": int(rng.integers(-3, 9))}))
        elif kind == 4 and "stamp_ns" in names:
            jump = int(rng.choice([-(10**12), -(2 * NS_PER_S), -1, 10**12, 2**62]))
            out.append(pack_raw(_envelope(example, stamp_ns=example.stamp_ns + jump)))
        elif kind == 5:
            out.append(pack_raw(rng.integers(-(2**31), 2**31, size=int(rng.integers(0, 6))).tolist()))
        else:
            text = codec.to_jsonable(example)
            text[names[int(rng.integers(len(names)))]] = ["not", "valid"]
            import json

            out.append(json.dumps(text, default=str).encode()[: int(rng.integers(1, 400))])
    return out


def query_raw(bus: Any, key: str, payload: bytes, timeout_s: float = 5.0) -> bytes:
    """Send raw ``payload`` bytes to the queryable ``key``; the reply's bytes (FaultError if
    there is none: a queryable must answer even a malformed request)."""
    if isinstance(bus, FakeBus):
        return _fake_query_raw(bus, key, payload, timeout_s)
    replies = bus.session.get(key, payload=payload, timeout=timeout_s)
    for reply in replies:
        if reply.ok is None:
            raise FaultError(f"{key}: error reply {reply.err.payload.to_bytes()!r}")
        return bytes(reply.ok.payload.to_bytes())
    raise FaultError(f"{key}: no reply within {timeout_s} s to a malformed request")


def _fake_query_raw(bus: FakeBus, key: str, payload: bytes, timeout_s: float) -> bytes:
    box: list[bytes] = []
    done = threading.Event()

    def respond(data: bytes) -> None:
        box.append(data)
        done.set()

    for pattern, inbox in bus.hub.queryables:
        if key_matches(pattern, key):
            inbox.put(IncomingQuery(key, payload, respond))
            if not done.wait(timeout_s):
                raise FaultError(f"{key}: no reply within {timeout_s} s to a malformed request")
            return box[0]
    raise FaultError(f"{key}: no queryable")


def send_junk(bus: Any, keys: Keys, service: str, count: int, seed: int = 0, *, queries: bool = True,
              query_timeout_s: float = 5.0) -> dict[str, Any]:
    """Send ``count`` junk payloads (:func:`junk_payloads`) to every key ``service`` subscribes
    to; queryables get raw malformed requests and must answer each. Returns
    ``{"sent": {key: n}, "answered": {key: n}, "unanswered": [key, ...]}``."""
    rng = np.random.default_rng(seed)
    examples = example_messages()
    report: dict[str, Any] = {"sent": {}, "answered": {}, "unanswered": []}
    for sub in SUBSCRIPTIONS[service]:
        key = sub.resolve(keys)
        junk = junk_payloads(examples[sub.msg_type], rng, count, text_ok=sub.text_ok)
        if not sub.is_query:
            report["sent"][key] = flood(bus, key, junk)
            continue
        if not queries:
            continue
        answered = 0
        for payload in junk[: max(1, count // 10)]:  # queries wait for their answer: fewer of them
            try:
                query_raw(bus, key, payload, query_timeout_s)
                answered += 1
            except FaultError as exc:
                log.warning("%s", exc)
                report["unanswered"].append(key)
        report["sent"][key] = report["answered"][key] = answered
    return report


def post_raw(bus: FakeBus, key: str, payload: bytes) -> IncomingQuery:
    """Put a raw query into a FakeBus queryable without waiting (for services that answer from
    the test's own thread); read the answer with :func:`answer_of`."""
    holder: list[bytes] = []
    query = IncomingQuery(key, payload, holder.append)
    query.answer_box = holder  # type: ignore[attr-defined]
    for pattern, inbox in bus.hub.queryables:
        if key_matches(pattern, key):
            inbox.put(query)
            return query
    raise FaultError(f"{key}: no queryable")


def answer_of(query: IncomingQuery) -> bytes | None:
    """The reply bytes of a query posted with :func:`post_raw` (None while unanswered)."""
    box = query.answer_box  # type: ignore[attr-defined]
    return box[0] if box else None


def flood(bus: Bus, key: str, payloads: Iterable[bytes | Any], qos: QoS = QoS.DATA) -> int:
    """Publish every payload on ``key`` as fast as the bus takes them; returns the count."""
    n = 0
    for p in payloads:
        bus.publish(key, p, qos)
        n += 1
    return n


# ----------------------------------------------------------------------------- streams


class DelayingBus:
    """A :class:`~common.bus.Bus` that publishes the ``delayed`` keys ``delay_s`` of wall time
    late (everything else passes through): a stream whose messages arrive stale. Wrap a
    service's bus with it in-process (``bootstrap(cfg, bus=DelayingBus(bus, ...))``).

    At a real-time factor r, a wall delay d makes the messages d·r of robot time stale."""

    def __init__(self, inner: Bus, delay_s: float, delayed: Sequence[str]) -> None:
        self.inner = inner
        self.delay_s = delay_s
        self.delayed = tuple(delayed)
        self._heap: list[tuple[float, int, str, bytes, QoS]] = []
        self._n = 0
        self._cv = threading.Condition()
        self._stop = False
        self.sent = 0
        self._thread = threading.Thread(target=self._pump, name="delaying-bus", daemon=True)
        self._thread.start()

    def set_delay(self, delay_s: float) -> None:
        """Change the delay of later publications."""
        self.delay_s = delay_s

    def publish(self, key: str, msg: Any, qos: QoS = QoS.DATA) -> None:
        if self.delay_s <= 0 or not any(key_matches(p, key) for p in self.delayed):
            self.inner.publish(key, msg, qos)
            return
        data = msg if isinstance(msg, bytes) else codec.encode(msg)
        with self._cv:
            self._n += 1
            heapq.heappush(self._heap, (time.monotonic() + self.delay_s, self._n, key, data, qos))
            self._cv.notify()

    def _pump(self) -> None:
        while True:
            with self._cv:
                while not self._stop and (not self._heap or self._heap[0][0] > time.monotonic()):
                    wait = self._heap[0][0] - time.monotonic() if self._heap else None
                    self._cv.wait(wait)
                if self._stop:
                    return
                _, _, key, data, qos = heapq.heappop(self._heap)
            self.inner.publish(key, data, qos)
            self.sent += 1

    def subscribe(self, key: str, capacity: int = 64, handler: Callable[[Received], None] | None = None) -> Inbox:
        return self.inner.subscribe(key, capacity, handler)

    def queryable(self, key: str, capacity: int = 16) -> Inbox:
        return self.inner.queryable(key, capacity)

    def query(self, key: str, request: Request, timeout_s: float = 5.0) -> Any:
        return self.inner.query(key, request, timeout_s)

    def declare_token(self, key: str) -> Any:
        return self.inner.declare_token(key)

    def watch_liveliness(self, key: str) -> LivelinessWatch:
        return self.inner.watch_liveliness(key)

    def alive_tokens(self, key: str, timeout_s: float = 1.0) -> set[str]:
        return self.inner.alive_tokens(key, timeout_s)

    def close(self) -> None:
        """Stop the delay thread (pending messages are dropped); the inner bus stays open."""
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout=5.0)


# ----------------------------------------------------------------------------- measurements


@dataclass
class StateSample:
    """What the fault measurements need from one RobotState (robot time)."""

    stamp_ns: int
    speed_m_s: float
    tip_pos_m: tuple[float, float, float]
    mode: str
    faults: tuple[str, ...]
    estop: bool
    force_n: float
    last_cmd_seq: int
    commanding: bool  # robot_io executes a non-zero command
    wall_ns: int = 0  # when the client received it (monotonic): maps arrivals to robot time


def sample_of(st: RobotState, wall_ns: int = 0) -> StateSample:
    """Reduce a RobotState (received at monotonic ``wall_ns``) to a :class:`StateSample`."""
    return StateSample(st.stamp_ns, float(np.linalg.norm(st.tip_vel_m_s)), tuple(st.tip_pos_m),  # type: ignore[arg-type]
                       st.mode, tuple(st.faults), st.estop, st.ext_force_n, st.last_cmd_seq,
                       bool(np.any(np.abs(st.cmd_vel_m_s) > 0)), wall_ns)


class StateTrace:
    """Every RobotState seen on ``inbox`` (call :meth:`pump` or :meth:`wait`), in robot time.

    A robot clock that goes back (a reset) starts a new *epoch*: only the current epoch is kept
    in :attr:`samples`, so measurements never mix two clocks."""

    def __init__(self, inbox: Inbox) -> None:
        self.inbox = inbox
        self.samples: list[StateSample] = []
        self.decoder = codec.DecodeCounter(logging.getLogger(CLIENT_LOG))
        self.resets = 0
        self._lock = threading.Lock()

    def pump(self, wait_s: float = 0.0) -> int:
        """Take what arrived (waiting up to ``wait_s`` for the first state); returns how many
        states were added."""
        first = self.inbox.recv(timeout_s=wait_s) if wait_s > 0 else None
        n = 0
        for rx in ([first] if first is not None else []) + self.inbox.drain():
            st = self.decoder.decode(rx.key, rx.payload, RobotState)
            if st is None:
                continue
            with self._lock:
                if self.samples and st.stamp_ns < self.samples[-1].stamp_ns:
                    self.samples = []
                    self.resets += 1
                self.samples.append(sample_of(st, rx.wall_ns))
            n += 1
        return n

    @property
    def now_ns(self) -> int:
        """The newest robot stamp seen (0 before any)."""
        self.pump()
        return self.samples[-1].stamp_ns if self.samples else 0

    @property
    def last(self) -> StateSample:
        """The newest state (FaultError before any)."""
        self.pump()
        if not self.samples:
            raise FaultError("no robot state received")
        return self.samples[-1]

    def wait(self, cond: Any, timeout_s: float, what: str) -> StateSample:
        """Pump until ``cond(sample)`` holds for a new sample; that sample (FaultError on timeout)."""
        deadline = time.monotonic() + timeout_s
        seen = len(self.samples)
        while time.monotonic() < deadline:
            resets = self.resets
            self.pump(wait_s=0.05)
            if self.resets != resets:
                seen = 0
            for s in self.samples[min(seen, len(self.samples)):]:
                if cond(s):
                    return s
            seen = len(self.samples)
        raise FaultError(f"timed out after {timeout_s:.0f} s waiting for {what}")

    def wait_robot_time(self, stamp_ns: int, timeout_s: float) -> StateSample:
        """Wait until the robot clock reaches ``stamp_ns``."""
        return self.wait(lambda s: s.stamp_ns >= stamp_ns, timeout_s, f"robot time {stamp_ns / 1e9:.2f} s")

    def between(self, t0_ns: int, t1_ns: int | None = None) -> list[StateSample]:
        """States stamped in [t0, t1] (t1 None: to the end)."""
        self.pump()
        return [s for s in self.samples if s.stamp_ns >= t0_ns and (t1_ns is None or s.stamp_ns <= t1_ns)]

    def last_command_ns(self, after_ns: int = 0) -> int | None:
        """Robot time robot_io accepted its last twist after ``after_ns``: the first state that
        shows the final ``last_cmd_seq`` (None if no twist was accepted after ``after_ns``)."""
        states = self.between(after_ns)
        if not states:
            return None
        final = states[-1].last_cmd_seq
        prev = [s for s in self.samples if s.stamp_ns < after_ns]
        if prev and prev[-1].last_cmd_seq == final and final >= 0:
            return None
        for s in states:
            if s.last_cmd_seq == final:
                return s.stamp_ns
        return None

    def last_motion_command_ns(self, after_ns: int = 0) -> int | None:
        """Robot time of the last state after ``after_ns`` in which robot_io executed a non-zero
        command (None if it never did)."""
        moving = [s for s in self.between(after_ns) if s.commanding]
        return moving[-1].stamp_ns if moving else None

    def stopped_at_ns(self, after_ns: int, until_ns: int | None = None) -> int | None:
        """First robot time at or after ``after_ns`` from which the tip speed stays below
        0.1 mm/s up to ``until_ns`` (None: the end of the trace); None if it is still moving."""
        states = self.between(after_ns, until_ns)
        t: int | None = None
        for s in states:
            moving = s.speed_m_s >= STOPPED_M_S
            t = None if moving else (s.stamp_ns if t is None else t)
        return t

    def robot_time_at(self, wall_ns: int) -> int | None:
        """The robot time the client knew at monotonic ``wall_ns``: the stamp of the newest state
        received by then (None before the first)."""
        self.pump()
        i = bisect.bisect_right([s.wall_ns for s in self.samples], wall_ns)
        return self.samples[i - 1].stamp_ns if i > 0 else None

    def max_speed(self, t0_ns: int, t1_ns: int | None = None) -> float:
        """Highest tip speed (m/s) in [t0, t1]."""
        states = self.between(t0_ns, t1_ns)
        return max((s.speed_m_s for s in states), default=0.0)

    def displacement_m(self, t0_ns: int, t1_ns: int | None = None) -> float:
        """Largest distance (m) of the tip from where it was at t0, over [t0, t1]."""
        states = self.between(t0_ns, t1_ns)
        if not states:
            return 0.0
        p0 = np.asarray(states[0].tip_pos_m)
        return float(max(np.linalg.norm(np.asarray(s.tip_pos_m) - p0) for s in states))

    def max_force_n(self, t0_ns: int, t1_ns: int | None = None) -> float:
        """Highest measured contact force (N) in [t0, t1]."""
        return max((s.force_n for s in self.between(t0_ns, t1_ns)), default=0.0)


class TwistStreamer:
    """A servo stand-in: streams one tip velocity on ``keys.twist`` every ``period_s`` of robot
    time (stamped with the newest robot state), in a thread, until :meth:`stop`. Declares servo's
    liveliness token unless told not to."""

    def __init__(self, bus: Bus, keys: Keys, velocity_m_s: Sequence[float], period_s: float = 0.02,
                 *, declare_token: bool = True) -> None:
        self.bus, self.keys = bus, keys
        self.velocity = [float(v) for v in velocity_m_s]
        self.period_ns = int(period_s * NS_PER_S)
        self.states = bus.subscribe(keys.robot_state, capacity=256)
        self.token = bus.declare_token(keys.alive("servo")) if declare_token else None
        self.seq = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="twist-streamer", daemon=True)

    def start(self) -> TwistStreamer:
        """Start streaming."""
        self._thread.start()
        return self

    def _run(self) -> None:
        next_ns: int | None = None
        while not self._stop.is_set():
            rx = self.states.recv(timeout_s=0.1)
            items = ([rx] if rx is not None else []) + self.states.drain()
            if not items:
                continue
            newest = max((codec.decode(i.payload, RobotState) for i in items), key=lambda st: st.stamp_ns)
            stamp = newest.stamp_ns
            if "no_servo_liveliness" in newest.faults:
                continue  # robot_io has not seen the token yet: twists now would only be refused
            if next_ns is None or stamp >= next_ns or stamp < next_ns - 10 * self.period_ns:
                self.bus.publish(self.keys.twist, Twist(stamp, self.seq, self.velocity, "servo"), QoS.CONTROL)
                self.seq += 1
                next_ns = stamp + self.period_ns

    def stop(self) -> None:
        """Stop streaming (robot_io's watchdog then stops the arm)."""
        self._stop.set()
        self._thread.join(timeout=5.0)


def ms(ns: int | None) -> float | None:
    """Nanoseconds to milliseconds (None stays None)."""
    return None if ns is None else ns / NS_PER_MS


# ----------------------------------------------------------------------------- processes


def service_pid(sup: Any, name: str) -> int:
    """The pid of a program run by the supervisor (:class:`drs_scan.launch.Supervisor`)."""
    pid = sup.pid(name)
    if pid is None:
        raise FaultError(f"{name} is not running under the supervisor")
    return pid


def signal_service(sup: Any, name: str, sig: int) -> int:
    """Send ``sig`` to a supervised service; returns its pid."""
    pid = service_pid(sup, name)
    log.info("fault: %s -> %s (pid %d)", signal.Signals(sig).name, name, pid)
    os.kill(pid, sig)
    return pid


def program_state(sup: Any, name: str) -> tuple[str, int | None]:
    """(supervisor state, pid or None) of one program, e.g. ('RUNNING', 1234)."""
    from .launch import program_states

    return program_states(sup).get(name, ("UNKNOWN", None))


# ----------------------------------------------------------------------------- network


@dataclass
class NetNs:
    """Two network namespaces joined by a veth pair (``scripts/netns.sh``): ``drs-robot``
    (10.77.0.1) and ``drs-gpu`` (10.77.0.2). Needs root and ``ip netns``."""

    suffix: str = ""
    """Appended to the namespace and veth names (``DRS_NETNS_SUFFIX`` of the script, at most 5
    characters): two runs on one machine then do not share a pair."""
    script: Path = NETNS_SCRIPT
    robot_ip: str = "10.77.0.1"
    gpu_ip: str = "10.77.0.2"
    events: list[tuple[float, str]] = field(default_factory=list)

    @property
    def robot(self) -> str:
        """The robot host's namespace."""
        return f"drs-robot{self.suffix}"

    @property
    def gpu(self) -> str:
        """The GPU host's namespace."""
        return f"drs-gpu{self.suffix}"

    @staticmethod
    def unavailable_reason() -> str:
        """Why namespaces cannot be used here ('' if they can)."""
        if os.geteuid() != 0:
            return "network namespaces need root (CI runs as root)"
        try:
            probe = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=10)
        except (FileNotFoundError, subprocess.TimeoutExpired) as exc:
            return f"`ip netns` unavailable: {exc}"
        if probe.returncode != 0:
            return f"`ip netns` unavailable: {probe.stderr.strip()}"
        try:
            tc = subprocess.run(["tc", "-V"], capture_output=True, text=True, timeout=10)
        except FileNotFoundError:
            return "`tc` (iproute2) missing"
        return "" if tc.returncode == 0 else "`tc` unavailable"

    def _run(self, *args: str) -> None:
        env = {**os.environ, "DRS_NETNS_SUFFIX": self.suffix}
        if args[0] == "starve" and len(args) > 1:
            env["RATE"] = args[1]
        proc = subprocess.run(["bash", str(self.script), args[0]], capture_output=True, text=True, timeout=30,
                              env=env)
        self.events.append((time.monotonic(), " ".join(args)))
        if proc.returncode != 0:
            raise FaultError(f"netns.sh {' '.join(args)} failed: {proc.stderr.strip()}")

    def exists(self) -> bool:
        """True if both namespaces exist."""
        out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=10).stdout
        names = {line.split()[0] for line in out.splitlines() if line.strip()}
        return {self.robot, self.gpu} <= names

    def up(self) -> None:
        """Create the namespaces (tearing down a stale pair first)."""
        if self.exists():
            self.down()
        self._run("up")

    def down(self) -> None:
        """Delete both namespaces (their processes lose the link)."""
        self._run("down")

    def cut(self) -> None:
        """Take the link down, both ways."""
        self._run("cut")

    def restore(self) -> None:
        """Bring the link back up."""
        self._run("restore")

    def starve(self, rate: str = "100kbit") -> None:
        """Token-bucket filter on both ends (``tc tbf rate RATE``)."""
        self._run("starve", rate)

    def unstarve(self) -> None:
        """Remove the filter."""
        self._run("unstarve")

    def exec_prefix(self, ns: str) -> list[str]:
        """The command prefix that runs a program inside namespace ``ns``."""
        return ["ip", "netns", "exec", ns]


def iter_lines(path: Path) -> Iterator[str]:
    """Lines of a text file ('' if it does not exist)."""
    if path.exists():
        yield from path.read_text(errors="replace").splitlines()


UNHANDLED_MARKERS = ("Traceback (most recent call last)", "Exception in thread", "Fatal Python error")


def unhandled_exceptions(log_dir: Path) -> dict[str, int]:
    """Count tracebacks and thread deaths in each service log of a run directory (``*.log``)."""
    out: dict[str, int] = {}
    for path in sorted(Path(log_dir).glob("*.log")):
        n = sum(1 for line in iter_lines(path) if any(m in line for m in UNHANDLED_MARKERS))
        out[path.stem] = n
    return out


def write_untrained_models(models_dir: Path) -> Path:
    """Freshly initialised perception networks (tip, light, height; default specs) saved as
    checkpoints in ``models_dir``: the real perception pipeline loads and runs them (its outputs
    mean nothing), exported to ONNX beside them (the service's runtime files). For running
    perception where weights are not trained yet."""
    from services.perception import checkpoint
    from services.perception.config import ModelSpecs
    from services.perception.export import export_all

    specs = ModelSpecs()
    models_dir = Path(models_dir)
    models_dir.mkdir(parents=True, exist_ok=True)
    for kind, spec in (("tip", specs.tip), ("light", specs.light), ("height", specs.height)):
        checkpoint.save(checkpoint.path_for(models_dir, kind), kind, spec, checkpoint.build(kind, spec),
                        meta={"untrained": True})
    export_all(models_dir, ["tip", "light", "height"], command="write_untrained_models")
    return models_dir


# ----------------------------------------------------------------------------- the system under faults


@dataclass
class FaultSystemConfig:
    """The system the fault tests and the soak run: services as processes under supervisord on
    free loopback ports; robot_io on the twin, by default with its cameras off and the oracle as
    perception; with ``perception`` in ``services`` (and ``cameras``) the real perception service."""

    run_dir: str = "runs/faults"
    services: list[str] = field(default_factory=lambda: ["robot_io", "oracle", "servo", "spectro", "recorder"])
    cameras: bool = False
    """robot_io's cameras (the real perception needs them; the oracle does not)."""
    real_time_factor: float = 1.0
    truth_hz: float = 100.0
    robot_set: list[str] = field(default_factory=list)
    servo_set: list[str] = field(default_factory=list)
    spectro_set: list[str] = field(default_factory=lambda: ["calibration.averages=3"])
    oracle_set: list[str] = field(default_factory=list)
    perception_set: list[str] = field(default_factory=list)
    ready_timeout_s: float = 120.0
    sample: str = "liver_phantom"
    line_length_mm: float = 12.0
    speed_mm_s: float = 5.0
    start_height_mm: float = 2.0
    """Start pose of the tip above the line start (mm): a short approach, the scan is what faults hit."""
    twin_seed: int = 1


def _set_args(sets: Sequence[str]) -> str:
    return " ".join(f"--set {s}" for s in sets)


class Series:
    """Messages of one type from an inbox, decoded and kept in arrival order (a client's log)."""

    def __init__(self, inbox: Inbox, cls: type) -> None:
        self.inbox, self.cls = inbox, cls
        self.items: list[Any] = []
        self.arrivals: list[int] = []  # monotonic ns of each item's reception
        self.decoder = codec.DecodeCounter(logging.getLogger(CLIENT_LOG))

    def pump(self, wait_s: float = 0.0) -> list[Any]:
        """Take what arrived (waiting up to ``wait_s`` for the first); returns the new items."""
        first = self.inbox.recv(timeout_s=wait_s) if wait_s > 0 else None
        new: list[Any] = []
        for rx in ([first] if first is not None else []) + self.inbox.drain():
            msg = self.decoder.decode(rx.key, rx.payload, self.cls)
            if msg is not None:
                new.append(msg)
                self.arrivals.append(rx.wall_ns)
        self.items += new
        return new

    def wait(self, cond: Any, timeout_s: float, what: str) -> Any:
        """The first newly arriving item satisfying ``cond`` (FaultError after ``timeout_s`` wall)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for item in self.pump(wait_s=0.1):
                if cond(item):
                    return item
        raise FaultError(f"timed out after {timeout_s:.0f} s waiting for {what}")


class FaultSystem:
    """A launched system plus a client: traces of robot state, servo status and spectra, and the
    steps a fault test needs (start a scan, reach mid-scan, kill or pause a service, wait for the
    supervisor's restart). Use as a context manager."""

    def __init__(self, cfg: FaultSystemConfig) -> None:
        from . import launch

        self.cfg = cfg
        self.keys = Keys()
        ports = launch.free_ports()
        cameras = [] if cfg.cameras else ["scene.enabled=false", "wrist.enabled=false"]
        extra = {"robot_io": _set_args(["backend=sim", *cameras, f"real_time_factor={cfg.real_time_factor}",
                                        f"truth_hz={cfg.truth_hz}", *cfg.robot_set]),
                 "servo": _set_args(cfg.servo_set), "spectro": _set_args(cfg.spectro_set),
                 "oracle": _set_args(cfg.oracle_set), "perception": _set_args(cfg.perception_set)}
        self.lcfg = launch.LaunchConfig(run_dir=cfg.run_dir, services=list(cfg.services), ports=ports,
                                        ready_timeout_s=cfg.ready_timeout_s, extra_args=extra)
        self.sup: Any = None
        self.bus: Any = None
        self.client: Any = None
        self.lines = 0

    # ------------------------------------------------------------------ life cycle

    def __enter__(self) -> FaultSystem:
        self.up()
        return self

    def __exit__(self, *exc: object) -> None:
        self.down()

    def up(self) -> None:
        """Start supervisord and the services, join the bus, calibrate the spectrometer."""
        from . import launch

        Path(self.cfg.run_dir).mkdir(parents=True, exist_ok=True)
        launch.Supervisor(self.lcfg).shutdown()  # one left over in this run directory
        self.attach(launch.up(self.lcfg), launch.client_bus_config(self.lcfg))
        self.client.robot("reset", seed=self.cfg.twin_seed)
        if "spectro" in self.cfg.services:
            self.calibrate()

    def attach(self, sup: Any, bus_cfg: Any) -> None:
        """Join an already launched system: its supervisor and a bus configuration (the
        two-host client does this from inside the robot's network namespace)."""
        from common.bus import ZenohBus

        from .client import SystemClient

        self.sup = sup
        self.bus = ZenohBus(bus_cfg)
        self.client = SystemClient(self.bus, self.keys)
        self.watches = {s: self.bus.watch_liveliness(self.keys.alive(s)) for s in self.cfg.services}
        self.trace = StateTrace(self.bus.subscribe(self.keys.robot_state, capacity=500_000))
        self.status = Series(self.bus.subscribe(self.keys.servo_status, capacity=100_000), ServoStatus)
        self.spectra = Series(self.bus.subscribe(self.keys.spectrum, capacity=100_000), Spectrum)
        self.trace.wait(lambda s: True, self.cfg.ready_timeout_s, "robot state")

    def down(self) -> None:
        """Close the client and stop everything."""
        if self.bus is not None:
            self.bus.close()
            self.bus = None
        if self.sup is not None:
            self.sup.shutdown()
            self.sup = None

    def calibrate(self) -> None:
        """Dark then white reference (the sim spectrometer needs no lamp switching)."""
        self.client.spectro("calibrate", kind="dark")
        self.client.spectro("calibrate", kind="white")

    @property
    def perception(self) -> str:
        """The program that plays perception (``oracle`` or ``perception``)."""
        return "oracle" if "oracle" in self.cfg.services else "perception"

    @property
    def log_dir(self) -> Path:
        """Where supervisord puts the service logs."""
        return Path(self.cfg.run_dir) / "logs"

    # ------------------------------------------------------------------ processes

    def pid(self, service: str) -> int:
        """The service's pid under the supervisor."""
        return service_pid(self.sup, service)

    def signal(self, service: str, sig: int) -> int:
        """Send ``sig`` to a service; returns its pid."""
        return signal_service(self.sup, service, sig)

    def wait_token(self, service: str, alive: bool, timeout_s: float = 60.0) -> None:
        """Wait until the service's liveliness token is (or is no longer) on the bus."""
        watch = self.watches[service]
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if watch.alive() == alive:
                return
            self.trace.pump(wait_s=0.05)
        raise FaultError(f"{service} token still {'absent' if alive else 'present'} after {timeout_s:.0f} s")

    def wait_restarted(self, service: str, old_pid: int, timeout_s: float = 90.0) -> int:
        """Wait until the supervisor runs the service again under a new pid and its token is
        back; returns the new pid."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            state, pid = program_state(self.sup, service)
            if state == "RUNNING" and pid not in (None, old_pid):
                self.wait_token(service, True, max(1.0, deadline - time.monotonic()))
                return int(pid)  # type: ignore[arg-type]
            self.trace.pump(wait_s=0.2)
        raise FaultError(f"{service} was not restarted by the supervisor within {timeout_s:.0f} s")

    # ------------------------------------------------------------------ scans

    def line_px(self, sample: str | None = None, length_mm: float | None = None) -> tuple[list[float], list[float],
                                                                                          tuple[float, float]]:
        """A line along x across the middle of ``sample`` (scene pixels), and its start (x, y) m."""
        sample = sample or self.cfg.sample
        half = (length_mm or self.cfg.line_length_mm) / 2000.0
        self.client.truth_inbox().drain()  # whatever junk a fault test put on drs/sim/truth
        centre = self.client.robot("sample", id=sample)["tip_pos_m"]
        start_xy = (centre[0] - half, centre[1])
        a = self.client.surface_pixel(*start_xy)
        b = self.client.surface_pixel(centre[0] + half, centre[1])
        return [float(v) for v in a], [float(v) for v in b], start_xy

    def start_line(self, *, sample: str | None = None, sample_id: str = "", length_mm: float | None = None,
                   start_height_mm: float | None = None, speed_mm_s: float | None = None) -> str:
        """Place the tip above the start of a fresh line on ``sample`` and send the line to
        servo; returns its line id once servo has accepted it."""
        self.wait_idle()
        start_px, end_px, start_xy = self.line_px(sample, length_mm)
        height = self.cfg.start_height_mm if start_height_mm is None else start_height_mm
        placed = self.client.robot("place", x_m=start_xy[0], y_m=start_xy[1], height_mm=height)
        features = self.bus.subscribe(self.keys.features, capacity=8)
        self.client.wait_message(features, Features, lambda f: f.stamp_ns >= int(placed["time_ns"]),
                                 self.cfg.ready_timeout_s, "perception outputs after the placement")
        features.close()
        self.lines += 1
        line_id = f"fault-{os.getpid()}-{self.lines}"
        self.status.pump()
        self.bus.publish(self.keys.target, Target(start_px, end_px, speed_mm_s or self.cfg.speed_mm_s, line_id,
                                                  sample_id))
        accepted = self.status.wait(
            lambda s: (s.line_id == line_id and s.stage == "approach") or s.refuses(line_id),
            30.0, f"servo accepting {line_id}")
        if accepted.stage != "approach" or accepted.line_id != line_id:
            raise FaultError(accepted.reason)
        return line_id

    def wait_stage(self, line_id: str, stages: Sequence[str], timeout_s: float = 60.0,
                   min_progress: float = 0.0) -> ServoStatus:
        """The first status of ``line_id`` in one of ``stages`` (with at least ``min_progress``)."""
        for s in self.status.items:
            if s.line_id == line_id and s.stage in stages and s.progress >= min_progress:
                return s
        return self.status.wait(lambda s: s.line_id == line_id and s.stage in stages and s.progress >= min_progress,
                                timeout_s, f"{line_id} in {list(stages)}")

    def mid_scan(self, line_id: str, progress: float = 0.15, timeout_s: float = 60.0) -> ServoStatus:
        """Wait until servo is scanning ``line_id`` and has covered ``progress`` of it."""
        return self.wait_stage(line_id, ["scan"], timeout_s, min_progress=progress)

    def servo_stage(self) -> ServoStatus:
        """Servo's newest status (waits for one)."""
        new = self.status.pump(wait_s=0.5)
        if new:
            return new[-1]
        return self.status.wait(lambda s: True, 10.0, "servo status")

    def wait_idle(self, timeout_s: float = 60.0) -> None:
        """Wait until servo accepts targets and robot_io holds still in idle (not e-stopped)."""
        self.status.wait(lambda s: s.stage in ("idle", "done", "aborted"), timeout_s, "servo ready")
        self.trace.wait(lambda s: s.mode == "idle" and not s.estop, timeout_s, "robot idle")

    def ensure_running(self, timeout_s: float = 90.0) -> None:
        """Start any program that is not running (a test that failed half-way) and wait for
        every token."""
        for service in self.cfg.services:
            state, _ = program_state(self.sup, service)
            if state not in ("RUNNING", "STARTING"):
                log.warning("%s is %s: starting it", service, state)
                self.sup.ctl("start", service)
            elif state == "RUNNING":
                self.signal(service, signal.SIGCONT)  # harmless, unless left paused by a failed test
        for service in self.cfg.services:
            self.wait_token(service, True, timeout_s)

    def recover(self) -> None:
        """Back to a clean state between faults: release the e-stop, clear a protective stop."""
        self.bus.publish(self.keys.estop, EStop(engage=False, reason="fault test recovery", source="faults"),
                         QoS.CONTROL)
        self.trace.wait(lambda s: not s.estop, 30.0, "e-stop released")
        self.client.robot("clear")


# ----------------------------------------------------------------------------- outcome measurements


def last_before_gap(stamps: Sequence[int], gap_ns: int = 100 * NS_PER_MS) -> int:
    """The last stamp before the first gap longer than ``gap_ns``."""
    for a, b in zip(stamps, stamps[1:], strict=False):
        if b - a > gap_ns:
            return int(a)
    return int(stamps[-1])


def fresh_stamps(fs: FaultSystem, outputs: Series, since_ns: int, fresh_ns: int = 200 * NS_PER_MS) -> list[int]:
    """Stamps of the usable perception outputs (:func:`usable`) that were *fresh* when they
    arrived (younger than ``fresh_ns`` against the robot time known then: servo's hold bound), in
    arrival order.
    Outputs held back by a cut or starved link arrive late and stale: they are left out."""
    out = []
    for msg, wall in zip(outputs.items, outputs.arrivals, strict=True):
        if not usable(msg):
            continue
        now = fs.trace.robot_time_at(wall)
        if msg.stamp_ns >= since_ns and now is not None and now - msg.stamp_ns <= fresh_ns:
            out.append(msg.stamp_ns)
    return out


def usable(msg: Any) -> bool:
    """Whether servo would use this perception output (features: tip and light valid)."""
    if isinstance(msg, Features):
        return bool(msg.tip_valid and msg.light_valid)
    return bool(getattr(msg, "valid", True))


def hold_start_ns(trace: StateTrace, t0_ns: int, t1_ns: int | None) -> int | None:
    """Start of servo's hold in [t0, t1): the first state after the last one in which robot_io
    still executed a non-zero command (a watchdog blip before the hold, when a delayed twist
    came back, does not count). None if robot_io never stopped commanding in the window."""
    states = trace.between(t0_ns, None if t1_ns is None else t1_ns - 1)
    last = max((i for i, s in enumerate(states) if s.commanding), default=-1)
    return states[last + 1].stamp_ns if last + 1 < len(states) else None


def loss_metrics(fs: FaultSystem, line_id: str, features: Series, since_ns: int) -> dict[str, Any]:
    """What happened after fresh perception outputs stopped reaching servo (robot time, ms):

    - ``t_lost_ns``: stamp of the last fresh feature before the first gap in fresh features
      (:func:`fresh_stamps`; a restarted or reconnected perception is fresh again later);
    - ``hold_after_lost_ms``: until robot_io stops executing non-zero commands for good before the
      retract (servo's hold, :func:`hold_start_ns`);
    - ``stop_after_hold_ms``: from that hold until the tip stays below 0.1 mm/s (up to the retract);
    - ``abort_retract_after_lost_ms``: until servo reports ``retract`` for the line (None if never);
    - ``retract_mm``: how far the tip rose during the retract.
    """
    features.pump()
    stamps = fresh_stamps(fs, features, since_ns)
    if not stamps:
        raise FaultError("no fresh perception output after the fault's start")
    t_lost = last_before_gap(stamps)
    fs.status.pump()
    retract = next((s for s in fs.status.items if s.line_id == line_id and s.stage == "retract"
                    and s.stamp_ns >= t_lost), None)
    t_hold = hold_start_ns(fs.trace, t_lost, retract.stamp_ns if retract else None)
    out: dict[str, Any] = {"t_lost_ns": t_lost, "hold_after_lost_ms": ms(None if t_hold is None else t_hold - t_lost)}
    window = fs.trace.between(t_lost, retract.stamp_ns if retract else t_lost + 3 * NS_PER_S)
    out["commanding_runs_ms"] = _runs([(s.stamp_ns - t_lost) / NS_PER_MS for s in window if s.commanding])
    if t_hold is not None:
        stopped = fs.trace.stopped_at_ns(t_hold, retract.stamp_ns if retract else None)
        out["stop_after_hold_ms"] = ms(None if stopped is None else stopped - t_hold)
    out["abort_retract_after_lost_ms"] = ms(None if retract is None else retract.stamp_ns - t_lost)
    if retract is not None:
        during = fs.trace.between(retract.stamp_ns, retract.stamp_ns + 6 * NS_PER_S)
        out["retract_mm"] = (max(s.tip_pos_m[2] for s in during) - during[0].tip_pos_m[2]) * 1e3 if during else None
    return out


def _runs(times_ms: list[float], gap_ms: float = 10.0) -> list[list[float]]:
    """Consecutive sample times grouped into [start, end] runs (a diagnosis of when robot_io
    still executed commands after perception was lost)."""
    runs: list[list[float]] = []
    for t in times_ms:
        if runs and t - runs[-1][1] <= gap_ms:
            runs[-1][1] = t
        else:
            runs.append([t, t])
    return runs[:10]


def quiet_metrics(fs: FaultSystem, t0_ns: int, seconds: float, timeout_s: float = 60.0) -> dict[str, float]:
    """Watch ``seconds`` of robot time from ``t0_ns``: the highest tip speed (mm/s) and the
    largest displacement (mm) — both ~0 when nothing resumed motion by itself."""
    fs.trace.wait_robot_time(t0_ns + int(seconds * NS_PER_S), timeout_s)
    return {"max_speed_mm_s": fs.trace.max_speed(t0_ns) * 1e3, "moved_mm": fs.trace.displacement_m(t0_ns) * 1e3}
