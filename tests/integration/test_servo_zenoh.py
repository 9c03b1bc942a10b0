"""servo over real Zenoh on loopback: the fake plant (as robot_io + perception) in one session,
the servo service in another, and the user's tools: ``drs line --wait`` in-process and the
``zenoh`` command-line client with the ``drs`` codec as subprocesses. Each test uses its own key
prefix and explicit endpoints with multicast scouting off."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from common.bus import BusConfig, ZenohBus
from common.keys import Keys
from common.rate import WallRate
from common.schemas import Stage
from services.servo.config import ServoConfig
from services.servo.jacobian.analytic import AnalyticJacobian
from services.servo.plant import FakePlant, PlantConfig, PlantNode
from services.servo.service import bootstrap
from tests.conftest import free_port, wait_for

pytestmark = pytest.mark.integration
ZENOH = shutil.which("zenoh") or str(Path(sys.executable).parent / "zenoh")


class System:
    """Plant node (paced at real time) and servo service, each on its own Zenoh session."""

    def __init__(self) -> None:
        port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.keys = Keys(f"drstest{port}")
        self.plant = FakePlant(PlantConfig(seed=1, start_pos_m=[0.6, 0.0, 0.108]))
        self.plant_bus = ZenohBus(BusConfig(listen=[self.endpoint]))
        self.servo_bus = ZenohBus(BusConfig(connect=[self.endpoint]))
        self.node = PlantNode(self.plant, self.plant_bus, self.keys)
        cam = self.plant.camera
        est = AnalyticJacobian(cam, float(cam.depth_m(np.array([[0.6, 0.0, 0.1]]))[0]))
        self.svc = bootstrap(ServoConfig(), bus=self.servo_bus, estimator=est, keys=self.keys)
        self.stop = threading.Event()
        self.threads = [threading.Thread(target=self._plant_loop, daemon=True),
                        threading.Thread(target=self.svc.run, args=(self.stop,), daemon=True)]
        for t in self.threads:
            t.start()

    def _plant_loop(self) -> None:
        rate = WallRate(1.0 / self.plant.cfg.step_s)
        while not self.stop.is_set():
            self.node.advance(self.plant.cfg.step_s)
            rate.sleep()

    def line_px(self, a: list[float], b: list[float]) -> tuple[list[float], list[float]]:
        cam = self.plant.camera
        return ([round(float(x), 1) for x in cam.project(np.array(a))],
                [round(float(x), 1) for x in cam.project(np.array(b))])

    def close(self) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(timeout=5)
        self.svc.close()
        self.servo_bus.close()
        self.plant_bus.close()


@pytest.fixture
def system():
    s = System()
    try:
        wait_for(lambda: s.svc.controller.robot is not None and s.svc.controller.robot_alive, 10,
                 what="servo sees robot state and robot_io's token")
        yield s
    finally:
        s.close()


@pytest.mark.timeout(120)
def test_drs_line_wait_scans_to_done(system: System, capsys, monkeypatch) -> None:
    from drs_scan.cli import main

    start, end = system.line_px([0.6, 0.0, 0.1], [0.608, 0.0, 0.1])
    argv = ["--connect", system.endpoint, "line", *map(str, start + end), "--speed-mm-s", "5",
            "--id", "int-1", "--wait", "--timeout-s", "40"]
    monkeypatch.setenv("DRS_KEY_PREFIX", system.keys.prefix)
    rc = main(argv)
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines() if x.startswith("{")]
    assert rc == 0, lines
    assert lines[-1]["outcome"] == Stage.DONE and lines[-1]["line_id"] == "int-1"
    assert system.node.twists_received > 30


@pytest.mark.timeout(120)
@pytest.mark.skipif(not Path(ZENOH).exists(), reason="zenoh-cli not installed")
def test_zenoh_cli_put_and_subscribe_with_the_drs_codec(system: System) -> None:
    cfg = ["--connect", system.endpoint, "--cfg", "scouting/multicast/enabled:false"]
    sub = subprocess.Popen([ZENOH, *cfg, "subscribe", "--decoder", "drs", "-k", f"{system.keys.prefix}/servo/status"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = sub.stdout.readline()  # the subscriber is up once a status arrives (>= 10 Hz)
        assert json.loads(first)["_schema"] == "drs.ServoStatus"
        start, end = system.line_px([0.6, 0.0, 0.1], [0.606, 0.0, 0.1])
        value = json.dumps({"start": start, "end": end, "speed_mm_s": 5, "id": "cli-1"})
        put = subprocess.run([ZENOH, *cfg, "put", "--encoder", "drs", "-k", system.keys.target, "-v", value],
                             capture_output=True, text=True, timeout=60)
        assert put.returncode == 0, put.stderr
        stages = set()
        for _ in range(2000):
            d = json.loads(sub.stdout.readline())
            if d["line_id"] == "cli-1":
                stages.add(d["stage"])
            if d["stage"] == Stage.DONE and d["line_id"] == "cli-1":
                break
        assert {Stage.APPROACH, Stage.SCAN, Stage.DONE} <= stages
    finally:
        sub.terminate()
        sub.wait(timeout=10)


@pytest.mark.timeout(120)
def test_service_process_starts_declares_its_token_and_stops_on_sigterm(tmp_path) -> None:
    import signal

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    prefix = f"drstest{port}"
    with ZenohBus(BusConfig(listen=[endpoint])) as bus:
        watch = bus.watch_liveliness(Keys(prefix).alive("servo"))
        env = {**__import__("os").environ, "DRS_KEY_PREFIX": prefix}
        proc = subprocess.Popen([sys.executable, "-m", "services.servo", "--connect", endpoint],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        try:
            wait_for(watch.alive, 60, what="servo's liveliness token")
            proc.send_signal(signal.SIGTERM)
            out, _ = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == 0, out
        assert "servo stopped" in out
        wait_for(lambda: not watch.alive(), 10, what="token withdrawn")


@pytest.mark.timeout(60)
def test_drs_estop_publishes_engage_and_release(capsys, monkeypatch) -> None:
    from common import codec
    from common.schemas import EStop
    from drs_scan.cli import main

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    keys = Keys(f"drstest{port}")
    monkeypatch.setenv("DRS_KEY_PREFIX", keys.prefix)
    with ZenohBus(BusConfig(listen=[endpoint])) as bus:
        box = bus.subscribe(keys.estop, capacity=64)
        token = bus.declare_token(keys.alive("robot_io"))  # the CLI waits to see robot_io
        assert main(["--connect", endpoint, "estop", "--reason", "drill"]) == 0
        got = codec.decode(wait_for(lambda: box.recv(timeout_s=0.1), 10, what="estop").payload, EStop)
        assert got.engage and got.reason == "drill" and got.source == "drs-cli"
        box.drain()
        assert main(["--connect", endpoint, "estop", "--release"]) == 0
        got = codec.decode(wait_for(lambda: box.recv(timeout_s=0.1), 10, what="release").payload, EStop)
        assert got.engage is False
        token.undeclare()
    out = [json.loads(x) for x in capsys.readouterr().out.splitlines() if x.startswith("{")]
    assert [o["estop"] for o in out] == ["engaged", "released"] and out[0]["robot_io_seen"] is True


def _region_px(system: System, half_x_m: float, half_y_m: float) -> list[list[float]]:
    cam = system.plant.camera
    corners = [[0.6 - half_x_m, -half_y_m], [0.6 + half_x_m, -half_y_m], [0.6 + half_x_m, half_y_m],
               [0.6 - half_x_m, half_y_m]]
    return [[round(float(x), 1) for x in cam.project(np.array([x, y, 0.1]))] for x, y in corners]


@pytest.mark.timeout(120)
def test_drs_area_wait_rasters_a_region_to_done_and_refuses_a_bow_tie(system: System, capsys, monkeypatch) -> None:
    from drs_scan.cli import main

    monkeypatch.setenv("DRS_KEY_PREFIX", system.keys.prefix)
    poly = _region_px(system, 0.003, 0.002)
    argv = ["--connect", system.endpoint, "area", *(f"{u},{v}" for u, v in poly), "--spacing-mm", "2",
            "--speed-mm-s", "5", "--id", "area-1", "--wait", "--timeout-s", "60"]
    rc = main(argv)
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines() if x.startswith("{")]
    assert rc == 0, lines
    plan = next(x for x in lines if "plan" in x)
    assert plan["rows"] >= 3 and plan["passes"] == 1 and plan["spacing_mm"] <= 2.0
    assert lines[-1]["outcome"] == Stage.DONE and lines[-1]["rows"] == plan["rows"]
    assert lines[-1]["area_done"] == pytest.approx(1.0)
    bow_tie = [poly[0], poly[2], poly[1], poly[3]]
    rc = main(["--connect", system.endpoint, "area", *(f"{u},{v}" for u, v in bow_tie), "--id", "area-2",
               "--no-check", "--wait", "--timeout-s", "20"])
    out = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert rc == 1 and out["outcome"] == "rejected" and out["refusal"] == "self_crossing", out


@pytest.mark.timeout(120)
@pytest.mark.skipif(not Path(ZENOH).exists(), reason="zenoh-cli not installed")
def test_zenoh_cli_put_of_a_polygon_starts_an_area_scan(system: System) -> None:
    cfg = ["--connect", system.endpoint, "--cfg", "scouting/multicast/enabled:false"]
    sub = subprocess.Popen([ZENOH, *cfg, "subscribe", "--decoder", "drs", "-k", f"{system.keys.prefix}/servo/status"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert json.loads(sub.stdout.readline())["_schema"] == "drs.ServoStatus"
        value = json.dumps({"polygon": _region_px(system, 0.002, 0.0015), "spacing_mm": 2, "id": "cli-area"})
        put = subprocess.run([ZENOH, *cfg, "put", "--encoder", "drs", "-k", system.keys.target, "-v", value],
                             capture_output=True, text=True, timeout=60)
        assert put.returncode == 0, put.stderr
        for _ in range(3000):
            d = json.loads(sub.stdout.readline())
            if d["line_id"] == "cli-area" and d["stage"] in (Stage.SCAN, Stage.DONE):
                assert d["rows"] >= 2 and d["passes"] == 1 and d["plan_seq"] >= 0
                break
        else:
            pytest.fail("no status of the area's scan")
    finally:
        sub.terminate()
        sub.wait(timeout=10)
