"""robot_io over real Zenoh on loopback with the real MuJoCo twin, and as a process."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from common.bus import BusConfig, QoS, ZenohBus
from common.codec import decode
from common.errors import QueryError
from common.keys import Keys
from common.schemas import EStop, Image, Request, RobotMode
from drs_scan.commands.robot_io import ServoStandIn
from services.robot_io.config import RobotIoConfig
from services.robot_io.service import bootstrap
from tests.conftest import free_port, wait_for

pytestmark = pytest.mark.integration
ROOT = Path(__file__).resolve().parents[2]
WALL_S = 60.0


@pytest.fixture
def live() -> Iterator[tuple[object, ZenohBus, ServoStandIn]]:
    """robot_io (real bootstrap, the MuJoCo twin) on one session, a servo stand-in on another."""
    from services.robot_io.sim import make_twin

    cfg = RobotIoConfig(real_time_factor=0.0)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys()
    twin = make_twin()
    with ZenohBus(BusConfig(listen=[endpoint])) as svc_bus, ZenohBus(BusConfig(connect=[endpoint])) as cli:
        svc = bootstrap(cfg, bus=svc_bus, twin=twin, keys=keys)
        servo = ServoStandIn(cli, keys)
        svc.start()
        try:
            servo.wait_robot_time(int(0.25e9), WALL_S)  # liveliness seen, connected
            yield svc, cli, servo
        finally:
            svc.close()


def test_twists_move_the_tip_and_state_and_both_images_flow(live):
    svc, cli, servo = live
    scene = cli.subscribe(Keys().camera_scene, capacity=4)
    wrist = cli.subscribe(Keys().camera_wrist, capacity=4)
    x0 = np.array(servo.rec.states[-1].tip_pos_m)
    first, last = servo.drive([0.005, 0.0, 0.0], 0.6, 0.02, WALL_S)
    moving = [s for s in servo.rec.states if s.last_cmd_seq >= first + 5]
    assert moving and all(s.mode == RobotMode.SERVO for s in moving[:20])
    assert moving[10].tip_vel_m_s[0] == pytest.approx(0.005, rel=0.05)
    servo.wait_robot_time(servo.rec.states[-1].stamp_ns + int(0.2e9), WALL_S)
    moved = np.array(servo.rec.states[-1].tip_pos_m) - x0
    assert moved[0] == pytest.approx(0.005 * 0.6, abs=0.0006) and abs(moved[1]) < 1e-4
    assert servo.rec.states[-1].mode == RobotMode.IDLE and "watchdog" in servo.rec.states[-1].faults
    img_s, img_w = decode(scene.latest().payload, Image), decode(wrist.latest().payload, Image)
    assert img_s.encoding == "rgb8" and img_s.to_array().ndim == 3 and img_s.to_array().std() > 1.0
    assert img_w.encoding == "mono8" and img_w.to_array().ndim == 2
    assert 0 < img_s.stamp_ns <= servo.rec.states[-1].stamp_ns
    assert len(servo.rec.images["scene"]) >= 20 and len(servo.rec.images["wrist"]) >= 20


def test_estop_stops_the_arm_and_release_does_not_resume(live):
    svc, cli, servo = live
    keys = Keys()
    servo.drive([0.0, 0.008, 0.0], 0.3, 0.02, WALL_S)
    cli.publish(keys.estop, EStop(engage=True, reason="integration test", source="pytest"), QoS.CONTROL)
    state = servo.pump()
    while state is None or not state.estop:
        state = servo.pump() or state
    t_estop = state.stamp_ns
    y_stop = state.tip_pos_m[1]
    servo.drive([0.0, 0.008, 0.0], 0.3, 0.02, WALL_S)  # servo keeps commanding: ignored
    after = [s for s in servo.rec.states if s.stamp_ns > t_estop + int(0.02e9)]
    assert after and all(s.mode == RobotMode.ESTOP for s in after)
    assert max(np.linalg.norm(s.tip_vel_m_s) for s in after) < 1e-4
    assert servo.rec.states[-1].tip_pos_m[1] == pytest.approx(y_stop, abs=2e-4)
    cli.publish(keys.estop, EStop(engage=False, source="pytest"), QoS.CONTROL)
    servo.drive([0.0, 0.008, 0.0], 0.2, 0.02, WALL_S)  # the old stream goes on: still no motion
    assert not servo.rec.states[-1].estop
    assert servo.rec.states[-1].tip_pos_m[1] == pytest.approx(y_stop, abs=2e-4)
    status = cli.query(keys.robot_cmd("status"), Request("status"), timeout_s=10.0)
    assert status.ok and status.data["rejected_twists"]["estop"] > 0
    assert status.data["rejected_twists"]["awaiting_new_sequence"] > 0


def test_queries_answer_over_zenoh(live):
    svc, cli, servo = live
    keys = Keys()
    reply = cli.query(keys.robot_cmd("place"), Request("place", {"x_m": 0.6}), timeout_s=10.0)
    assert not reply.ok and "y_m" in reply.error
    reply = cli.query(keys.robot_cmd("sample"), Request("sample", {"id": "rump_steak"}), timeout_s=30.0)
    assert reply.ok and reply.data["sample_id"] == "rump_steak"
    reply = cli.query(keys.robot_cmd("reset"), Request("reset", {"seed": 3}), timeout_s=30.0)
    assert reply.ok and reply.data["time_ns"] < int(0.05e9)


def test_service_process_starts_answers_and_stops_cleanly_on_sigterm():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, DRS_LOG_LEVEL="INFO")
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.robot_io", "--listen", endpoint, "--set", "backend=kinematic",
         "--set", "safety.require_servo_liveliness=false"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        with ZenohBus(BusConfig(connect=[endpoint])) as cli:
            keys = Keys()
            alive = cli.watch_liveliness(keys.alive("robot_io"))
            wait_for(alive.alive, 30.0, what="robot_io liveliness token")

            def status():
                try:
                    return cli.query(keys.robot_cmd("status"), Request("status"), timeout_s=2.0)
                except QueryError:
                    return None

            reply = wait_for(status, 30.0, what="status reply")
            assert reply.ok and reply.data["backend"] == "kinematic"
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=20) == 0
            wait_for(lambda: not alive.alive(), 10.0, what="token withdrawn")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    out = proc.stdout.read().decode() if proc.stdout else ""
    assert "robot_io stopped" in out
