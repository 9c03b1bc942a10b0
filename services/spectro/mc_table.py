"""The probe's diffuse reflectance from the shipped Monte Carlo table (numpy only).

The table (``services/spectro/data/mc_reflectance.npz``, built by ``drs spectro build-lut``, see
:mod:`services.spectro.mc_build`) holds the white Monte Carlo reflectance per unit area of a
semi-infinite medium in scaled units, ``R*(rho*, mu_a*)`` with ``rho* = rho mu_s'`` and ``mu_a* =
mu_a / mu_s'``, for two boundaries: ``contact`` (tissue against the probe face) and ``air`` (an
air gap), each for all exit angles (``r_all``) and for the light within the fibre's NA
(``r_na``). The scaling relations give

    ``R(rho; mu_a, mu_s') = mu_s'^2 R*(rho mu_s', mu_a / mu_s')``  (mm⁻², ``g`` fixed).

The NA planes are few photons per annulus (2–5 % of the light): their share of all the light,
``R_NA / R_all``, a slow function of ``rho*``, is smoothed along ``log rho*`` (Gaussian kernel of
``NA_SMOOTH_LOG_RHO``, inverse-variance weights) and multiplied back onto ``R_all``, so that the
table's noise does not put wiggles into spectra as ``mu_s'(lambda)`` sweeps across the bins.

Lookup: bilinear in ``(log rho*, log mu_a*)`` of ``log R*`` between bin centres. Beyond
``RHO_TRUSTED_STAR`` (near the simulated block's edge, few photons) the diffusion model
(Farrell 1992) carries the table's last trusted value outward, scaled to match it there.
Units: mm and mm⁻¹; reflectance per unit area in mm⁻².
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import ConfigError

from . import optics

#: Format tag written by the builder and checked on load.
TABLE_FORMAT = "drs-mc-reflectance-1"

#: Boundary conditions in the table: tissue against the probe face, tissue against air.
BOUNDARIES = ("contact", "air")

#: The shipped table.
DEFAULT_TABLE_PATH = Path(__file__).resolve().parent / "data" / "mc_reflectance.npz"

#: Largest ``rho*`` read from the table: further out, with weak absorption, the photons' paths
#: outgrow the simulated block (40 x 40 x 20 transport mean free paths) and the 200-mfp path gate
#: and the table falls short; beyond it the diffusion model (within ~10 % of the table at 6–8)
#: carries the table's value outward.
RHO_TRUSTED_STAR = 8.0

#: Width (natural-log units of ``rho*``) of the smoothing of the NA share (about 3.5 bins).
NA_SMOOTH_LOG_RHO = 0.25

_FLOOR = 1e-30


class TableError(ConfigError):
    """The reflectance table is missing, of another format, or lacks a boundary."""


def sunflower_disc(n: int) -> np.ndarray:
    """``n`` evenly spread points in the unit disc (Vogel's sunflower lattice), (n, 2)."""
    i = np.arange(n) + 0.5
    r = np.sqrt(i / n)
    t = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(t), r * np.sin(t)], axis=1)


def pair_distance_quantiles(radius_mm: float, sds_mm: float, *, points: int = 96, quantiles: int = 48
                            ) -> np.ndarray:
    """Representative source–detector distances (mm) of two equal discs ``sds_mm`` apart.

    All ``points²`` distances between sunflower points of the two discs (radius ``radius_mm``),
    sorted and averaged in ``quantiles`` equal groups: the mean of any smooth ``R(rho)`` over
    the pairs is then the mean over these ``quantiles`` distances, (quantiles,).
    """
    unit = sunflower_disc(points) * radius_mm
    d = np.linalg.norm(unit[:, None, :] - (unit[None, :, :] + np.array([sds_mm, 0.0])), axis=-1).ravel()
    d.sort()
    return d.reshape(quantiles, -1).mean(axis=1)


@dataclass
class _Plane:
    """One boundary's table of ``log R*`` and its standard errors."""

    log_r: np.ndarray      # (bins, mua)
    sem_rel: np.ndarray    # (bins, mua), relative standard error of R*
    n_rel: float           # n_tissue / n_out, for the diffusion extrapolation


