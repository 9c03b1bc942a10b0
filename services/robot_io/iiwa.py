"""Real-arm backend: the KUKA LBR iiwa 14 R820 through the KUKA Fast Robot Interface (FRI).

The bridge is ``pyfri`` (lbr-stack/pyfri, Python bindings of KUKA's FRI client SDK), which must
be built on the robot host against the FRI SDK version of the controller; it is imported only
when this backend is chosen, and a missing bridge raises
:class:`~services.robot_io.backends.BackendUnavailableError` with the install hint.

The arm runs an FRI joint-position overlay (the Sunrise application ``LBRJointSineOverlay`` style,
client command mode POSITION). Each :meth:`IiwaFriArm.step` is one FRI cycle: the commanded joint
velocity is integrated into the joint-position command (``q_cmd += dq * sample_time``). The robot
clock is the FRI timestamp of the controller. Tip pose and Jacobian come from the DH model
(:mod:`services.robot_io.kinematics`) at the measured joint angles; the external force is the
z component of ``pinv(J^T) tau_ext`` (an estimate: assumes ``tau_ext = J^T F`` at the tip).

Not exercised in CI (no arm here); only the missing-bridge error is tested.
"""

from __future__ import annotations

import importlib
import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.errors import SafetyError

from . import kinematics as kin

log = logging.getLogger(__name__)

BRIDGE_MODULES = ("pyfri", "pyFRI")


@dataclass
class IiwaConfig:
    """Connection to the KUKA Sunrise controller's FRI and the tool geometry."""

    hostname: str = ""
    """Controller address (empty: FRI's default, the KONI interface peer)."""
    port: int = 30200
    """FRI UDP port."""
    probe_length_m: float = 0.12
    """Probe-tip offset along the flange z axis (measure on the real tool)."""
    max_step_rad: float = 0.002
    """Largest joint-position change sent in one FRI cycle (rad), a last sanity bound."""


def import_bridge() -> Any:
    """Import the FRI bridge module, or raise BackendUnavailableError with an install hint."""
    from .backends import BackendUnavailableError

    errors = []
    for name in BRIDGE_MODULES:
        try:
            return importlib.import_module(name)
        except ImportError as exc:
            errors.append(f"{name}: {exc}")
    raise BackendUnavailableError(
        "iiwa backend needs the KUKA FRI Python bridge 'pyfri' (https://github.com/lbr-stack/pyfri), "
        "built against the controller's FRI client SDK on the robot host; it is not installed here ("
        + "; ".join(errors) + ")")


class IiwaFriArm:
    """:class:`~services.robot_io.arm.Arm` on the real iiwa 14 through FRI (joint-position overlay)."""

    def __init__(self, cfg: IiwaConfig) -> None:
        self.cfg = cfg
        self.limits = kin.IIWA14_LIMITS
        fri = import_bridge()
        self._fri = fri
        self._dq_cmd = np.zeros(7)
        self._q_cmd: np.ndarray | None = None
        arm = self

        class _Client(fri.LBRClient):  # type: ignore[misc, name-defined]
            def monitor(self) -> None:
                arm._q_cmd = None

            def onStateChange(self, old_state: Any, new_state: Any) -> None:
                log.info("FRI session %s -> %s", old_state, new_state)

            def waitForCommand(self) -> None:
                arm._q_cmd = np.asarray(self.robotState().getIpoJointPosition(), dtype=float)
                self.robotCommand().setJointPosition(arm._q_cmd.astype(np.float32))

            def command(self) -> None:
                arm._on_command(self)

        self._client = _Client()
        self._app = fri.ClientApplication(self._client)
        if not self._app.connect(cfg.port, cfg.hostname or None):
            raise SafetyError(f"FRI: cannot connect to the KUKA controller on port {cfg.port}")
        self._app.step()  # first state

    def _on_command(self, client: Any) -> None:
        state = client.robotState()
        if self._q_cmd is None:
            self._q_cmd = np.asarray(state.getIpoJointPosition(), dtype=float)
        step = np.clip(self._dq_cmd * state.getSampleTime(), -self.cfg.max_step_rad, self.cfg.max_step_rad)
        self._q_cmd = np.clip(self._q_cmd + step, self.limits.lower_rad, self.limits.upper_rad)
        client.robotCommand().setJointPosition(self._q_cmd.astype(np.float32))

    def _state(self) -> Any:
        return self._client.robotState()

    @property
    def control_period_s(self) -> float:
        """FRI sample time (s)."""
        return float(self._state().getSampleTime())

    def time_ns(self) -> int:
        """Controller timestamp (ns)."""
        s = self._state()
        return int(s.getTimestampSec()) * 1_000_000_000 + int(s.getTimestampNanoSec())

    def q(self) -> np.ndarray:
        """Measured joint positions (rad)."""
        return np.asarray(self._state().getMeasuredJointPosition(), dtype=float)

    def dq(self) -> np.ndarray:
        """Joint velocities: the commanded ones (FRI reports no measured velocity)."""
        return self._dq_cmd.copy()

    def tip_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Tip pose from the DH model at the measured joint angles."""
        return kin.tip_pose(self.q(), self.cfg.probe_length_m)

    def tip_jacobian(self) -> np.ndarray:
        """Tip Jacobian from the DH model."""
        return kin.tip_jacobian(self.q(), self.cfg.probe_length_m)

    def tip_velocity(self) -> np.ndarray:
        """Tip linear velocity from the Jacobian and the commanded joint velocity (m/s)."""
        return self.tip_jacobian()[:3] @ self._dq_cmd

    def command_joint_velocity(self, dq_rad_s: np.ndarray) -> None:
        """Joint velocity integrated into the position overlay from the next FRI cycle."""
        self._dq_cmd = np.asarray(dq_rad_s, dtype=float).copy()

    def step(self) -> None:
        """Wait for and serve one FRI cycle; raises SafetyError if the session dropped."""
        if not self._app.step():
            raise SafetyError("FRI session ended")

    def external_force_n(self) -> float:
        """Estimated external force along +z at the tip (N) from the external joint torques."""
        tau = np.asarray(self._state().getExternalTorque(), dtype=float)
        wrench = np.linalg.pinv(self.tip_jacobian().T) @ tau
        return float(wrench[2])

    def close(self) -> None:
        """Disconnect from the controller."""
        self._app.disconnect()
