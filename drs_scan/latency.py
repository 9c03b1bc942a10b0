"""End-to-end latency of the closed loop: a camera frame → the twist command it caused.

What is measured (``drs bench latency``): one listener process (:func:`listen`, run as
``python -m drs_scan.latency``), on its own Zenoh session on the same host, stamps with
``time.monotonic_ns()`` the arrival of every

- scene frame (``keys.camera_scene``, robot_io → perception): ``Image.stamp_ns``;
- feature (``keys.features``, perception → servo): ``Features.stamp_ns`` = its source frame's
  stamp (``predicted`` when the filter's prediction stood in for a frame the networks skipped);
- twist (``keys.twist``, servo → robot_io): ``Twist.source_stamp_ns`` = the stamp of the
  features it was computed from;
- servo status (stage over robot time) and robot state (robot time at an arrival).

It receives each message as robot_io, perception or servo do (a peer on the same loopback
mesh), so a twist's arrival here stands for its arrival at robot_io, and a frame's for its
arrival at perception. :func:`pair` then takes every *fresh* twist (the first with a new
``source_stamp_ns``; servo repeats a held command between features) sent while servo was in
approach or scan, finds the frame and the feature with that stamp and gives

- ``e2e`` = twist arrival − frame arrival (wall ms),
- ``frame_to_features`` = feature arrival − frame arrival (decode, networks, filters),
- ``features_to_twist`` = twist arrival − feature arrival (servo's wake-up and control step).

The listener is one more subscriber of robot_io's frames: robot_io writes each 0.9 MB frame to
perception, the recorder and the listener over separate links, so on a loaded machine our copy
can arrive after perception's. Such a pair understates the latency; when even the features
beat our frame copy it is counted (``frame_after_features``), and likewise a twist that beat our
copy of its features (``features_after_twist``, a few µs: the twist is real-time priority). Every
pair within ±``MAX_PAIR_MS`` is kept in the figures.

Not included: the render of the frame before robot_io publishes it (reported apart, in robot
time, as ``frame_age_at_arrival_ms_robot``: robot time of the newest robot state at the
frame's arrival − the frame's stamp) and robot_io's own pick-up of the twist at its next
control step. All times are wall (monotonic) except where the name says robot.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.schemas import Stage

log = logging.getLogger(__name__)

ACTIVE_STAGES = (Stage.APPROACH, Stage.SCAN)
MAX_PAIR_MS = 5000.0
"""A twist more than this after (or before) its frame is not paired: a robot-clock restart
made stamps repeat, or the stamp belongs to an earlier epoch."""


@dataclass
class Arrivals:
    """What the listener received, each with its arrival (monotonic wall ns)."""

    frames: list[tuple[int, int]] = field(default_factory=list)
    """(Image.stamp_ns, wall_ns) of scene frames."""
    features: list[tuple[int, int, bool]] = field(default_factory=list)
    """(Features.stamp_ns, wall_ns, predicted)."""
    twists: list[tuple[int, int, int]] = field(default_factory=list)
    """(Twist.stamp_ns, Twist.source_stamp_ns, wall_ns)."""
    statuses: list[tuple[int, str]] = field(default_factory=list)
    """(ServoStatus.stamp_ns, stage)."""
    states: list[tuple[int, int]] = field(default_factory=list)
    """(RobotState.stamp_ns, wall_ns)."""
    dropped: dict[str, int] = field(default_factory=dict)
    """Samples the listener's own inboxes overflowed on (should be 0)."""

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Arrivals:
        return cls(frames=[tuple(x) for x in data.get("frames", [])],  # type: ignore[misc]
                   features=[(int(a), int(b), bool(c)) for a, b, c in data.get("features", [])],
                   twists=[tuple(x) for x in data.get("twists", [])],  # type: ignore[misc]
                   statuses=[(int(a), str(b)) for a, b in data.get("statuses", [])],
                   states=[tuple(x) for x in data.get("states", [])],  # type: ignore[misc]
                   dropped=dict(data.get("dropped", {})))


@dataclass
class Pairing:
    """Fresh active twists matched to their frame and feature (one entry per twist)."""

    e2e_ms: np.ndarray
    frame_to_features_ms: np.ndarray
    features_to_twist_ms: np.ndarray
    predicted: np.ndarray
    """True where the twist's feature was a prediction (its frame skipped by the networks)."""
    counts: dict[str, int]


def stage_at(stamps_ns: np.ndarray, statuses: Sequence[tuple[int, str]]) -> list[str]:
    """Servo's stage in force at each robot time: that of the latest status stamped at or before
    it (idle before the first)."""
    st = sorted(statuses)
    st_ns = np.array([s for s, _ in st], np.int64)
    idx = np.searchsorted(st_ns, stamps_ns, side="right") - 1
    return [st[i][1] if i >= 0 else Stage.IDLE for i in idx]