class ReflectanceTable:
    """Lookup of the Monte Carlo reflectance ``R(rho; mu_a, mu_s')`` (see the module docstring)."""

    def __init__(self, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
        if meta.get("format") != TABLE_FORMAT:
            raise TableError(f"reflectance table format {meta.get('format')!r}, want {TABLE_FORMAT!r}")
        self.meta = meta
        edges = np.asarray(arrays["rho_edges_star"], dtype=np.float64)
        # bin centres: geometric mean of the edges (the first bin, from 0, at half its edge)
        self.rho_star = np.concatenate([[0.5 * edges[1]], np.sqrt(edges[1:-1] * edges[2:])])
        self.mua_star = np.asarray(arrays["mua_star"], dtype=np.float64)
        self._log_rho = np.log(self.rho_star)
        self._log_mua = np.log(self.mua_star)
        self._trusted = int(np.searchsorted(self.rho_star, RHO_TRUSTED_STAR))
        self._planes: dict[tuple[str, bool], _Plane] = {}
        for boundary, info in meta["boundaries"].items():
            n_rel = meta["n_tissue"] / info["settings"]["n_out"]
            r_all, rel_all = _plane_arrays(arrays, f"{boundary}_r_all")
            r_na, rel_na = _plane_arrays(arrays, f"{boundary}_r_na")
            share, rel_share = _smoothed_share(self._log_rho, r_all, r_na, rel_na)
            self._planes[(boundary, False)] = _Plane(np.log(np.maximum(r_all, _FLOOR)), rel_all, n_rel)
            self._planes[(boundary, True)] = _Plane(np.log(np.maximum(r_all * share, _FLOOR)),
                                                    np.sqrt(rel_all**2 + rel_share**2), n_rel)

    @classmethod
    def load(cls, path: Path | str = DEFAULT_TABLE_PATH) -> ReflectanceTable:
        """Read a table written by :func:`services.spectro.mc_build.build_table`."""
        p = Path(path)
        if not p.exists():
            raise TableError(f"no reflectance table at {p}: build it with `drs spectro build-lut`")
        with np.load(p) as z:
            arrays = {k: z[k] for k in z.files}
        return cls(arrays, json.loads(str(arrays.pop("meta"))))

    @property
    def na(self) -> float:
        """Numerical aperture the ``r_na`` planes were collected with."""
        return float(self.meta["na"])

    def boundaries(self) -> tuple[str, ...]:
        """Boundaries present in the table."""
        return tuple(self.meta["boundaries"])

    def _plane(self, boundary: str, na: bool) -> _Plane:
        try:
            return self._planes[(boundary, na)]
        except KeyError:
            raise TableError(f"reflectance table has no boundary {boundary!r} (has {self.boundaries()})") from None

    def _bilinear(self, grid: np.ndarray, rho_star: np.ndarray, mua_star: np.ndarray) -> np.ndarray:
        """Bilinear interpolation of ``grid`` (bins, mua) at ``(log rho*, log mu_a*)``, ends held."""
        lr = np.clip(np.log(np.maximum(rho_star, 1e-12)), self._log_rho[0], self._log_rho[-1])
        lm = np.clip(np.log(np.maximum(mua_star, 1e-300)), self._log_mua[0], self._log_mua[-1])
        i = np.clip(np.searchsorted(self._log_rho, lr) - 1, 0, len(self._log_rho) - 2)
        j = np.clip(np.searchsorted(self._log_mua, lm) - 1, 0, len(self._log_mua) - 2)
        tr = (lr - self._log_rho[i]) / (self._log_rho[i + 1] - self._log_rho[i])
        tm = (lm - self._log_mua[j]) / (self._log_mua[j + 1] - self._log_mua[j])
        return ((1 - tr) * (1 - tm) * grid[i, j] + tr * (1 - tm) * grid[i + 1, j]
                + (1 - tr) * tm * grid[i, j + 1] + tr * tm * grid[i + 1, j + 1])

    def _columns(self, grid: np.ndarray, rho_star: np.ndarray, mua_star: np.ndarray) -> np.ndarray:
        """As :meth:`_bilinear` for ``rho_star`` (K, L) and one ``mua_star`` per column (L,):
        interpolated along ``mu_a*`` once per column, then along ``rho*`` (the spectra's case)."""
        lm = np.clip(np.log(np.maximum(mua_star, 1e-300)), self._log_mua[0], self._log_mua[-1])
        j = np.clip(np.searchsorted(self._log_mua, lm) - 1, 0, len(self._log_mua) - 2)
        tm = (lm - self._log_mua[j]) / (self._log_mua[j + 1] - self._log_mua[j])
        g = grid[:, j] * (1.0 - tm) + grid[:, j + 1] * tm                     # (bins, L)
        lr = np.clip(np.log(np.maximum(rho_star, 1e-12)), self._log_rho[0], self._log_rho[-1])
        i = np.clip(np.searchsorted(self._log_rho, lr) - 1, 0, len(self._log_rho) - 2)
        tr = (lr - self._log_rho[i]) / (self._log_rho[i + 1] - self._log_rho[i])
        flat = g.ravel()
        idx = i * g.shape[1] + np.arange(g.shape[1])
        return flat[idx] * (1.0 - tr) + flat[idx + g.shape[1]] * tr

    def r_star(self, boundary: str, rho_star: np.ndarray, mua_star: np.ndarray, *, na: bool = False
               ) -> np.ndarray:
        """Scaled reflectance ``R*`` (per unit scaled area) at broadcast ``rho*`` and ``mu_a*``."""
        plane = self._plane(boundary, na)
        rho_star = np.asarray(rho_star, dtype=np.float64)
        mua_star = np.asarray(mua_star, dtype=np.float64)
        if rho_star.ndim == 2 and mua_star.shape == (1, rho_star.shape[1]):
            out = np.exp(self._columns(plane.log_r, rho_star, mua_star[0]))
            mua_star = np.broadcast_to(mua_star, rho_star.shape)
        else:
            rho_star, mua_star = np.broadcast_arrays(rho_star, mua_star)
            out = np.exp(self._bilinear(plane.log_r, rho_star, mua_star))
        far = rho_star > self.rho_star[self._trusted - 1]
        if np.any(far):
            edge = self.rho_star[self._trusted - 1]
            m = mua_star[far]
            at_edge = np.exp(self._bilinear(plane.log_r, np.full_like(m, edge), m))
            out[far] = at_edge * _farrell_ratio(rho_star[far], edge, m, max(plane.n_rel, 1.0))
        return out

    def reflectance_mm2(self, boundary: str, rho_mm: np.ndarray, mu_a_mm: np.ndarray, mu_s_reduced_mm: np.ndarray,
                        *, na: bool = False) -> np.ndarray:
        """``R(rho)`` in mm⁻², (K, L) for ``rho_mm`` (K,) and per-wavelength coefficients (L,) in mm⁻¹.

        ``na``: only the light within the fibre's NA (:attr:`na`), after the boundary.
        """
        mu_sp = np.asarray(mu_s_reduced_mm, dtype=np.float64)[None, :]
        rho = np.asarray(rho_mm, dtype=np.float64)[:, None]
        mua = np.asarray(mu_a_mm, dtype=np.float64)[None, :]
        return mu_sp**2 * self.r_star(boundary, rho * mu_sp, mua / mu_sp, na=na)

    def mean_reflectance_mm2(self, boundary: str, rho_mm: np.ndarray, mu_a_mm: np.ndarray,
                             mu_s_reduced_mm: np.ndarray, *, na: bool = False) -> np.ndarray:
        """Mean of :meth:`reflectance_mm2` over the distances ``rho_mm`` (pair quantiles), (L,)."""
        return self.reflectance_mm2(boundary, rho_mm, mu_a_mm, mu_s_reduced_mm, na=na).mean(axis=0)

    def mean_relative_sem(self, boundary: str, rho_mm: np.ndarray, mu_a_mm: np.ndarray,
                          mu_s_reduced_mm: np.ndarray, *, na: bool = False) -> np.ndarray:
        """Upper bound on the relative standard error of :meth:`mean_reflectance_mm2` (bins taken as
        fully correlated), (L,)."""
        plane = self._plane(boundary, na)
        mu_sp = np.asarray(mu_s_reduced_mm, dtype=np.float64)[None, :]
        rho = np.asarray(rho_mm, dtype=np.float64)[:, None] * mu_sp
        mua = np.asarray(mu_a_mm, dtype=np.float64)[None, :] / mu_sp
        r = self.reflectance_mm2(boundary, rho_mm, mu_a_mm, mu_s_reduced_mm, na=na)
        rel = self._bilinear(np.minimum(plane.sem_rel, 1e3), *np.broadcast_arrays(rho, mua))
        return (rel * r).sum(axis=0) / np.maximum(r.sum(axis=0), _FLOOR)


def _plane_arrays(arrays: dict[str, np.ndarray], name: str) -> tuple[np.ndarray, np.ndarray]:
    """A plane ``R*`` and its relative standard error (inf where no photon arrived)."""
    r = np.asarray(arrays[name], dtype=np.float64)
    sem = np.asarray(arrays[f"{name}_sem"], dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(r > 0, sem / np.maximum(r, _FLOOR), np.inf)
    return r, rel


def _smoothed_share(log_rho: np.ndarray, r_all: np.ndarray, r_na: np.ndarray, rel_na: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """``R_NA / R_all`` smoothed along ``log rho*`` per ``mu_a*`` column, and its relative error."""
    kernel = np.exp(-0.5 * ((log_rho[:, None] - log_rho[None, :]) / NA_SMOOTH_LOG_RHO) ** 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        share = np.where(r_all > 0, r_na / np.maximum(r_all, _FLOOR), 0.0)
        # inverse-variance weights; a bin whose sem is unknown (one batch hit) counts as 50 %
        var = np.where(np.isfinite(rel_na) & (rel_na > 0), rel_na, 0.5) ** 2
        w = np.where(r_na > 0, 1.0 / var, 0.0)
        num = kernel @ (w * share)
        den = kernel @ w
        smooth = np.where(den > 0, num / np.maximum(den, _FLOOR), 0.0)
        rel = np.where(den > 0, np.sqrt((kernel**2) @ w) / np.maximum(den, _FLOOR), np.inf)
    return smooth, rel


def _farrell_ratio(rho_star: np.ndarray, edge_star: float, mua_star: np.ndarray, n_rel: float) -> np.ndarray:
    """``R_Farrell(rho*) / R_Farrell(edge*)`` in scaled units, elementwise."""
    ones = np.ones_like(mua_star)
    r_far = optics.farrell_pointwise(rho_star, mua_star, ones, n_rel)
    r_edge = optics.farrell_pointwise(np.full_like(rho_star, edge_star), mua_star, ones, n_rel)
    return r_far / np.maximum(r_edge, _FLOOR)


@functools.lru_cache(maxsize=4)
def load_table(path: str = str(DEFAULT_TABLE_PATH)) -> ReflectanceTable:
    """The table at ``path``, read once per process."""
    return ReflectanceTable.load(path)
