"""Inverse kinematics of the twin's arm on MuJoCo's own kinematics (``mj_jacSite``).

Damped least squares on the full tip pose (position and rotation), with a null-space pull
towards a rest posture so that the redundant seventh degree of freedom stays put. Runs on a
scratch ``MjData`` so it never disturbs the simulation.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from common.errors import SimulationError


def rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Rotation vector (rad, world frame) that turns ``current`` into ``target``."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, (target @ current.T).ravel())
    vel = np.zeros(3)
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel


@dataclass
class IkSolver:
    """Tip-pose IK for the joints ``qpos_ids``/``dof_ids`` of ``model`` (site ``site_id``)."""

    model: mujoco.MjModel
    site_id: int
    qpos_ids: np.ndarray
    dof_ids: np.ndarray
    lower_rad: np.ndarray
    upper_rad: np.ndarray
    damping: float = 1e-4
    null_gain: float = 0.2
    null_until: float = 1e-3
    iterations: int = 300
    tol_m: float = 1e-7
    tol_rad: float = 1e-6

    def __post_init__(self) -> None:
        self._data = mujoco.MjData(self.model)
        self._jacp = np.zeros((3, self.model.nv))
        self._jacr = np.zeros((3, self.model.nv))

    def pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tip position (m) and rotation for joint angles ``q`` (rad)."""
        self._data.qpos[self.qpos_ids] = q
        mujoco.mj_kinematics(self.model, self._data)
        return self._data.site_xpos[self.site_id].copy(), self._data.site_xmat[self.site_id].reshape(3, 3).copy()

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """(6, 7) tip Jacobian at ``q`` (rows: linear, angular; world frame)."""
        self.pose(q)
        mujoco.mj_comPos(self.model, self._data)
        mujoco.mj_jacSite(self.model, self._data, self._jacp, self._jacr, self.site_id)
        return np.vstack([self._jacp[:, self.dof_ids], self._jacr[:, self.dof_ids]])

    def solve(self, target_pos_m: np.ndarray, target_rot: np.ndarray, q_start: np.ndarray,
              q_rest: np.ndarray) -> np.ndarray:
        """Joint angles (rad) putting the tip at ``target_pos_m`` with rotation ``target_rot``.

        Raises :class:`SimulationError` if the pose is not reached within the joint limits.
        """
        q = np.clip(np.asarray(q_start, dtype=float).copy(), self.lower_rad, self.upper_rad)
        for _ in range(self.iterations):
            pos, rot = self.pose(q)
            err = np.concatenate([target_pos_m - pos, rotation_error(target_rot, rot)])
            if np.linalg.norm(err[:3]) < self.tol_m and np.linalg.norm(err[3:]) < self.tol_rad:
                return q
            jac = self.jacobian(q)
            jjt = jac @ jac.T + self.damping * np.eye(6)
            step = jac.T @ np.linalg.solve(jjt, err)
            if np.linalg.norm(err) > self.null_until:  # posture pull only far from the goal, so
                null = np.eye(len(q)) - jac.T @ np.linalg.solve(jjt, jac)  # the end converges fast
                step += null @ (self.null_gain * (q_rest - q))
            q = np.clip(q + step, self.lower_rad, self.upper_rad)
        raise SimulationError(
            f"IK did not reach tip pose {np.round(target_pos_m, 4).tolist()} "
            f"(residual {np.linalg.norm(err[:3]) * 1e3:.3f} mm, {np.linalg.norm(err[3:]):.2e} rad)")