def pair(arr: Arrivals, stages: Iterable[str] = ACTIVE_STAGES, max_ms: float = MAX_PAIR_MS) -> Pairing:
    """Match every fresh twist sent in one of ``stages`` to its frame and feature (by stamp;
    the first arrival of each stamp counts) and give the latencies in wall ms. Twists without
    a received frame or feature of their stamp, or further than ``max_ms`` from the frame, are
    counted and left out."""
    frames: dict[int, int] = {}
    for stamp, wall in arr.frames:
        frames.setdefault(stamp, wall)
    feats: dict[int, tuple[int, bool]] = {}
    for stamp, wall, predicted in arr.features:
        feats.setdefault(stamp, (wall, predicted))
    twists = sorted(arr.twists, key=lambda t: t[2])
    active = set(stages)
    stage = stage_at(np.array([t[0] for t in twists], np.int64), arr.statuses) if twists else []
    seen: set[int] = set()
    e2e, hop1, hop2, pred = [], [], [], []
    counts = {"twists": len(twists), "fresh_twists": 0, "fresh_active": 0, "no_frame": 0, "no_features": 0,
              "out_of_range": 0, "frame_after_features": 0, "features_after_twist": 0,
              "frames": len(frames), "features": len(feats)}
    for (_stamp, source, wall), st in zip(twists, stage, strict=True):
        if source <= 0 or source in seen:
            continue  # a held command repeated, or no features yet
        seen.add(source)
        counts["fresh_twists"] += 1
        if st not in active:
            continue
        counts["fresh_active"] += 1
        f_wall = frames.get(source)
        if f_wall is None:
            counts["no_frame"] += 1
            continue
        feat = feats.get(source)
        if feat is None:
            counts["no_features"] += 1
            continue
        total = (wall - f_wall) / 1e6
        if not -max_ms <= total <= max_ms:
            counts["out_of_range"] += 1
            continue
        counts["frame_after_features"] += feat[0] < f_wall  # our copy of the frame came late
        counts["features_after_twist"] += wall < feat[0]  # our copy of the features came late
        e2e.append(total)
        hop1.append((feat[0] - f_wall) / 1e6)
        hop2.append((wall - feat[0]) / 1e6)
        pred.append(feat[1])
    counts["paired"] = len(e2e)
    return Pairing(np.asarray(e2e, float), np.asarray(hop1, float), np.asarray(hop2, float),
                   np.asarray(pred, bool), counts)


def stats(ms: np.ndarray) -> dict[str, float | int | None]:
    """n, mean, p50, p90, p99 and max of milliseconds (linear-interpolated percentiles)."""
    a = np.asarray(ms, float)
    if a.size == 0:
        return {"n": 0, "mean": None, "p50": None, "p90": None, "p99": None, "max": None}
    r = lambda x: round(float(x), 2)  # noqa: E731
    return {"n": int(a.size), "mean": r(a.mean()), "p50": r(np.percentile(a, 50)), "p90": r(np.percentile(a, 90)),
            "p99": r(np.percentile(a, 99)), "max": r(a.max())}


def frame_age_ms_robot(arr: Arrivals) -> np.ndarray:
    """Per scene frame: robot time of the newest robot state received by the frame's arrival
    minus the frame's stamp (render + publication, robot ms; 5 ms resolution at 200 Hz)."""
    if not arr.states or not arr.frames:
        return np.zeros(0)
    states = sorted(arr.states, key=lambda s: s[1])
    walls = np.array([w for _, w in states], np.int64)
    stamps = np.array([s for s, _ in states], np.int64)
    out = []
    for stamp, wall in arr.frames:
        i = int(np.searchsorted(walls, wall, side="right"))
        if i > 0 and 0 <= stamps[i - 1] - stamp < 5e9:
            out.append((stamps[i - 1] - stamp) / 1e6)
    return np.asarray(out, float)


def stream_rtf(arr: Arrivals) -> float | None:
    """Robot time over wall time across the robot states received (None with fewer than two)."""
    if len(arr.states) < 2:
        return None
    (s0, w0), (s1, w1) = min(arr.states, key=lambda s: s[1]), max(arr.states, key=lambda s: s[1])
    return (s1 - s0) / (w1 - w0) if w1 > w0 and s1 >= s0 else None


def summarise(p: Pairing, arr: Arrivals) -> dict[str, Any]:
    """The benchmark's latency figures from a pairing."""
    measured = ~p.predicted
    return {
        "e2e_latency_ms_p50": stats(p.e2e_ms)["p50"],
        "e2e_latency_ms_p99": stats(p.e2e_ms)["p99"],
        "samples": int(p.e2e_ms.size),
        "e2e_ms": stats(p.e2e_ms),
        "hops_ms": {"frame_to_features": stats(p.frame_to_features_ms),
                    "features_to_twist": stats(p.features_to_twist_ms)},
        "e2e_ms_measured_features": stats(p.e2e_ms[measured]),
        "e2e_ms_predicted_features": stats(p.e2e_ms[~measured]),
        "frame_age_at_arrival_ms_robot": stats(frame_age_ms_robot(arr)),
        "counts": {**p.counts, "predicted": int(p.predicted.sum())},
        "listener_dropped": arr.dropped,
    }


