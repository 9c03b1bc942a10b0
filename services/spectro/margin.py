"""The margin scene: a tumour-like inclusion inside one sample, with a known curved boundary.

The inclusion has tumour-like optics (**assumption**, after the ranges of Jacques 2013 and
REFERENCE.md): about 2.5× the host liver's blood volume, better oxygenated (perfused), and
twice its reduced scattering with a steeper power law (denser cells). Its boundary is a smooth
closed curve in the sample frame (mm, origin at the sample centre, world axes):
``r(theta) = R (1 + sum_k a_k cos(k theta + phase_k))`` around ``centre_mm``.

The inclusion lies under an unchanged surface: the twin's cameras do not see it (the texture is
the host's), only the spectra do. This module is the scene's truth: the sim spectrometer and the
evaluation use it; the map (``drs map``) never does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import optics
from .config import MarginConfig

TUMOUR_ID = "tumour"
"""Class name of the inclusion's tissue (classifier label, tissue id of the sim)."""

#: Tumour-like tissue (**assumption**): BVF 10 % (host liver 4 %), StO2 0.45, mu_s' a = 18 cm⁻¹
#: (host 9), b = 1.1 (host 0.617); variation and pressure response as the liver's.
TUMOUR = optics.TissueModel(
    name=TUMOUR_ID, scatter_a_cm=18.0, scatter_b=1.1, bvf=0.10, sto2=0.45, water=0.75, mu_a_bg_cm=0.4,
    variation=optics.Variation(corr_len_mm=4.0, blood_rel=0.15, sto2_abs=0.05, scatter_a_rel=0.06,
                               scatter_b_rel=0.04),
    pressure=optics.PressureResponse(blood_drop=0.4, scatter_rise=0.12, tau_press_s=2.0, tau_release_s=4.0),
)


@dataclass(frozen=True)
class Inclusion:
    """The closed boundary of the inclusion in the sample frame (mm)."""

    sample_id: str
    centre_mm: tuple[float, float]
    radius_mm: float
    harmonics: tuple[tuple[float, float, float], ...]

    @classmethod
    def from_config(cls, cfg: MarginConfig) -> Inclusion:
        """The inclusion a :class:`MarginConfig` describes."""
        cx, cy = (float(v) for v in cfg.centre_mm)
        harm = tuple((float(k), float(a), float(p)) for k, a, p in cfg.harmonics)
        return cls(cfg.sample_id, (cx, cy), float(cfg.radius_mm), harm)

    def radius_at(self, theta_rad: np.ndarray) -> np.ndarray:
        """Boundary radius (mm) at polar angle ``theta_rad`` around the centre."""
        th = np.asarray(theta_rad, dtype=float)
        r = np.ones_like(th)
        for k, a, phase in self.harmonics:
            r = r + a * np.cos(k * th + phase)
        return self.radius_mm * r

    def inside(self, xy_mm: np.ndarray) -> np.ndarray:
        """bool per point (N, 2) or (2,): inside the inclusion."""
        p = np.atleast_2d(np.asarray(xy_mm, dtype=float))
        d = p - np.asarray(self.centre_mm)
        out = np.hypot(d[:, 0], d[:, 1]) < self.radius_at(np.arctan2(d[:, 1], d[:, 0]))
        return out[0] if np.ndim(xy_mm) == 1 else out

    def polyline_mm(self, n: int = 2048) -> np.ndarray:
        """The boundary as a closed polyline (n + 1, 2) in the sample frame (mm)."""
        th = np.linspace(0.0, 2.0 * math.pi, n + 1)
        r = self.radius_at(th)
        return np.stack([self.centre_mm[0] + r * np.cos(th), self.centre_mm[1] + r * np.sin(th)], axis=1)

    def distance_mm(self, xy_mm: np.ndarray, n: int = 4096) -> np.ndarray:
        """Unsigned distance (mm) from each point (N, 2) to the boundary (dense polyline)."""
        p = np.atleast_2d(np.asarray(xy_mm, dtype=float))
        return polyline_distance_mm(p, self.polyline_mm(n))

    def signed_distance_mm(self, xy_mm: np.ndarray) -> np.ndarray:
        """Distance to the boundary, negative inside the inclusion (mm)."""
        p = np.atleast_2d(np.asarray(xy_mm, dtype=float))
        d = self.distance_mm(p)
        return np.where(self.inside(p), -d, d)


def polyline_distance_mm(points: np.ndarray, line: np.ndarray, chunk: int = 2048) -> np.ndarray:
    """Distance from each point (N, 2) to the segments of a polyline (M, 2), same units."""
    a, b = line[:-1], line[1:]
    ab = b - a
    len2 = np.maximum((ab**2).sum(1), 1e-18)
    out = np.empty(len(points))
    for i in range(0, len(points), chunk):
        p = points[i:i + chunk, None, :]
        t = np.clip(((p - a[None]) * ab[None]).sum(-1) / len2[None], 0.0, 1.0)
        proj = a[None] + t[..., None] * ab[None]
        out[i:i + chunk] = np.sqrt(((p - proj) ** 2).sum(-1)).min(1)
    return out


def tissue_at(inclusion: Inclusion | None, sample_id: str, xy_mm: tuple[float, float]) -> str:
    """The tissue id under the probe: ``tumour`` inside the inclusion, else ``sample_id``."""
    if inclusion is not None and sample_id == inclusion.sample_id and bool(inclusion.inside(np.asarray(xy_mm))):
        return TUMOUR_ID
    return sample_id
