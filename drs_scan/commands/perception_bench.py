"""``drs bench perception --json FILE``: the perception service's per-frame cost, runtime by runtime.

Frames: rendered by the twin in this process with a fixed seed (``--seed``; the test split's
protocol of ``drs dataset generate`` on the held-out sample: random tip poses 4 mm pressed in
to 50 mm above it, wrist frames in vertical sweeps), or read from ``--data DIR``'s test split
when given; never synthetic. The JSON says which (``frames_from``).

Each runtime of ``--runtimes`` (:mod:`drs_scan.perception_runtimes`) gets its own service
(``bootstrap`` on a FakeBus) and the same frames, stamps 33.3 ms apart; the measured work per
frame pair is what the service does for it: decode both images, the networks, the filters,
publishing (``handle_frame`` × 2 + ``infer_once``). The runtimes take turns in blocks of
``--block`` frame pairs, the order rotated every round, so a noisy spell of the shared machine
falls on all of them; the first pair of each block (the one after a switch of runtime) is not
counted. Reported per runtime: p50 / p95 / max latency, fps (pairs per second of measured
work), the wall time of each network call, the detections, load (and compile) time. The
headline ``cpu_*`` figures are ``--runtime``'s (the service's: onnxruntime), beside
``torchscript_latency_ms_p95`` from the same run; then a threaded 30 Hz run of that runtime.
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from ._bench_registry import add_bench, emit_json

log = logging.getLogger(__name__)

BENCH_SEED = 100
"""Seed of the rendered benchmark frames (never used to tune anything)."""


def register(sub: argparse._SubParsersAction) -> None:
    """Register ``drs bench perception``."""
    from drs_scan.perception_runtimes import CANDIDATES

    b = add_bench(sub, "perception", "perception latency and rate per inference runtime (all networks + filters)",
                  cmd_bench)
    b.add_argument("--models", default="models/perception")
    b.add_argument("--data", default=None, help="read the frames from this data set's test split (default: render)")
    b.add_argument("--seed", type=int, default=BENCH_SEED, help="seed of the rendered frames")
    b.add_argument("--frames", type=int, default=200, help="measured frame pairs per runtime")
    b.add_argument("--distinct-frames", type=int, default=60, help="frames rendered (cycled through)")
    b.add_argument("--runtimes", nargs="+", default=["onnxruntime", "torchscript"], choices=CANDIDATES)
    b.add_argument("--runtime", default="onnxruntime", choices=CANDIDATES, help="the headline runtime (cpu_*)")
    b.add_argument("--block", type=int, default=20, help="frame pairs per turn of one runtime")
    b.add_argument("--threaded-s", type=float, default=5.0, help="seconds of the threaded 30 Hz run (0: none)")
    b.add_argument("--threads", type=int, default=1, help="intra-op threads of every runtime (the service's: 1)")
    b.add_argument("--interop-threads", type=int, default=1)
    b.add_argument("--aoti-cache", default="runs/aoti", help="AOTInductor packages (compiled once per checkpoint)")


def bench_frames(args: argparse.Namespace) -> tuple[list[np.ndarray], list[np.ndarray], str]:
    """Scene and wrist frames: ``--data``'s test split, or rendered by the twin with ``--seed``."""
    from services.perception.dataset import load_scene, load_wrist

    n = args.distinct_frames
    if args.data:
        scene, wrist = load_scene(args.data, "test"), load_wrist(args.data, "test")
        k = min(n, len(scene))
        return ([scene.image(i) for i in range(k)], [wrist.images[i % len(wrist)] for i in range(k)],
                f"data set {args.data}, test split: {k} scene + {min(k, len(wrist))} wrist frames")
    from .perception import TEST_SAMPLES, TwinDataGenerator

    t0 = time.monotonic()
    gen = TwinDataGenerator(seed=args.seed, spectra=False)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            gen.scene_split(tmp, "test", TEST_SAMPLES, n)
            gen.wrist_split(tmp, "test", TEST_SAMPLES, n)
            scene, wrist = load_scene(tmp, "test"), load_wrist(tmp, "test")
            scenes = [scene.image(i) for i in range(len(scene))]
            wrists = [wrist.images[i] for i in range(len(wrist))]
    finally:
        gen.close()
    return scenes, wrists, (f"rendered by the twin, seed {args.seed}: {len(scenes)} scene + {len(wrists)} wrist "
                            f"frames of {', '.join(TEST_SAMPLES)} (test-split protocol, {time.monotonic() - t0:.0f} s)")


