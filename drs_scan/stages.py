"""Where one frame's trip through the loop costs time: ``drs bench stages``.

One process, one frame pair after another (30 Hz of robot time, no pacing), every stage timed
on its own with ``time.perf_counter`` (wall ms):

- ``render_scene`` / ``render_wrist``: the twin's camera renders (MuJoCo, EGL) of the tip over a
  sample near contact, moving along a line;
- ``encode_frames``: both :class:`~common.schemas.Image` messages encoded (robot_io's side);
- ``publish_scene`` / ``publish_wrist``: put on a real Zenoh session until a second session on
  loopback has received it (robot_io → perception);
- ``decode``: perception's ``handle_frame`` for both frames (decode, checks, slot);
- ``net_<kind>``: each network call as the shipped runtime runs it (``tip`` and ``tip_fine``
  summed per frame when they run more than once), ``prepost``: the pipeline's own work around
  them (resizing, crops, tip decode, light blob), ``filters_publish``: the service's filters,
  contact fusion and publication of the features and height;
- ``servo_tick``: servo's ``spin_once`` on those features (decode, controller step, the twist);
- ``twist_delivery``: encode the twist and put it on Zenoh until the other session has it
  (servo → robot_io).

Perception, servo and the twin share one FakeBus here (the two Zenoh hops are timed apart), so
the figures are each stage's own cost with nothing else running beside it in this process; in
the system the stages run in separate processes on the same 2 cores and wait for each other
(``drs bench latency`` measures that end to end).
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

log = logging.getLogger(__name__)


class _TimedEstimator:
    """An Estimator that records how long each ``scene``/``wrist`` call takes (ms)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.ms = 0.0

    def _timed(self, f: Any, *a: Any, **kw: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return f(*a, **kw)
        finally:
            self.ms += (time.perf_counter() - t0) * 1000.0

    def scene(self, *a: Any, **kw: Any) -> Any:
        return self._timed(self.inner.scene, *a, **kw)

    def wrist(self, *a: Any, **kw: Any) -> Any:
        return self._timed(self.inner.wrist, *a, **kw)


def _hop(tx: Any, inbox: Any, key: str, payload: bytes, qos: Any) -> tuple[float, Any]:
    """Put ``payload`` on ``tx`` and wait until ``inbox`` (another session) has it: (ms, what arrived)."""
    t0 = time.perf_counter()
    tx.publish(key, payload, qos)
    got = inbox.recv(timeout_s=2.0)
    if got is None:
        raise TimeoutError(f"{key}: nothing arrived over Zenoh within 2 s")
    return (time.perf_counter() - t0) * 1000.0, got


def _stats(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms, float)
    return {"p50": round(float(np.percentile(a, 50)), 3), "p95": round(float(np.percentile(a, 95)), 3),
            "mean": round(float(a.mean()), 3)}


def run_stages(frames: int = 150, seed: int = 100, models_dir: str = "models/perception",
               sample: str = "liver_phantom") -> dict[str, Any]:
    """Run ``frames`` frame pairs through every stage; per-stage p50 / p95 / mean (ms)."""
    from common import codec
    from common.bus import BusConfig, FakeBus, QoS, ZenohBus
    from common.keys import Keys
    from common.schemas import Image, RobotMode, RobotState, Stage, Target
    from drs_scan.launch import free_ports
    from drs_scan.perception_runtimes import timed
    from services.perception.config import PerceptionConfig
    from services.perception.pipeline import Pipeline
    from services.perception.runtime import load_networks
    from services.perception.service import bootstrap as perception_bootstrap
    from services.servo.config import ServoConfig
    from services.servo.service import bootstrap as servo_bootstrap

    from .commands.perception import TwinDataGenerator

    keys = Keys()
    pcfg = PerceptionConfig(models_dir=models_dir)
    nets, net_ms = timed(load_networks(pcfg))
    est = _TimedEstimator(Pipeline.with_networks(nets, pcfg))
    bus = FakeBus()
    bus.declare_token(keys.alive("robot_io"))
    perception = perception_bootstrap(pcfg, bus=bus, models=est)  # type: ignore[arg-type]
    servo = servo_bootstrap(ServoConfig(), bus=bus, keys=keys)
    endpoint = f"tcp/127.0.0.1:{next(iter(free_ports().values()))}"
    gen = TwinDataGenerator(seed=seed, spectra=False)
    twin = gen.twin
    x0, y0 = twin.samples[sample].centre_xy_m
    rows: dict[str, list[float]] = {}
    twists = 0
    stage_seen: set[str] = set()
    try:
        with ZenohBus(BusConfig(listen=[endpoint])) as tx, ZenohBus(BusConfig(connect=[endpoint])) as rx:
            inboxes = {k: rx.subscribe(k, capacity=4) for k in (keys.camera_scene, keys.camera_wrist, keys.twist)}
            time.sleep(0.5)  # the two sessions meet (a route must exist before the first put)
            twist_box = bus.subscribe(keys.twist, capacity=64)
            gen._place(x0, y0, 1.0)
            start_px = list(map(float, twin.truth().tip_px))
            bus.publish(keys.target, Target(start_px, [start_px[0] + 40.0, start_px[1]], 5.0, "stages"))
            for i in range(frames + 10):
                stamp = (i + 1) * 33_333_333
                gen._place(x0 - 0.004 + 0.008 * i / (frames + 10), y0, 1.0)
                row: dict[str, float] = {}
                t0 = time.perf_counter()
                scene = twin.cameras["scene"].grab()
                row["render_scene"] = (time.perf_counter() - t0) * 1000.0
                t0 = time.perf_counter()
                wrist = twin.cameras["wrist"].grab()
                wrist = wrist if wrist.ndim == 2 else wrist[..., 0]
                row["render_wrist"] = (time.perf_counter() - t0) * 1000.0
                t0 = time.perf_counter()
                s_pay = codec.encode(Image.from_array(scene, stamp_ns=stamp, seq=i, camera="scene"))
                w_pay = codec.encode(Image.from_array(wrist, stamp_ns=stamp, seq=i, camera="wrist"))
                row["encode_frames"] = (time.perf_counter() - t0) * 1000.0
                row["publish_scene"], s_rx = _hop(tx, inboxes[keys.camera_scene], keys.camera_scene, s_pay, QoS.IMAGE)
                row["publish_wrist"], w_rx = _hop(tx, inboxes[keys.camera_wrist], keys.camera_wrist, w_pay, QoS.IMAGE)
                bus.publish(keys.robot_state, RobotState(stamp, i, [0.0] * 7, [0.0] * 7, [x0, y0, 0.07],
                                                         [0.0, 1.0, 0.0, 0.0], [0.0] * 3, [0.0] * 3, RobotMode.SERVO))
                t0 = time.perf_counter()
                perception.handle_frame("scene", s_rx)
                perception.handle_frame("wrist", w_rx)
                row["decode"] = (time.perf_counter() - t0) * 1000.0
                for calls in net_ms.values():
                    calls.clear()
                est.ms = 0.0
                t0 = time.perf_counter()
                perception.infer_once()
                infer = (time.perf_counter() - t0) * 1000.0
                nets_total = 0.0
                for kind, calls in net_ms.items():
                    row[f"net_{kind}"] = float(sum(calls))
                    nets_total += float(sum(calls))
                row["prepost"] = est.ms - nets_total
                row["filters_publish"] = infer - est.ms
                t0 = time.perf_counter()
                servo.spin_once()
                row["servo_tick"] = (time.perf_counter() - t0) * 1000.0
                stage_seen.add(servo.controller.stage)
                got = twist_box.drain()
                if got:
                    twists += 1
                    row["twist_delivery"] = _hop(tx, inboxes[keys.twist], keys.twist, got[-1].payload, QoS.CONTROL)[0]
                row["total"] = sum(row.values())
                if i >= 10:
                    for stage, ms in row.items():
                        rows.setdefault(stage, []).append(ms)
    finally:
        gen.close()
        servo.close()
    return {"frames": frames, "seed": seed, "sample": sample, "runtime": nets.runtime, "twists": twists,
            "servo_stages": sorted(stage_seen), "active": bool(stage_seen & {Stage.APPROACH, Stage.SCAN}),
            "stages_ms": {k: _stats(v) for k, v in rows.items()}}
