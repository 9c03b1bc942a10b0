"""perception over real Zenoh on loopback: the service in-process with a fake estimator, and
``python -m services.perception`` as a process with (random-weight) checkpoints."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common import codec
from common.bus import BusConfig, QoS, ZenohBus
from common.keys import Keys
from common.schemas import Features, Height, Image
from services.perception import checkpoint
from services.perception.config import ModelSpecs, PerceptionConfig
from services.perception.service import bootstrap
from tests.conftest import free_port, wait_for
from tests.unit.perception.test_service import FakeEstimator, scene_payload, wrist_payload

pytestmark = pytest.mark.integration
KEYS = Keys()
MS = 1_000_000
ROOT = Path(__file__).resolve().parents[2]


def wait_for_once(cond, timeout_s: float = 0.2) -> bool:
    """``cond`` polled for a short while (no failure): a building block for retrying actions."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return False


def _publish_frames_until(bus, inbox, cls, pred, what: str, start_k: int = 1):
    """Publish scene and wrist frames 33 ms apart until a matching ``cls`` output arrives."""
    state = {"k": start_k}

    def step():
        k = state["k"]
        state["k"] += 1
        bus.publish(KEYS.camera_scene, scene_payload(k * 33 * MS, 300, 200), QoS.IMAGE)
        bus.publish(KEYS.camera_wrist, wrist_payload(k * 33 * MS, 80), QoS.IMAGE)
        got = inbox.recv(timeout_s=0.1)
        while got is not None:
            msg = codec.decode(got.payload, cls)
            if pred(msg):
                return msg
            got = inbox.try_recv()
        return None

    return wait_for(step, 20, what=what)


def test_service_over_zenoh_with_fake_estimator(zenoh_pair) -> None:
    a, b, _ = zenoh_pair
    watch = b.watch_liveliness(KEYS.alive("perception"))
    feats = b.subscribe(KEYS.features, capacity=256)
    heights = b.subscribe(KEYS.height, capacity=256)
    with bootstrap(PerceptionConfig(), bus=a, models=FakeEstimator()) as svc:
        wait_for(watch.alive, 10, what="perception liveliness")
        f = _publish_frames_until(b, feats, Features, lambda m: m.tip_valid and m.light_valid, "valid features")
        assert f.tip_px == pytest.approx([300.0, 200.0], abs=1.0)
        assert f.stamp_ns % (33 * MS) == 0  # the stamp of a source frame
        h = _publish_frames_until(b, heights, Height, lambda m: m.valid, "valid height", start_k=1000)
        assert h.height_mm == pytest.approx(3.0, abs=0.2)
        def garbage_counted() -> bool:
            b.publish(KEYS.camera_scene, b"\x01garbage", QoS.IMAGE)  # express, may be dropped: resend
            return wait_for_once(lambda: svc.stats()["rejected"] >= 1)

        wait_for(garbage_counted, 10, what="garbage counted")


@pytest.fixture
def random_models(tmp_path: Path) -> Path:
    """Random-weight checkpoints exported to ONNX, as ``drs perception export`` ships them."""
    from services.perception.export import export_all

    specs = ModelSpecs()
    for kind, spec in [("tip", specs.tip), ("tip_fine", specs.tip), ("light", specs.light),
                       ("height", specs.height)]:
        checkpoint.save(tmp_path / f"{kind}.pt", kind, spec, checkpoint.build(kind, spec))
    export_all(tmp_path)
    return tmp_path


@pytest.mark.timeout(600)  # the fixture exports four networks
def test_service_process_starts_publishes_and_stops_cleanly(random_models: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, DRS_LOG_LEVEL="WARNING")
    proc = subprocess.Popen([sys.executable, "-m", "services.perception", "--listen", endpoint,
                             "--set", f"models_dir={random_models}"], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        with ZenohBus(BusConfig(connect=[endpoint])) as bus:
            watch = bus.watch_liveliness(KEYS.alive("perception"))
            wait_for(watch.alive, 30, what="perception process liveliness")
            heights = bus.subscribe(KEYS.height, capacity=64)
            rgb = np.full((480, 640, 3), 90, np.uint8)

            def one(k=[0]):  # noqa: B006 - a counter across calls
                k[0] += 1
                bus.publish(KEYS.camera_scene, Image.from_array(rgb, stamp_ns=k[0] * 33 * MS, seq=k[0],
                                                                camera="scene"), QoS.IMAGE)
                bus.publish(KEYS.camera_wrist, Image.from_array(rgb[:120, :160, 0], stamp_ns=k[0] * 33 * MS,
                                                                seq=k[0], camera="wrist"), QoS.IMAGE)
                got = heights.recv(timeout_s=0.2)
                return codec.decode(got.payload, Height) if got else None

            h = wait_for(one, 30, what="a height from the process")
            assert h.stamp_ns % (33 * MS) == 0
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
