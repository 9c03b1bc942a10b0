"""Kinematics of the KUKA LBR iiwa 14 R820 with a probe on the flange, and rotation helpers.

Standard Denavit-Hartenberg parameters from REFERENCE.md (all ``a_i = 0``):
``alpha = [-pi/2, pi/2, pi/2, -pi/2, -pi/2, pi/2, 0]``, ``d = [0.36, 0, 0.42, 0, 0.40, 0, 0.126]`` m,
joint limits ±170, ±120, ±170, ±120, ±170, ±120, ±175 deg and velocity limits
85, 85, 100, 75, 130, 135, 135 deg/s (KUKA data sheet).

The tool point (probe tip) lies ``probe_length_m`` along the flange z axis; the tip frame is the
flange frame translated there, so the tip z axis points out of the probe (towards the tissue when
the probe points straight down). World = robot base frame, metres, radians.

Used by the kinematic backend (:mod:`services.robot_io.backends`) and the real-arm backend
(:mod:`services.robot_io.iiwa`), whose bridge reports joint angles only. The controller itself
never calls these functions: it sees the Jacobian the :class:`~services.robot_io.arm.Arm` gives.
"""

from __future__ import annotations

import numpy as np

from .arm import JointLimits

DH_ALPHA_RAD = np.array([-np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, np.pi / 2, 0.0])
DH_D_M = np.array([0.36, 0.0, 0.42, 0.0, 0.40, 0.0, 0.126])
IIWA14_LIMITS = JointLimits(
    lower_rad=-np.deg2rad([170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0]),
    upper_rad=np.deg2rad([170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0]),
    velocity_rad_s=np.deg2rad([85.0, 85.0, 100.0, 75.0, 130.0, 135.0, 135.0]),
)
HOME_Q_RAD = np.deg2rad([0.0, 45.0, 0.0, -90.0, 0.0, 45.0, 0.0])
"""Home pose with the probe pointing straight down (the data sheet's common home pose with the
wrist pitched by +45 deg so that the flange z axis is world -z)."""

DOWN = np.array([0.0, 0.0, -1.0])


def _dh(theta: float, d: float, alpha: float) -> np.ndarray:
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, 0.0], [st, ct * ca, -ct * sa, 0.0], [0.0, sa, ca, d],
                     [0.0, 0.0, 0.0, 1.0]])


def joint_frames(q_rad: np.ndarray) -> list[np.ndarray]:
    """Homogeneous transforms (4, 4) of frames 0..7 in world; frame i-1's z axis is joint i's axis."""
    frames = [np.eye(4)]
    for i in range(7):
        frames.append(frames[-1] @ _dh(float(q_rad[i]), DH_D_M[i], DH_ALPHA_RAD[i]))
    return frames


def tip_pose(q_rad: np.ndarray, probe_length_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Tip position (3,) m and rotation (3, 3) in world for joint angles ``q_rad`` (7,)."""
    flange = joint_frames(q_rad)[-1]
    rot = flange[:3, :3]
    return flange[:3, 3] + rot[:, 2] * probe_length_m, rot.copy()


def tip_jacobian(q_rad: np.ndarray, probe_length_m: float) -> np.ndarray:
    """Geometric (6, 7) Jacobian of the tip in world: rows 0-2 linear, 3-5 angular (joint axes)."""
    frames = joint_frames(q_rad)
    flange = frames[-1]
    p = flange[:3, 3] + flange[:3, 2] * probe_length_m
    jac = np.zeros((6, 7))
    for i in range(7):
        z, o = frames[i][:3, 2], frames[i][:3, 3]
        jac[:3, i] = np.cross(z, p - o)
        jac[3:, i] = z
    return jac


def solve_ik(target_pos_m: np.ndarray, target_rot: np.ndarray, q0_rad: np.ndarray, probe_length_m: float,
             *, iterations: int = 200, tol_m: float = 1e-7, limits: JointLimits = IIWA14_LIMITS) -> np.ndarray:
    """Damped Newton inverse kinematics for a tip pose, started at ``q0_rad``; returns (7,) rad.

    Raises ``ValueError`` if it does not converge to ``tol_m`` (position) and 1e-6 rad.
    """
    q = np.array(q0_rad, dtype=float)
    for _ in range(iterations):
        pos, rot = tip_pose(q, probe_length_m)
        err = np.concatenate([target_pos_m - pos, rotvec(target_rot @ rot.T)])
        if np.linalg.norm(err[:3]) < tol_m and np.linalg.norm(err[3:]) < 1e-6:
            return q
        jac = tip_jacobian(q, probe_length_m)
        dq = jac.T @ np.linalg.solve(jac @ jac.T + 1e-6 * np.eye(6), err)
        q = np.clip(q + dq, limits.lower_rad, limits.upper_rad)
    raise ValueError(f"IK did not converge for target {np.round(target_pos_m, 4).tolist()}")


def rotvec(rot: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, rad) of a rotation matrix (log map), robust near 0 and pi."""
    cos_a = np.clip((np.trace(rot) - 1.0) / 2.0, -1.0, 1.0)
    angle = float(np.arccos(cos_a))
    axis_sin = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]]) / 2.0
    if angle < 1e-6:
        return axis_sin
    if np.pi - angle < 1e-4:
        # near pi: axis from the symmetric part
        sym = (rot + np.eye(3)) / 2.0
        k = int(np.argmax(np.diag(sym)))
        axis = sym[:, k] / np.sqrt(max(sym[k, k], 1e-12))
        return axis / np.linalg.norm(axis) * angle
    return axis_sin * (angle / np.sin(angle))


def straight_down_rotation(yaw_from: np.ndarray | None = None) -> np.ndarray:
    """Rotation whose z axis is world -z; its x axis is the horizontal projection of
    ``yaw_from[:, 0]`` (a current tip rotation), or world +x if none or degenerate."""
    x = np.array([1.0, 0.0, 0.0])
    if yaw_from is not None:
        cand = np.array([yaw_from[0, 0], yaw_from[1, 0], 0.0])
        if np.linalg.norm(cand) < 1e-3:  # x axis vertical: take y's projection instead
            yx = np.array([yaw_from[0, 1], yaw_from[1, 1], 0.0])
            cand = np.cross(yx, DOWN) if np.linalg.norm(yx) > 1e-3 else x
        x = cand / np.linalg.norm(cand)
    z = DOWN
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def quat_wxyz(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix, w >= 0."""
    m = rot
    tr = np.trace(m)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = np.array([(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s])
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = np.array([(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s])
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = np.array([(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s])
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def rotation_from_quat_wxyz(q: np.ndarray | list[float]) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def tilt_from_down_rad(rot: np.ndarray) -> float:
    """Angle (rad) between the tip z axis and world -z."""
    return float(np.arccos(np.clip(rot[:, 2] @ DOWN, -1.0, 1.0)))