def _pct(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms, float)
    if a.size == 0:
        return {"calls": 0}
    return {"calls": int(a.size), "p50": round(float(np.percentile(a, 50)), 3),
            "p95": round(float(np.percentile(a, 95)), 3), "mean": round(float(a.mean()), 3)}


class _Runner:
    """One runtime's service fed frame pair after frame pair."""

    def __init__(self, name: str, args: argparse.Namespace, scenes: list[np.ndarray], wrists: list[np.ndarray]):
        from common.bus import FakeBus
        from common.codec import encode
        from common.keys import Keys
        from common.schemas import Image
        from drs_scan.perception_runtimes import build, timed
        from services.perception.config import PerceptionConfig
        from services.perception.pipeline import Pipeline
        from services.perception.service import bootstrap

        self.name = name
        self.cfg = PerceptionConfig(models_dir=args.models, num_threads=args.threads,
                                    num_interop_threads=args.interop_threads)
        nets, self.info = build(name, self.cfg, aoti_cache=Path(args.aoti_cache))
        self.nets, self.net_ms = timed(nets)
        self.pipe = Pipeline.with_networks(self.nets, self.cfg)
        self.svc = bootstrap(self.cfg, bus=FakeBus(), models=self.pipe)
        self.keys = Keys()
        self._encode, self._image = encode, Image
        self.scenes, self.wrists = scenes, wrists
        self.i = 0
        self.lat_ms: list[float] = []

    def step(self, record: bool) -> None:
        from common.bus import Received

        i = self.i
        stamp = (i + 1) * 33_333_333
        s = self._encode(self._image.from_array(self.scenes[i % len(self.scenes)], stamp_ns=stamp, seq=i,
                                                camera="scene"))
        w = self._encode(self._image.from_array(self.wrists[i % len(self.wrists)], stamp_ns=stamp, seq=i,
                                                camera="wrist"))
        t0 = time.perf_counter()
        self.svc.handle_frame("scene", Received(self.keys.camera_scene, s))
        self.svc.handle_frame("wrist", Received(self.keys.camera_wrist, w))
        self.svc.infer_once()
        dt = (time.perf_counter() - t0) * 1000.0
        self.i += 1
        if record:
            self.lat_ms.append(dt)

    def clear_network_times(self) -> None:
        for v in self.net_ms.values():
            v.clear()

    def result(self) -> dict[str, Any]:
        lat = np.asarray(self.lat_ms)
        st = self.svc.stats()
        return {
            "latency_ms_p50": round(float(np.percentile(lat, 50)), 3),
            "latency_ms_p95": round(float(np.percentile(lat, 95)), 3),
            "latency_ms_max": round(float(lat.max()), 3),
            "fps": round(float(len(lat) / (lat.sum() / 1000.0)), 2),
            "frames": int(lat.size),
            "network_ms": {k: _pct(v) for k, v in self.net_ms.items()},
            "tip_detections": st.get("tip_detections", 0),
            "light_detections": st.get("light_detections", 0),
            "runtime_name": self.nets.runtime,
            **self.info,
        }


def run_interleaved(runners: list[_Runner], frames: int, block: int, warmup: int = 10) -> None:
    """Warm every runner up, then give them turns of ``block`` pairs (order rotated each round)
    until each has ``frames`` measured pairs; the first pair of each turn is not counted."""
    for r in runners:
        for _ in range(warmup):
            r.step(record=False)
        r.clear_network_times()
    block = max(2, block)
    rounds = int(np.ceil(frames / (block - 1)))
    for k in range(rounds):
        order = runners[k % len(runners):] + runners[: k % len(runners)]
        for r in order:
            for j in range(block):
                if len(r.lat_ms) < frames:
                    r.step(record=j > 0)


