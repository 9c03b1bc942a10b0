"""The FRI backend (IiwaFriArm) against the stand-in of the FRI client API
(services.robot_io.sim.fri_standin) whose robot here is the kinematic arm: the overlay integrates
the commanded joint velocity, and the guard stops commanding in the cycle a session, quality,
safety, timing or connection problem is seen, and holds until an explicit reset."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from common.errors import ConfigError, SafetyError
from common.schemas import ArmFault
from services.robot_io import kinematics as kin
from services.robot_io.backends import BackendUnavailableError, KinematicArm, KinematicConfig
from services.robot_io.iiwa import IiwaConfig, IiwaFriArm, import_bridge
from services.robot_io.sim.fri_standin import (
    EConnectionQuality,
    ESafetyState,
    ESessionState,
    StandInController,
    make_bridge,
)

PERIOD_S = 0.005


def make(cfg: IiwaConfig | None = None, sample_time_s: float = PERIOD_S) -> tuple[IiwaFriArm, StandInController]:
    robot = KinematicArm(KinematicConfig(control_period_s=PERIOD_S))
    ctl = StandInController(robot, sample_time_s)
    return IiwaFriArm(cfg or IiwaConfig(), bridge=make_bridge(ctl)), ctl


def start(arm: IiwaFriArm) -> None:
    """Step through the Sunrise app's start sequence (MONITORING_READY .. COMMANDING_ACTIVE)."""
    for _ in range(3):
        arm.step()
    assert arm.faults() == []


def x_velocity(arm: IiwaFriArm, v_m_s: float = 0.01) -> np.ndarray:
    return np.linalg.pinv(arm.tip_jacobian()) @ np.array([v_m_s, 0, 0, 0, 0, 0])


def test_missing_bridge_gives_a_clear_error(monkeypatch):
    for name in ("pyfri", "pyFRI", "pyFRIClient"):
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(BackendUnavailableError, match="lbr-stack/pyfri") as err:
        import_bridge()
    assert "pyFRIClient" in str(err.value)


def test_bridge_module_names_are_configuration(monkeypatch):
    import types

    mod = types.ModuleType("my_fri_build")
    monkeypatch.setitem(sys.modules, "my_fri_build", mod)
    monkeypatch.setitem(sys.modules, "pyfri", None)
    assert import_bridge(["pyfri", "my_fri_build"]) is mod


def test_send_period_outside_5_to_10_ms_is_refused():
    with pytest.raises(ConfigError, match="send_period_ms"):
        IiwaConfig(send_period_ms=2.0).validate()
    IiwaConfig(send_period_ms=10.0).validate()


def test_no_motion_before_the_session_is_commanding_active():
    arm, ctl = make()
    assert arm.faults() == [ArmFault.SESSION]  # MONITORING_WAIT after connect: not latched, waiting
    q0 = arm.q()
    arm.command_joint_velocity(np.full(7, 0.1))
    arm.step()
    arm.step()  # MONITORING_READY, COMMANDING_WAIT
    np.testing.assert_allclose(arm.q(), q0, atol=1e-6)
    arm.step()  # COMMANDING_ACTIVE, EXCELLENT: motion starts, no reset needed for the first start
    assert arm.faults() == [] and ctl.session == ESessionState.COMMANDING_ACTIVE


def test_fri_arm_integrates_joint_velocity_into_the_position_overlay():
    arm, ctl = make()
    start(arm)
    t0, p0 = arm.time_ns(), arm.tip_pose()[0]
    arm.command_joint_velocity(x_velocity(arm))
    for _ in range(100):
        arm.step()
    assert arm.time_ns() - t0 == 100 * 5_000_000
    np.testing.assert_allclose(arm.tip_pose()[0] - p0, [0.005, 0.0, 0.0], atol=1e-4)
    assert arm.control_period_s == PERIOD_S
    np.testing.assert_allclose(arm.tip_velocity(), [0.01, 0, 0], atol=2e-4)
    ctl.robot.cfg.surface_z_m = float(ctl.robot.tip_pose()[0][2]) + 0.002  # 2 mm into a 1000 N/m plane
    assert arm.external_force_n() == pytest.approx(2.0, rel=1e-3)


def test_fri_step_bound_limits_a_runaway_command():
    arm, _ = make(IiwaConfig(max_step_rad=0.001))
    start(arm)
    q0 = arm.q()
    arm.command_joint_velocity(np.full(7, 10.0))  # 50 mrad per cycle requested
    for _ in range(3):  # the robot executes each cycle's command during the next cycle
        arm.step()
    np.testing.assert_allclose(arm.q() - q0, 0.002, atol=1e-5)


