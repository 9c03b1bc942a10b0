"""Cartesian velocity interface: a probe-tip twist resolved to joint velocities.

The command is the linear velocity of the probe tip (world frame, m/s). The orientation is not
commanded: the angular rows of the 6-D task hold the probe pointing straight down with a
proportional term on the orientation error against a reference (tip z axis = world -z, yaw
captured at :meth:`CartesianController.reset`). The 6-D task velocity is resolved on the (6, 7)
tip Jacobian by damped least squares whose damping fades in only near a singularity (so away
from singularities the twist is resolved exactly, with the minimum-norm joint velocity).

Then, in order:

1. joint-limit margin: a joint within ``joint_margin_rad`` of a limit is not allowed to move
   further toward it; it is locked (its column removed) and the task re-solved on the remaining
   joints, so the tip keeps its direction while the redundancy allows it;
2. singularity: as the Jacobian condition number passes ``cond_slow`` (17) the motion is slowed
   linearly, and at ``cond_stop`` (30) halted, but only while the motion drives the condition
   number up (MoveIt Servo's rule); moving away from a singularity is never slowed;
3. joint velocity limits: the whole joint velocity is scaled uniformly (direction kept);
4. acceleration limit: the change from the previous command is scaled uniformly so no joint
   exceeds ``joint_accel_rad_s2`` (smooth starts and stops);
5. a final clamp that no joint inside its margin moves toward its limit.

The controller only sees what the :class:`~services.robot_io.arm.Arm` protocol gives (q, the
geometric Jacobian, the tip rotation), so the twin and the real arm share it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .arm import JointLimits
from .kinematics import rotvec, straight_down_rotation, tilt_from_down_rad


@dataclass
class ControlConfig:
    """Settings of the Cartesian velocity controller (units in the names)."""

    orientation_gain_1_s: float = 5.0
    """P gain on the orientation error (rad/s of correction per rad of error)."""
    max_angular_rad_s: float = 0.5
    """Cap on the orientation-correction angular velocity."""
    damping_max: float = 0.02
    """Largest DLS damping (lambda); reached as the smallest singular value goes to 0."""
    damping_sigma: float = 0.02
    """Smallest singular value below which the damping fades in (none above: exact solve)."""
    cond_slow: float = 17.0
    """Condition number where slowing down starts (MoveIt Servo's lower threshold)."""
    cond_stop: float = 30.0
    """Condition number where motion toward the singularity halts (MoveIt Servo's hard stop)."""
    joint_margin_rad: float = 0.1
    """Margin inside each joint limit beyond which no motion further toward the limit is allowed."""
    joint_velocity_fraction: float = 0.5
    """Fraction of the arm's joint velocity limits the controller may use."""
    joint_accel_rad_s2: float = 10.0
    """Largest change of any joint velocity per second (uniformly scaled)."""


@dataclass
class Resolution:
    """One resolved command: joint velocities and what limited them."""

    dq_rad_s: np.ndarray
    condition: float = 1.0
    singularity_scale: float = 1.0
    velocity_scale: float = 1.0
    accel_limited: bool = False
    locked_joints: tuple[int, ...] = ()
    orientation_error_rad: float = 0.0
    task_m_s: np.ndarray = field(default_factory=lambda: np.zeros(6))

    @property
    def faults(self) -> list[str]:
        """Active controller conditions (``singularity``, ``joint_limit``) for RobotState.faults."""
        out = []
        if self.singularity_scale < 1.0:
            out.append("singularity")
        if self.locked_joints:
            out.append("joint_limit")
        return out


def dls_solve(jac: np.ndarray, task: np.ndarray, damping_max: float, damping_sigma: float) -> np.ndarray:
    """Damped least squares ``J^T (J J^T + lambda^2 I)^-1 task`` with adaptive damping:
    ``lambda^2 = damping_max^2 (1 - (sigma_min / damping_sigma)^2)`` below ``damping_sigma``, else 0."""
    sigma_min = np.linalg.svd(jac, compute_uv=False)[-1]
    lam2 = 0.0
    if sigma_min < damping_sigma:
        lam2 = damping_max**2 * (1.0 - (sigma_min / damping_sigma) ** 2)
    jjt = jac @ jac.T
    if lam2 == 0.0:
        return jac.T @ np.linalg.solve(jjt, task)
    return jac.T @ np.linalg.solve(jjt + lam2 * np.eye(jac.shape[0]), task)


def condition_number(jac: np.ndarray) -> float:
    """Ratio of the largest to the smallest singular value of the (active columns of the) Jacobian."""
    s = np.linalg.svd(jac, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 1e-12 else float("inf")


def jacobian_rate(jac: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """dJ/dt for joint velocity ``dq`` from the geometric Jacobian of a revolute chain alone.

    Column i has angular part z_i (joint axis) and linear part z_i x (p - o_i). With
    w_<i = sum_{j<i} dq_j z_j:  d z_i/dt = w_<i x z_i and
    d Jv_i/dt = (w_<i + dq_i z_i) x Jv_i + z_i x sum_{j>i} dq_j Jv_j.
    """
    jv, z = jac[:3], jac[3:]
    n = jac.shape[1]
    out = np.zeros_like(jac)
    w_before = np.zeros(3)
    tail = jv @ dq  # sum over all j of dq_j Jv_j; peeled off as i advances
    for i in range(n):
        tail = tail - dq[i] * jv[:, i]
        w_incl = w_before + dq[i] * z[:, i]
        out[3:, i] = np.cross(w_before, z[:, i])
        out[:3, i] = np.cross(w_incl, jv[:, i]) + np.cross(z[:, i], tail)
        w_before = w_incl
    return out


def singularity_scale(cond: float, cond_slow: float, cond_stop: float) -> float:
    """1 below ``cond_slow``, falling linearly to 0 at ``cond_stop``."""
    if cond <= cond_slow:
        return 1.0
    if cond >= cond_stop:
        return 0.0
    return 1.0 - (cond - cond_slow) / (cond_stop - cond_slow)


class CartesianController:
    """Resolves tip twists to joint velocities (see the module docstring). Not thread-safe:
    owned by robot_io's control loop."""

    def __init__(self, cfg: ControlConfig, limits: JointLimits) -> None:
        self.cfg = cfg
        self.limits = limits
        self.reference_rot = straight_down_rotation()
        self._dq_prev = np.zeros(len(limits.lower_rad))

    @property
    def last_dq(self) -> np.ndarray:
        """The previous joint velocity command (rad/s)."""
        return self._dq_prev.copy()

    def reset(self, rot_now: np.ndarray | None = None, dq_now: np.ndarray | None = None) -> None:
        """Capture the reference orientation (straight down, yaw of ``rot_now``) and the current
        joint velocity (the start of the acceleration ramp)."""
        self.reference_rot = straight_down_rotation(rot_now)
        self._dq_prev = np.zeros_like(self._dq_prev) if dq_now is None else np.asarray(dq_now, float).copy()

    def orientation_error(self, rot: np.ndarray) -> np.ndarray:
        """Rotation vector (world, rad) taking the current tip rotation to the reference."""
        return rotvec(self.reference_rot @ rot.T)

    def _task(self, v_lin: np.ndarray, rot: np.ndarray, hold_orientation: bool) -> tuple[np.ndarray, float]:
        if not hold_orientation:
            return np.concatenate([v_lin, np.zeros(3)]), tilt_from_down_rad(rot)
        err = self.orientation_error(rot)
        w = self.cfg.orientation_gain_1_s * err
        norm = np.linalg.norm(w)
        if norm > self.cfg.max_angular_rad_s:
            w *= self.cfg.max_angular_rad_s / norm
        return np.concatenate([v_lin, w]), float(np.linalg.norm(err))

    def _toward_limit(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        m = self.cfg.joint_margin_rad
        return ((q >= self.limits.upper_rad - m) & (dq > 0)) | ((q <= self.limits.lower_rad + m) & (dq < 0))

    def _solve_with_locks(self, jac: np.ndarray, task: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        locked = np.zeros(jac.shape[1], bool)
        dq = np.zeros(jac.shape[1])
        for _ in range(jac.shape[1]):
            active = ~locked
            dq = np.zeros(jac.shape[1])
            if active.any():
                dq[active] = dls_solve(jac[:, active], task, self.cfg.damping_max, self.cfg.damping_sigma)
            new = self._toward_limit(q, dq) & ~locked
            if not new.any():
                break
            locked |= new
        return dq, locked

    def _singularity(self, jac: np.ndarray, dq: np.ndarray, active: np.ndarray) -> tuple[float, float]:
        ja = jac[:, active]
        cond = condition_number(ja)
        if cond <= self.cfg.cond_slow or not np.any(dq):
            return cond, 1.0
        # moving toward the singularity? (condition number after a small step along dq)
        step = dq * (1e-3 / float(np.max(np.abs(dq))))
        cond_next = condition_number(ja + jacobian_rate(jac, step)[:, active])
        if cond_next <= cond:
            return cond, 1.0
        return cond, singularity_scale(cond, self.cfg.cond_slow, self.cfg.cond_stop)

    def _accel_limit(self, dq: np.ndarray, dt_s: float) -> tuple[np.ndarray, bool]:
        delta = dq - self._dq_prev
        max_step = self.cfg.joint_accel_rad_s2 * dt_s
        biggest = float(np.max(np.abs(delta))) if delta.size else 0.0
        if biggest <= max_step:
            return dq, False
        return self._dq_prev + delta * (max_step / biggest), True

    def resolve(self, v_lin_m_s: np.ndarray, q: np.ndarray, jac: np.ndarray, rot: np.ndarray, dt_s: float,
                *, hold_orientation: bool = True) -> Resolution:
        """Joint velocities (rad/s) for tip velocity ``v_lin_m_s`` (world, m/s) at joint angles
        ``q`` with tip Jacobian ``jac`` (6, 7) and tip rotation ``rot``; ``dt_s`` is the control
        period (for the acceleration limit). Updates the acceleration-ramp state."""
        v_lin = np.asarray(v_lin_m_s, dtype=float)
        task, ori_err = self._task(v_lin, rot, hold_orientation)
        if not np.any(task):
            dq, locked = np.zeros(jac.shape[1]), np.zeros(jac.shape[1], bool)
            cond, s_sing = condition_number(jac), 1.0
        else:
            dq, locked = self._solve_with_locks(jac, task, q)
            cond, s_sing = self._singularity(jac, dq, ~locked)
            dq = dq * s_sing
        vmax = self.limits.velocity_rad_s * self.cfg.joint_velocity_fraction
        ratio = float(np.max(np.abs(dq) / vmax)) if dq.size else 0.0
        s_vel = 1.0 / ratio if ratio > 1.0 else 1.0
        dq = dq * s_vel
        dq, accel_limited = self._accel_limit(dq, dt_s)
        dq = np.where(self._toward_limit(q, dq), 0.0, dq)
        self._dq_prev = dq.copy()
        return Resolution(dq_rad_s=dq, condition=cond, singularity_scale=s_sing, velocity_scale=s_vel,
                          accel_limited=accel_limited, locked_joints=tuple(int(i) for i in np.flatnonzero(locked)),
                          orientation_error_rad=ori_err, task_m_s=task)

    def stop(self, dt_s: float, *, hard: bool = False) -> np.ndarray:
        """Joint velocity for stopping: ramped down at the acceleration limit, or zero at once
        (``hard``, e-stop). Updates the ramp state."""
        dq = np.zeros_like(self._dq_prev) if hard else self._accel_limit(np.zeros_like(self._dq_prev), dt_s)[0]
        self._dq_prev = dq.copy()
        return dq
