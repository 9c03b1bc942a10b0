"""The light centre on the tissue surface rather than in the image.

The seed takes the light's centre as the centre of mass of its segmented area in the image. Under
perspective that is not the image of the spot's centre: the near half of a projected disc is the
larger, so the image centroid lies a little towards the camera (+v on this scene camera; +0.2…+0.4
px on the twin, docs/perception.md). :class:`SurfacePlane` maps the mask onto a horizontal plane
through the tissue with the scene camera's calibration, takes the centroid there (each pixel
weighted by the area it covers on the plane) and projects it back.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import ConfigError


@dataclass
class SurfacePlane:
    """Homography ``H`` (3×3) from a horizontal world plane (x, y in m, homogeneous) to scene
    pixels, and its inverse ``G``."""

    H: np.ndarray
    G: np.ndarray

    @classmethod
    def from_camera(cls, K: np.ndarray, R: np.ndarray, t: np.ndarray, z_m: float) -> SurfacePlane:
        """The plane ``z = z_m`` (world, m) seen by the pinhole camera ``u ~ K (R X + t)``."""
        R = np.asarray(R, float)
        H = np.asarray(K, float) @ np.column_stack([R[:, 0], R[:, 1], z_m * R[:, 2] + np.asarray(t, float)])
        return cls(H, np.linalg.inv(H))

    @classmethod
    def load(cls, path: str | Path, z_m: float) -> SurfacePlane:
        """From a calibration file holding the scene camera's ``m_K``, ``m_R``, ``m_t`` (the
        analytic Jacobian's model, ``models/jacobian/analytic.npz``)."""
        try:
            with np.load(path) as f:
                return cls.from_camera(f["m_K"], f["m_R"], f["m_t"], z_m)
        except (OSError, KeyError, ValueError) as exc:
            raise ConfigError(f"scene camera calibration {path}: {exc}") from exc

    def to_plane(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) → plane points (N, 2) m and the plane area (m² per px²) at each."""
        q = np.column_stack([uv, np.ones(len(uv))]) @ self.G.T
        w = q[:, 2]
        return q[:, :2] / w[:, None], np.abs(np.linalg.det(self.G)) / np.abs(w) ** 3

    def to_image(self, xy: np.ndarray) -> np.ndarray:
        """Plane points (N, 2) m → pixels (N, 2)."""
        p = np.column_stack([xy, np.ones(len(xy))]) @ self.H.T
        return p[:, :2] / p[:, 2:3]

    def centroid_px(self, mask: np.ndarray, origin_xy: tuple[int, int]) -> tuple[float, float] | None:
        """Image of the plane centroid of ``mask`` (bool, its pixel (0, 0) at ``origin_xy`` in the
        frame); None for an empty mask."""
        v, u = np.nonzero(mask)
        if len(u) == 0:
            return None
        xy, area = self.to_plane(np.column_stack([u + origin_xy[0], v + origin_xy[1]]).astype(float))
        c = (xy * area[:, None]).sum(axis=0) / area.sum()
        (uc, vc), = self.to_image(c[None, :])
        return float(uc), float(vc)