def test_commands_stay_inside_the_controller_limits_by_the_margin():
    margin = 0.05
    arm, _ = make(IiwaConfig(joint_limit_margin_rad=margin, max_step_rad=0.05))
    start(arm)
    arm.command_joint_velocity(np.array([0, 0, 0, 0, 0, 0, 10.0]))  # joint 7 toward +175 deg
    for _ in range(200):
        arm.step()
    assert arm.q()[6] == pytest.approx(kin.IIWA14_LIMITS.upper_rad[6] - margin, abs=1e-5)


DROPS = {
    "quality_poor": ({"quality": EConnectionQuality.POOR}, ArmFault.QUALITY),
    "quality_fair": ({"quality": EConnectionQuality.FAIR}, ArmFault.QUALITY),
    "session_monitoring": ({"session": ESessionState.MONITORING_READY}, ArmFault.SESSION),
    "session_wait": ({"session": ESessionState.COMMANDING_WAIT}, ArmFault.SESSION),
    "safety_stop": ({"safety": ESafetyState.SAFETY_STOP_LEVEL_1}, ArmFault.CONTROLLER),
    "missed_cycle": ({"skip_cycles": 2}, ArmFault.MISSED_CYCLE),
    "connection_lost": ({"fail_steps": 1}, ArmFault.CONTROLLER),
}
RESTORE = {"quality": EConnectionQuality.EXCELLENT, "session": ESessionState.COMMANDING_ACTIVE,
           "safety": ESafetyState.NORMAL_OPERATION}


def normal(prev, rec) -> bool:
    """A cycle the controller ran normally: commanding, good link, no stop, one period later."""
    return (rec.session == ESessionState.COMMANDING_ACTIVE and rec.quality >= EConnectionQuality.GOOD
            and rec.safety == ESafetyState.NORMAL_OPERATION
            and rec.stamp_ns - prev.stamp_ns == int(PERIOD_S * 1e9))


@pytest.mark.parametrize("name", list(DROPS))
def test_a_drop_stops_commanding_in_its_cycle_and_latches_until_reset(name):
    changes, fault = DROPS[name]
    arm, ctl = make()
    start(arm)
    arm.command_joint_velocity(x_velocity(arm))
    for _ in range(20):
        arm.step()
    n_before = len(ctl.log)
    for key, value in changes.items():  # the next cycle: set directly, as schedule() would after it
        setattr(ctl, key, value)
    for _ in range(3):
        arm.step()
    assert arm.faults() == [fault], arm.fault_detail()
    # the robot stopped within one cycle of the last command (reached it, or the controller
    # dropped it) and has not moved since
    first = next((i for i in range(n_before, len(ctl.log)) if not normal(ctl.log[i - 1], ctl.log[i])), n_before)
    sent = [r.q_set_rad for r in ctl.log[first - 1:] if r.q_set_rad is not None]
    still = ctl.log[first].q_rad
    assert np.max(np.abs(still - sent[0])) <= IiwaConfig().max_step_rad + 1e-6
    np.testing.assert_allclose(ctl.robot.q(), still, atol=1e-6)
    # from the cycle that saw the drop on, every position sent is the last command or the
    # controller's own held position (waitForCommand): never a new one
    for q in sent[1:]:
        assert np.allclose(q, sent[0], atol=1e-6) or np.allclose(q, still, atol=1e-6)
    # the arm stands still from the cycle after the drop on, and stays still with the cause gone
    arm.command_joint_velocity(x_velocity(arm))  # ignored while latched
    ctl.schedule(**{k: v for k, v in RESTORE.items() if k in changes})
    for _ in range(30):
        arm.step()
    np.testing.assert_allclose(arm.q(), still, atol=1e-6)
    assert arm.faults() == [fault]
    # the explicit reset resumes motion (from the controller's position)
    assert arm.clear_faults() == [fault] and arm.faults() == []
    arm.command_joint_velocity(x_velocity(arm))
    for _ in range(20):
        arm.step()
    assert np.linalg.norm(arm.q() - still) > 1e-4


def test_reset_is_refused_while_the_cause_persists():
    arm, ctl = make()
    start(arm)
    ctl.schedule(quality=EConnectionQuality.FAIR)
    arm.step()
    with pytest.raises(SafetyError, match="connection quality FAIR"):
        arm.clear_faults()
    ctl.schedule(quality=EConnectionQuality.GOOD)
    arm.step()
    assert arm.clear_faults() == [ArmFault.QUALITY]


def test_a_sample_time_other_than_the_configured_send_period_never_arms():
    arm, _ = make(IiwaConfig(send_period_ms=10.0), sample_time_s=PERIOD_S)
    for _ in range(5):
        arm.step()
    assert ArmFault.CONTROLLER in arm.faults() and "send_period_ms" in arm.fault_detail()


def test_fri_connection_failure_is_reported():
    with pytest.raises(SafetyError, match="cannot connect"):
        make(IiwaConfig(port=1))
