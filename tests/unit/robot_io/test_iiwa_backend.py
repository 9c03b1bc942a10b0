"""The FRI backend against a stand-in of the ``pyfri`` API (no arm here): the commanded joint
velocity is integrated into the joint-position overlay, the clock is the controller's."""

from __future__ import annotations

import sys
import types

import numpy as np
import pytest

from services.robot_io import kinematics as kin
from services.robot_io.backends import BackendUnavailableError
from services.robot_io.iiwa import IiwaConfig, IiwaFriArm, import_bridge


class _State:
    def __init__(self) -> None:
        self.q = kin.HOME_Q_RAD.copy()
        self.t_ns = 5_000_000_000
        self.tau_ext = np.zeros(7)

    def getSampleTime(self) -> float:  # noqa: N802 (FRI's names)
        return 0.005

    def getIpoJointPosition(self) -> np.ndarray:  # noqa: N802
        return self.q.copy()

    def getMeasuredJointPosition(self) -> np.ndarray:  # noqa: N802
        return self.q.copy()

    def getTimestampSec(self) -> int:  # noqa: N802
        return self.t_ns // 1_000_000_000

    def getTimestampNanoSec(self) -> int:  # noqa: N802
        return self.t_ns % 1_000_000_000

    def getExternalTorque(self) -> np.ndarray:  # noqa: N802
        return self.tau_ext.copy()


class _Command:
    def __init__(self, state: _State) -> None:
        self.state = state

    def setJointPosition(self, q: np.ndarray) -> None:  # noqa: N802
        self.state.q = np.asarray(q, dtype=float)  # the controller follows the overlay exactly


def fake_pyfri() -> types.ModuleType:
    mod = types.ModuleType("pyfri")
    state = _State()

    class LBRClient:
        def robotState(self) -> _State:  # noqa: N802
            return state

        def robotCommand(self) -> _Command:  # noqa: N802
            return _Command(state)

    class ClientApplication:
        def __init__(self, client: LBRClient) -> None:
            self.client = client

        def connect(self, port: int, hostname: str | None) -> bool:
            return port == 30200

        def step(self) -> bool:
            self.client.command()
            state.t_ns += 5_000_000
            return True

        def disconnect(self) -> None:
            pass

    mod.LBRClient = LBRClient
    mod.ClientApplication = ClientApplication
    mod.state = state
    return mod


@pytest.fixture
def pyfri(monkeypatch):
    mod = fake_pyfri()
    monkeypatch.setitem(sys.modules, "pyfri", mod)
    return mod


def test_missing_bridge_gives_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyfri", None)
    monkeypatch.setitem(sys.modules, "pyFRI", None)
    with pytest.raises(BackendUnavailableError, match="lbr-stack/pyfri"):
        import_bridge()


def test_fri_arm_integrates_joint_velocity_into_the_position_overlay(pyfri):
    arm = IiwaFriArm(IiwaConfig())
    t0 = arm.time_ns()
    p0 = arm.tip_pose()[0]
    dq = np.linalg.pinv(arm.tip_jacobian()) @ np.array([0.01, 0, 0, 0, 0, 0])
    arm.command_joint_velocity(dq)
    for _ in range(100):
        arm.step()
    assert arm.time_ns() - t0 == 100 * 5_000_000
    np.testing.assert_allclose(arm.tip_pose()[0] - p0, [0.005, 0.0, 0.0], atol=5e-5)
    assert arm.control_period_s == 0.005
    tau = arm.tip_jacobian().T @ np.array([0.0, 0.0, 2.0, 0.0, 0.0, 0.0])
    pyfri.state.tau_ext = tau
    assert arm.external_force_n() == pytest.approx(2.0)


def test_fri_step_bound_limits_a_runaway_command(pyfri):
    arm = IiwaFriArm(IiwaConfig(max_step_rad=0.001))
    q0 = arm.q()
    arm.command_joint_velocity(np.full(7, 10.0))  # 50 mrad per cycle requested
    arm.step()
    np.testing.assert_allclose(arm.q() - q0, 0.001, atol=1e-6)


def test_fri_connection_failure_is_reported(pyfri):
    from common.errors import SafetyError

    with pytest.raises(SafetyError, match="cannot connect"):
        IiwaFriArm(IiwaConfig(port=1))
