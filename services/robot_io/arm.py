"""The small hardware interfaces robot_io's control loop is written against.

:class:`Arm` is the robot (sim twin or real iiwa); :class:`Camera` a camera; :class:`Twin`
adds what only the simulator can do (reset, samples, truth). The control loop, the safety layer
and the hand-held model see only these Protocols, so the real-arm backend plugs in without
touching them.

Frames and units: world = robot base frame (x forward, y left, z up), metres, radians, seconds.
The tool point is the DRS probe tip (centre of the fibre face).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class JointLimits:
    """Joint position limits (rad) and velocity limits (rad/s), one entry per joint."""

    lower_rad: np.ndarray
    upper_rad: np.ndarray
    velocity_rad_s: np.ndarray


class Arm(Protocol):
    """A 7-DoF arm commanded by joint velocity, seen at its probe tip."""

    limits: JointLimits

    def time_ns(self) -> int:
        """Robot clock (simulation time in the twin), ns."""

    def q(self) -> np.ndarray:
        """Joint positions (7,), rad."""

    def dq(self) -> np.ndarray:
        """Joint velocities (7,), rad/s."""

    def tip_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Probe-tip position (3,) m and rotation matrix (3, 3) (columns = tip axes) in world."""

    def tip_velocity(self) -> np.ndarray:
        """Probe-tip linear velocity (3,) m/s in world."""

    def tip_jacobian(self) -> np.ndarray:
        """(6, 7) Jacobian of the tip: rows 0-2 linear (m/s per rad/s), 3-5 angular, world frame."""

    def command_joint_velocity(self, dq_rad_s: np.ndarray) -> None:
        """Set the joint velocity applied from now until the next command."""

    def step(self) -> None:
        """Advance one control period (sim: physics substeps; real: wait for the next cycle)."""

    @property
    def control_period_s(self) -> float:
        """Period of :meth:`step` in robot time, s."""

    def external_force_n(self) -> float:
        """Measured external force on the tip along +z (pushing the probe up), N."""


class Camera(Protocol):
    """A camera that renders (sim) or grabs (real) the current frame."""

    name: str
    width: int
    height: int

    def grab(self) -> np.ndarray:
        """The current frame: uint8 (H, W, 3) RGB, or (H, W) grey."""


@dataclass
class TruthSnapshot:
    """Simulation truth at one instant (published as :class:`common.schemas.SimTruth`)."""

    tip_px: tuple[float, float]
    light_px: tuple[float, float]
    tip_pos_m: tuple[float, float, float]
    light_pos_m: tuple[float, float, float]
    contact_height_mm: float
    contact_force_n: float
    in_contact: bool
    sample_id: str


class Twin(Arm, Protocol):
    """The MuJoCo digital twin: an :class:`Arm` plus what only a simulator can do."""

    cameras: dict[str, Camera]
    sample_ids: tuple[str, ...]

    def reset(self, seed: int | None = None) -> None:
        """Back to the home pose and rest tissue; robot clock to 0; reseed randomness."""

    def set_sample(self, sample_id: str) -> None:
        """Choose the sample under the probe (moves the probe above its centre)."""

    def place_tip(self, pos_m: np.ndarray) -> None:
        """Teleport the arm (by IK) so the tip is at ``pos_m``, pointing straight down, at rest."""

    def surface_z_m(self, x_m: float, y_m: float) -> float:
        """Rest height of the tissue surface (standard contact plane) below (x, y), m."""

    def truth(self) -> TruthSnapshot:
        """Current simulation truth."""

    def project_scene_px(self, points_m: np.ndarray) -> np.ndarray:
        """Project world points (N, 3) into the scene camera, (N, 2) pixels (u right, v down)."""
