"""robot_io's service on the FRI backend (stand-in bridge, kinematic robot, FakeBus): a latched
FRI fault is on drs/robot/state at once, holds the arm, refuses twists and needs ``clear``."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from common.bus import FakeBus, FakeHub
from common.schemas import ArmFault, Reply, Request, RobotMode
from services.robot_io.backends import BackendUnavailableError, KinematicConfig, make_backend
from services.robot_io.config import RobotIoConfig
from services.robot_io.iiwa import IiwaConfig
from services.robot_io.service import bootstrap
from services.robot_io.sim.fri_standin import EConnectionQuality, FriTwin

from .conftest import Rig
from .fakes import FakeTwin


def make_fri_rig() -> Rig:
    cfg = RobotIoConfig(backend="iiwa-twin")
    cfg.safety.require_servo_liveliness = False
    hub = FakeHub()
    bus, peer = FakeBus(hub), FakeBus(hub)
    arm = FriTwin(FakeTwin(KinematicConfig(control_period_s=0.005)), IiwaConfig())
    svc = bootstrap(cfg, bus=bus, twin=arm)
    states = peer.subscribe(svc.keys.robot_state, capacity=1_000_000)
    return Rig(svc, bus, peer, arm, states)  # type: ignore[arg-type]


def clear(rig: Rig) -> Reply:
    inbox = rig.svc._queries["clear"]
    answers: list[bytes] = []
    from common.bus import IncomingQuery
    from common.codec import decode, encode

    inbox.put(IncomingQuery(rig.keys.robot_cmd("clear"), encode(Request("clear", {})), answers.append))
    rig.step(1)
    return decode(answers[0], Reply)


def test_a_quality_drop_is_published_at_once_and_nothing_moves_until_clear():
    rig = make_fri_rig()
    ctl = rig.twin.controller  # type: ignore[attr-defined]
    rig.stream([0.01, 0.0, 0.0], 0.3)
    assert rig.state.mode == RobotMode.SERVO and rig.state.faults == []
    n = len(rig.log)
    ctl.schedule(quality=EConnectionQuality.POOR)
    rig.stream([0.01, 0.0, 0.0], 0.02)  # 4 cycles
    faulted = [s for s in rig.log[n:] if ArmFault.QUALITY in s.faults]
    assert faulted and faulted[0].mode == RobotMode.ARM_FAULT
    # published in the cycle after the one that latched it, not at the next 200 Hz slot
    assert faulted[0].stamp_ns - rig.log[n].stamp_ns <= 2 * 5_000_000
    tip = rig.tip().copy()
    ctl.schedule(quality=EConnectionQuality.EXCELLENT)
    rig.stream([0.01, 0.0, 0.0], 0.3)  # the cause is gone, servo keeps sending: still held
    np.testing.assert_allclose(rig.tip(), tip, atol=1e-7)
    assert rig.state.mode == RobotMode.ARM_FAULT and rig.svc.safety.rejected["arm_fault"] > 0
    reply = clear(rig)
    assert reply.ok and reply.data["arm_faults_cleared"] == [ArmFault.QUALITY]
    rig.stream([0.01, 0.0, 0.0], 0.05)  # a stream that kept going through the stop: not a new sequence
    np.testing.assert_allclose(rig.tip(), tip, atol=1e-7)
    rig.seq = 0  # a new command sequence
    rig.stream([0.01, 0.0, 0.0], 0.3)
    assert rig.tip()[0] - tip[0] > 0.001 and rig.state.mode == RobotMode.SERVO


def test_clear_is_refused_while_the_session_is_not_commanding():
    from services.robot_io.sim.fri_standin import ESessionState

    rig = make_fri_rig()
    ctl = rig.twin.controller  # type: ignore[attr-defined]
    rig.step(5)
    ctl.schedule(session=ESessionState.MONITORING_READY)
    rig.step(3)
    assert rig.state.faults == [ArmFault.SESSION]
    reply = clear(rig)
    assert not reply.ok and "session MONITORING_READY" in reply.error
    status = rig.svc._cmd_status({})
    assert status["mode"] == RobotMode.ARM_FAULT and status["arm_fault"].startswith(ArmFault.SESSION)


def test_iiwa_twin_backend_from_config_is_the_fri_backend_on_the_twin():
    arm, is_twin = make_backend(RobotIoConfig(backend="iiwa-twin", sim={"render_threads": False}))
    try:
        assert isinstance(arm, FriTwin) and is_twin and arm.faults() == []
        assert arm.fri.cfg.probe_length_m == pytest.approx(arm.twin.probe_length_m)  # the twin's tool
        np.testing.assert_allclose(arm.tip_pose()[0], arm.twin.tip_pose()[0], atol=1e-6)
    finally:
        arm.close()


@pytest.mark.parametrize("backend", ["sim", "iiwa-twin"])
def test_twin_backends_without_mujoco_name_the_extra(monkeypatch, backend):
    monkeypatch.setitem(sys.modules, "mujoco", None)
    keep = ("services.robot_io.sim.config", "services.robot_io.sim.fri_standin")  # MuJoCo-free
    for name in [m for m in sys.modules if m.startswith("services.robot_io.sim.") and m not in keep]:
        monkeypatch.delitem(sys.modules, name)  # the twin's modules import again, without MuJoCo
    with pytest.raises(BackendUnavailableError, match=r"drs-scan\[sim\]"):
        make_backend(RobotIoConfig(backend=backend))
