"""Pinhole model of the scene camera, as servo sees it: projection, the image Jacobian of a
moving point, and calibration from tip positions and tip pixels (DLT).

Frames: ``world`` = robot base frame (x forward, y left, z up, metres); camera frame x right,
y down, z along the optical axis (OpenCV convention). Pixels ``(u, v)``: u right, v down, origin
top-left of the 640×480 scene image.

servo never sees the simulator's camera: it works either with a configured camera
(intrinsics and a pose given in ``deploy/servo.yaml``) or with one estimated from data that a
real system also has (the robot's tip position from its kinematics and the detected tip pixel).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from common.errors import CalibrationError

if TYPE_CHECKING:
    from .config import CameraConfig


@dataclass(frozen=True)
class PinholeCamera:
    """``u = K (R x + t)`` up to scale. ``K`` (3×3) intrinsics in px; ``R`` (3×3), ``t`` (3,)
    map world points (m) into the camera frame."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray

    @classmethod
    def look_at(cls, *, fx_px: float, fy_px: float, cx_px: float, cy_px: float,
                position_m: np.ndarray, target_m: np.ndarray,
                up: np.ndarray | None = None) -> PinholeCamera:
        """A camera at ``position_m`` whose optical axis passes through ``target_m``; image
        "up" is as close as possible to world ``up`` (default +z)."""
        pos = np.asarray(position_m, float)
        z = np.asarray(target_m, float) - pos
        z /= np.linalg.norm(z)
        up_w = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, float)
        x = np.cross(z, up_w)  # image right
        if np.linalg.norm(x) < 1e-9:
            raise CalibrationError("camera looks along its up vector")
        x /= np.linalg.norm(x)
        y = np.cross(z, x)  # image down
        R = np.stack([x, y, z])
        K = np.array([[fx_px, 0.0, cx_px], [0.0, fy_px, cy_px], [0.0, 0.0, 1.0]])
        return cls(K, R, -R @ pos)

    @property
    def position_m(self) -> np.ndarray:
        """Camera centre in world (m)."""
        return -self.R.T @ self.t

    def to_camera(self, points_m: np.ndarray) -> np.ndarray:
        """World points (N, 3) → camera frame (N, 3)."""
        return np.asarray(points_m, float) @ self.R.T + self.t

    def project(self, points_m: np.ndarray) -> np.ndarray:
        """World points (N, 3) or (3,) → pixels (N, 2) or (2,)."""
        pts = np.atleast_2d(points_m)
        pc = self.to_camera(pts)
        uvw = pc @ self.K.T
        px = uvw[:, :2] / uvw[:, 2:3]
        return px[0] if np.ndim(points_m) == 1 else px

    def depth_m(self, points_m: np.ndarray) -> np.ndarray:
        """Depth (camera z, m) of world points (N, 3)."""
        return self.to_camera(np.atleast_2d(points_m))[:, 2]

    def point_jacobian(self, px: np.ndarray, depth_m: float) -> np.ndarray:
        """(2, 3) d(pixel)/d(world position) of a point seen at pixel ``px`` and depth
        ``depth_m``: ``(1/Z) K₂ [[1, 0, -x], [0, 1, -y]] R`` with ``(x, y)`` the normalised
        coordinates of ``px`` (the classic IBVS interaction matrix of a point, for a fixed camera
        and a moving point, translation only)."""
        if depth_m <= 0:
            raise CalibrationError(f"depth must be positive, got {depth_m}")
        fx, fy = self.K[0, 0], self.K[1, 1]
        skew = self.K[0, 1]
        xn = np.linalg.solve(self.K, np.array([px[0], px[1], 1.0]))
        L = np.array([[1.0, 0.0, -xn[0]], [0.0, 1.0, -xn[1]]]) / depth_m
        K2 = np.array([[fx, skew], [0.0, fy]])
        return K2 @ L @ self.R

    def projection_matrix(self) -> np.ndarray:
        """The 3×4 matrix ``K [R | t]``."""
        return self.K @ np.hstack([self.R, self.t[:, None]])


def configured_camera(c: CameraConfig) -> PinholeCamera:
    """The pinhole camera a :class:`~services.servo.config.CameraConfig` describes."""
    return PinholeCamera.look_at(fx_px=c.fx_px, fy_px=c.fy_px, cx_px=c.cx_px, cy_px=c.cy_px,
                                 position_m=np.array(c.position_m, float), target_m=np.array(c.look_at_m, float))


def calibrate_dlt(points_m: np.ndarray, pixels: np.ndarray) -> PinholeCamera:
    """Estimate a pinhole camera from ≥ 6 world points (N, 3) and their pixels (N, 2) by the
    normalised direct linear transform, then RQ-decompose into ``K``, ``R``, ``t``.

    Raises :class:`CalibrationError` for too few or degenerate (e.g. coplanar) points.
    """
    X = np.asarray(points_m, float)
    x = np.asarray(pixels, float)
    if X.ndim != 2 or X.shape[1] != 3 or x.shape != (X.shape[0], 2) or X.shape[0] < 6:
        raise CalibrationError("DLT needs at least 6 point/pixel pairs")
    # Hartley normalisation
    mX, sX = X.mean(0), np.sqrt(3) / max(np.linalg.norm(X - X.mean(0), axis=1).mean(), 1e-12)
    mx, sx = x.mean(0), np.sqrt(2) / max(np.linalg.norm(x - x.mean(0), axis=1).mean(), 1e-12)
    T3 = np.diag([sX, sX, sX, 1.0])
    T3[:3, 3] = -sX * mX
    T2 = np.diag([sx, sx, 1.0])
    T2[:2, 2] = -sx * mx
    Xh = (T3 @ np.hstack([X, np.ones((len(X), 1))]).T).T
    xh = (T2 @ np.hstack([x, np.ones((len(x), 1))]).T).T
    rows = []
    for Xi, (u, v, _) in zip(Xh, xh, strict=True):
        rows.append(np.concatenate([np.zeros(4), -Xi, v * Xi]))
        rows.append(np.concatenate([Xi, np.zeros(4), -u * Xi]))
    A = np.asarray(rows)
    _, sv, Vt = np.linalg.svd(A)
    if sv[-2] < 1e-9 * sv[0]:
        raise CalibrationError("DLT is degenerate (points coplanar or collinear?)")
    P = np.linalg.inv(T2) @ Vt[-1].reshape(3, 4) @ T3
    M = P[:, :3]
    if np.linalg.det(M) < 0:
        P, M = -P, -M
    # RQ decomposition of M = K R
    K, R = _rq(M)
    signs = np.diag(np.sign(np.diag(K)))
    K, R = K @ signs, signs @ R
    t = np.linalg.solve(K, P[:, 3])
    scale = K[2, 2]
    K = K / scale
    if np.linalg.det(R) < 0:  # cannot happen with det(M) > 0, kept as a guard
        raise CalibrationError("DLT gave a left-handed rotation")
    cam = PinholeCamera(K, R, t / 1.0)
    if np.median(cam.depth_m(X)) <= 0:
        raise CalibrationError("DLT put the points behind the camera")
    return cam


def _rq(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RQ decomposition ``M = K R`` (K upper triangular, R orthogonal)."""
    P = np.flipud(np.eye(3))
    Q, Rm = np.linalg.qr((P @ M).T)
    K = P @ Rm.T @ P
    R = P @ Q.T
    return K, R
