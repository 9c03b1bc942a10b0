"""Arm backends of robot_io and the factory that picks one from the configuration.

- ``sim``: the MuJoCo digital twin (:mod:`services.robot_io.sim`, imported lazily);
- ``kinematic``: :class:`KinematicArm`, an ideal joint-velocity integrator on the iiwa 14 DH
  model with a flat spring "tissue" plane (no physics, no cameras); fast and dependency-free,
  for tests and for trying the safety layer without MuJoCo;
- ``iiwa``: the real KUKA LBR iiwa 14 through the FRI bridge (:mod:`services.robot_io.iiwa`,
  imported lazily; a clear :class:`BackendUnavailableError` if the bridge is not installed);
- ``iiwa-twin``: the same FRI backend code against a stand-in of the FRI client API whose robot
  is the MuJoCo twin (:mod:`services.robot_io.sim.fri_standin`; simulation, for tests and demos).
"""

from __future__ import annotations

import importlib
import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.errors import ConfigError

from . import kinematics as kin
from .arm import Arm, JointLimits

log = logging.getLogger(__name__)


class BackendUnavailableError(ConfigError):
    """The configured backend cannot be used here (its bridge or simulator is not installed)."""


@dataclass
class KinematicConfig:
    """The kinematic backend (ideal joint-velocity tracking; world frame, metres)."""

    control_period_s: float = 0.002
    """Period of one :meth:`KinematicArm.step` in robot time."""
    probe_length_m: float = 0.12
    """Probe-tip offset along the flange z axis."""
    surface_z_m: float = 0.10
    """Height of the flat tissue plane that pushes back on the tip."""
    surface_stiffness_n_m: float = 1000.0
    """Spring constant of that plane: force = k * indentation (N/m)."""
    velocity_time_constant_s: float = 0.0
    """First-order lag of the joint velocity behind the command (0 = ideal tracking)."""
    home_q_rad: list[float] = field(default_factory=lambda: kin.HOME_Q_RAD.tolist())
    """Joint angles at start and after reset."""


class KinematicArm:
    """An :class:`~services.robot_io.arm.Arm` without dynamics: joint velocities are integrated
    exactly (optionally through a first-order lag), positions clipped at the joint limits, and a
    flat spring plane at ``surface_z_m`` gives the external force."""

    def __init__(self, cfg: KinematicConfig | None = None, limits: JointLimits = kin.IIWA14_LIMITS) -> None:
        self.cfg = cfg or KinematicConfig()
        self.limits = limits
        self._period_ns = int(round(self.cfg.control_period_s * 1e9))
        self._q = np.asarray(self.cfg.home_q_rad, dtype=float).copy()
        self._dq = np.zeros(7)
        self._dq_cmd = np.zeros(7)
        self._t_ns = 0

    @property
    def control_period_s(self) -> float:
        """Period of :meth:`step` (s)."""
        return self._period_ns / 1e9

    def time_ns(self) -> int:
        """Robot clock: steps taken times the period (ns)."""
        return self._t_ns

    def q(self) -> np.ndarray:
        """Joint positions (7,) rad."""
        return self._q.copy()

    def dq(self) -> np.ndarray:
        """Joint velocities (7,) rad/s."""
        return self._dq.copy()

    def tip_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Tip position (m) and rotation in world."""
        return kin.tip_pose(self._q, self.cfg.probe_length_m)

    def tip_jacobian(self) -> np.ndarray:
        """(6, 7) geometric Jacobian of the tip in world."""
        return kin.tip_jacobian(self._q, self.cfg.probe_length_m)

    def tip_velocity(self) -> np.ndarray:
        """Tip linear velocity (m/s) in world."""
        return self.tip_jacobian()[:3] @ self._dq

    def command_joint_velocity(self, dq_rad_s: np.ndarray) -> None:
        """Set the joint velocity command (rad/s)."""
        self._dq_cmd = np.asarray(dq_rad_s, dtype=float).copy()

    def step(self) -> None:
        """Advance one control period."""
        dt = self.control_period_s
        tau = self.cfg.velocity_time_constant_s
        self._dq = self._dq_cmd.copy() if tau <= 0 else self._dq + (self._dq_cmd - self._dq) * (1 - np.exp(-dt / tau))
        q_new = np.clip(self._q + self._dq * dt, self.limits.lower_rad, self.limits.upper_rad)
        self._dq = (q_new - self._q) / dt
        self._q = q_new
        self._t_ns += self._period_ns

    def external_force_n(self) -> float:
        """Spring force of the tissue plane on the tip (N, +z)."""
        depth = self.cfg.surface_z_m - float(self.tip_pose()[0][2])
        return max(depth, 0.0) * self.cfg.surface_stiffness_n_m

    # -- twin-like helpers used by tests and data generation

    def surface_z_m(self, x_m: float, y_m: float) -> float:
        """Height of the flat tissue plane (m), the same everywhere."""
        return self.cfg.surface_z_m

    def reset_pose(self) -> None:
        """Back to the home pose at rest; robot clock to 0."""
        self._q = np.asarray(self.cfg.home_q_rad, dtype=float).copy()
        self._dq = np.zeros(7)
        self._dq_cmd = np.zeros(7)
        self._t_ns = 0

    def set_q(self, q_rad: np.ndarray) -> None:
        """Teleport to joint angles ``q_rad`` at rest."""
        self._q = np.asarray(q_rad, dtype=float).copy()
        self._dq = np.zeros(7)
        self._dq_cmd = np.zeros(7)

    def place_tip(self, pos_m: np.ndarray) -> None:
        """Teleport (by IK) so the tip is at ``pos_m`` pointing straight down, at rest."""
        rot = kin.straight_down_rotation(self.tip_pose()[1])
        self.set_q(kin.solve_ik(np.asarray(pos_m, float), rot, self._q, self.cfg.probe_length_m,
                                limits=self.limits))


def make_backend(cfg: Any) -> tuple[Arm, bool]:
    """Build the arm named by ``cfg.backend``; returns ``(arm, is_twin)``.

    ``cfg`` is a :class:`services.robot_io.config.RobotIoConfig`.
    """
    if cfg.backend == "kinematic":
        return KinematicArm(cfg.kinematic), False
    if cfg.backend == "sim":
        try:
            sim = importlib.import_module("services.robot_io.sim.twin")  # imports MuJoCo
        except ImportError as exc:
            raise BackendUnavailableError(f"sim backend: cannot import services.robot_io.sim ({exc}); "
                                          "pip install 'drs-scan[sim]'") from exc
        factory = getattr(sim, "make_twin", None) or getattr(sim, "MujocoTwin", None)
        if factory is None:
            raise BackendUnavailableError("sim backend: services.robot_io.sim has no MujocoTwin")
        return factory(**cfg.sim), True
    if cfg.backend == "iiwa":
        from .iiwa import IiwaFriArm

        return IiwaFriArm(cfg.iiwa), False
    if cfg.backend == "iiwa-twin":
        try:
            standin = importlib.import_module("services.robot_io.sim.fri_standin")
            importlib.import_module("services.robot_io.sim.twin")  # imports MuJoCo
        except ImportError as exc:
            raise BackendUnavailableError(f"iiwa-twin backend needs the MuJoCo twin ({exc}): "
                                          "pip install 'drs-scan[sim]'") from exc
        return standin.make_fri_twin(cfg.iiwa, cfg.sim), True
    raise ConfigError(f"backend: unknown backend {cfg.backend!r} (sim, kinematic, iiwa or iiwa-twin)")