def _bench_threaded(
    cfg: Any, pipe: Any, scenes: list[np.ndarray], wrists: list[np.ndarray], seconds: float
) -> dict[str, Any]:
    """The threaded service fed at 30 Hz (wall-paced, stamps 33.3 ms apart): share of frames the
    networks processed (the rest were published as predictions)."""
    from common.bus import FakeBus
    from common.keys import Keys
    from common.rate import WallRate
    from common.schemas import Image
    from services.perception.service import bootstrap

    if seconds <= 0:
        return {}
    keys = Keys()
    bus = FakeBus()
    outputs = bus.subscribe(keys.features, capacity=100000)
    svc = bootstrap(cfg, bus=bus, models=pipe)
    n = int(seconds * 30)
    with svc:
        rate = WallRate(30.0)
        for i in range(n):
            stamp = (i + 1) * 33_333_333
            bus.publish(
                keys.camera_scene, Image.from_array(scenes[i % len(scenes)], stamp_ns=stamp, seq=i, camera="scene")
            )
            bus.publish(
                keys.camera_wrist, Image.from_array(wrists[i % len(wrists)], stamp_ns=stamp, seq=i, camera="wrist")
            )
            rate.sleep()
        deadline = time.monotonic() + 2.0
        while (svc.scene_slot.ready() or svc.wrist_slot.ready()) and time.monotonic() < deadline:
            rate.sleep()
    st = svc.stats()
    measured, predicted = st.get("features_measured", 0), st.get("features_predicted", 0)
    return {
        "threaded_input_hz": 30.0,
        "threaded_frames": n,
        "threaded_outputs": len(outputs.drain()),
        "threaded_measured": measured,
        "threaded_predicted": predicted,
        "threaded_measured_fraction": measured / max(1, n),
    }


def cmd_bench(args: argparse.Namespace) -> int:
    """``drs bench perception``: latency per runtime side by side, the headline runtime's threaded run."""
    from .perception import _command_line

    if args.runtime not in args.runtimes:
        args.runtimes = [args.runtime, *args.runtimes]
    scenes, wrists, source = bench_frames(args)
    runners = [_Runner(name, args, scenes, wrists) for name in args.runtimes]
    t0 = time.monotonic()
    run_interleaved(runners, max(args.frames, 10), args.block)
    results = {r.name: r.result() for r in runners}
    head = results[args.runtime]
    out: dict[str, Any] = {
        "bench": "perception",
        "command": _command_line(args, "bench", "perception"),
        "frames_from": source,
        "runtime": args.runtime,
        "threads": args.threads,
        "interop_threads": args.interop_threads,
        "interleaved_s": round(time.monotonic() - t0, 1),
        "cpu_latency_ms_p50": head["latency_ms_p50"],
        "cpu_latency_ms_p95": head["latency_ms_p95"],
        "cpu_fps": head["fps"],
        "runtimes": results,
    }
    if "torchscript" in results:
        ts = results["torchscript"]
        out.update({
            "torchscript_latency_ms_p50": ts["latency_ms_p50"],
            "torchscript_latency_ms_p95": ts["latency_ms_p95"],
            "torchscript_fps": ts["fps"],
            "speedup_vs_torchscript": {
                name: {"p50": round(ts["latency_ms_p50"] / r["latency_ms_p50"], 2),
                       "p95": round(ts["latency_ms_p95"] / r["latency_ms_p95"], 2)}
                for name, r in results.items()},
        })
    head_runner = runners[args.runtimes.index(args.runtime)]
    threaded = _bench_threaded(head_runner.cfg, head_runner.pipe, scenes, wrists, args.threaded_s)
    out.update({f"cpu_{k}": v for k, v in threaded.items()})
    emit_json(out, args.json)
    return 0
