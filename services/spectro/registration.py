"""Registration of a spectrum: where it was taken, in the robot frame, the scene image and the
sample frame, each with an uncertainty.

Only what a real system has is used: the tip position from the robot's kinematics, the scene
camera calibrated from tip positions and detected tip pixels (``drs jacobian fit --method
analytic`` writes its ``K``, ``R``, ``t``), and the cell description (which sample lies where,
:class:`~services.spectro.config.RegistrationConfig`). Never simulation truth.

Frames: robot (world) frame x forward, y left, z up (m); scene pixels u right, v down; sample
frame: origin at the sample's centre, world axes, mm.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import ConfigError

from .config import RegistrationConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Registered:
    """One spectrum's registration. Empty lists where a frame is unknown."""

    tip_px: list[float]
    tip_px_sigma: float
    sample_frame: str
    surface_xy_mm: list[float]
    surface_sigma_mm: float


@dataclass(frozen=True)
class SceneCamera:
    """A pinhole camera ``u ~ K (R x + t)`` (world in m → pixels)."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray

    @classmethod
    def load(cls, path: str | Path) -> SceneCamera:
        """Read ``K``, ``R``, ``t`` from an ``.npz``: a calibrated analytic Jacobian model as
        ``drs jacobian fit`` stores it (``m_K``, ``m_R``, ``m_t``), or plain ``K``, ``R``, ``t``."""
        try:
            with np.load(path) as a:
                pre = "m_" if "m_K" in a.files else ""
                return cls(*(np.asarray(a[pre + k], float) for k in ("K", "R", "t")))
        except (OSError, KeyError, ValueError) as exc:
            raise ConfigError(f"cannot read a scene camera (K, R, t) from {path}: {exc}") from exc

    def project(self, points_m: np.ndarray) -> np.ndarray:
        """World points (N, 3) → pixels (N, 2); NaN behind the camera."""
        pc = np.atleast_2d(np.asarray(points_m, float)) @ self.R.T + self.t
        uvw = pc @ self.K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            px = uvw[:, :2] / uvw[:, 2:3]
        px[pc[:, 2] <= 0] = np.nan
        return px

    def jacobian(self, point_m: np.ndarray) -> np.ndarray:
        """d(pixel)/d(world point), (2, 3), at ``point_m``."""
        pc = self.R @ np.asarray(point_m, float) + self.t
        x, y, z = pc
        fx, s, cx = self.K[0]
        fy = self.K[1, 1]
        d_norm = np.array([[1 / z, 0, -x / z**2], [0, 1 / z, -y / z**2]])
        return np.array([[fx, s], [0.0, fy]]) @ d_norm @ self.R


class Registrar:
    """Registers tip positions with the configured camera and cell description."""

    def __init__(self, cfg: RegistrationConfig, camera: SceneCamera | None = None) -> None:
        self.cfg = cfg
        self.camera = camera
        if camera is None and cfg.enabled and cfg.camera_model_path:
            if Path(cfg.camera_model_path).is_file():
                self.camera = SceneCamera.load(cfg.camera_model_path)
            else:
                log.error("registration: no scene camera model at %s: spectra carry no pixel",
                          cfg.camera_model_path)
        for sid, spec in cfg.samples.items():
            if len(spec) != 3 or spec[2] <= 0:
                raise ConfigError(f"registration.samples.{sid}: want [centre_x_m, centre_y_m, half_size_m > 0]")

    def sample_of(self, tip_m: list[float]) -> str:
        """The cell-description sample under the tip ("" if none)."""
        x, y = tip_m[0], tip_m[1]
        for sid, (cx, cy, half) in self.cfg.samples.items():
            if abs(x - cx) <= half and abs(y - cy) <= half:
                return sid
        return ""

    def register(self, tip_m: list[float]) -> Registered:
        """Pixel and sample-frame point of a tip position (robot frame, m)."""
        if not self.cfg.enabled or len(tip_m) != 3 or not all(math.isfinite(v) for v in tip_m):
            return Registered([], 0.0, "", [], 0.0)
        tip_px: list[float] = []
        px_sigma = 0.0
        if self.camera is not None:
            px = self.camera.project(np.asarray(tip_m))[0]
            if np.all(np.isfinite(px)):
                tip_px = [float(px[0]), float(px[1])]
                j = self.camera.jacobian(np.asarray(tip_m))
                tip_var_px2 = float(np.linalg.eigvalsh(j @ j.T).max()) * (self.cfg.tip_sigma_mm * 1e-3) ** 2
                px_sigma = math.sqrt(tip_var_px2 + self.cfg.camera_sigma_px**2)
        sid = self.sample_of(tip_m)
        if not sid:
            return Registered(tip_px, px_sigma, "", [], 0.0)
        cx, cy, _ = self.cfg.samples[sid]
        xy = [(tip_m[0] - cx) * 1000.0, (tip_m[1] - cy) * 1000.0]
        sigma = math.hypot(self.cfg.tip_sigma_mm, self.cfg.placement_sigma_mm)
        return Registered(tip_px, px_sigma, sid, xy, sigma)