# ---------------------------------------------------------------------------- the listener


def image_stamp(payload: bytes) -> int | None:
    """``stamp_ns`` of an encoded :class:`~common.schemas.Image` read from the head of the
    msgpack map (the pixels after it are not decoded); None if it is not there."""
    import msgpack

    up = msgpack.Unpacker(raw=False)
    up.feed(payload[:512])
    try:
        for _ in range(up.read_map_header()):
            key = up.unpack()
            if key == "stamp_ns":
                value = up.unpack()
                return int(value) if isinstance(value, int) else None
            up.skip()
    except (msgpack.OutOfData, ValueError, TypeError, msgpack.ExtraData):
        return None
    return None


def listen(connect: list[str], out: str, prefix: str = "drs") -> int:
    """Run the listener until SIGTERM/SIGINT; then write its :class:`Arrivals` to ``out`` (JSON).
    Prints ``ready`` on stdout once a scene frame and a robot state have arrived."""
    from common import codec
    from common.bus import BusConfig, ZenohBus
    from common.keys import Keys
    from common.schemas import Features, Image, RobotState, ServoStatus, Twist
    from common.service import stop_event_on_signals

    sys.setswitchinterval(0.0005)  # the decode thread must not hold back the arrival callbacks
    stop = stop_event_on_signals()
    keys = Keys(prefix)
    arr = Arrivals()
    decoder = codec.DecodeCounter(log)
    with ZenohBus(BusConfig(connect=connect, key_prefix=prefix)) as bus:
        boxes = {"frames": (bus.subscribe(keys.camera_scene, capacity=64), Image),
                 "features": (bus.subscribe(keys.features, capacity=100_000), Features),
                 "twists": (bus.subscribe(keys.twist, capacity=100_000), Twist),
                 "statuses": (bus.subscribe(keys.servo_status, capacity=100_000), ServoStatus),
                 "states": (bus.subscribe(keys.robot_state, capacity=100_000), RobotState)}
        ready = False
        while not stop.is_set():
            for name, (box, cls) in boxes.items():
                for rx in box.drain():
                    if name == "frames":  # only the stamp: no 0.9 MB decode in the probe
                        stamp = image_stamp(rx.payload)
                        if stamp is not None:
                            arr.frames.append((stamp, rx.wall_ns))
                        continue
                    m = decoder.decode(rx.key, rx.payload, cls)
                    if m is None:
                        continue
                    if name == "features":
                        arr.features.append((m.stamp_ns, rx.wall_ns, bool(m.predicted)))
                    elif name == "twists":
                        arr.twists.append((m.stamp_ns, m.source_stamp_ns, rx.wall_ns))
                    elif name == "statuses":
                        arr.statuses.append((m.stamp_ns, m.stage))
                    else:
                        arr.states.append((m.stamp_ns, rx.wall_ns))
            if not ready and arr.frames and arr.states:
                ready = True
                print("ready", flush=True)
            stop.wait(0.005)
        arr.dropped = {name: box.dropped for name, (box, _) in boxes.items()}
    Path(out).write_text(json.dumps(arr.to_json()))
    return 0


class Listener:
    """The listener as a subprocess of the benchmark (its own process and Zenoh session)."""

    def __init__(self, connect: list[str], out: Path, prefix: str = "drs") -> None:
        import subprocess

        self.out = out
        out.parent.mkdir(parents=True, exist_ok=True)
        out.unlink(missing_ok=True)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "drs_scan.latency", "--out", str(out), "--prefix", prefix,
             *[a for ep in connect for a in ("--connect", ep)]],
            stdout=subprocess.PIPE, text=True)

    def wait_ready(self, timeout_s: float, nice: int = 0) -> None:
        """Wait for the listener's ``ready`` line (RuntimeError if it exits or times out), then
        add ``nice`` to the niceness of all its threads (negative: the probe must not measure its
        own wait for a time slice on a loaded machine; needs the privilege, else a warning)."""
        done = threading.Event()
        line: list[str] = []

        def read() -> None:
            assert self.proc.stdout is not None
            line.append(self.proc.stdout.readline())
            done.set()

        threading.Thread(target=read, daemon=True).start()
        if not done.wait(timeout_s) or not line or line[0].strip() != "ready":
            raise RuntimeError(f"latency listener not ready within {timeout_s:.0f} s (exit {self.proc.poll()})")
        if nice:
            from .launch import renice

            renice(self.proc.pid, nice, all_threads=True)

    def finish(self, timeout_s: float = 30.0) -> Arrivals:
        """Stop the listener and read what it received."""
        self.proc.terminate()
        self.proc.wait(timeout=timeout_s)
        return Arrivals.from_json(json.loads(self.out.read_text()))

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m drs_scan.latency", description="latency listener")
    p.add_argument("--connect", action="append", default=[], required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--prefix", default="drs")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    started = time.monotonic()
    rc = listen(args.connect, args.out, args.prefix)
    log.info("listener ran %.0f s", time.monotonic() - started)
    return rc


if __name__ == "__main__":
    sys.exit(main())
