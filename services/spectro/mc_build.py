"""Build the Monte Carlo reflectance table of the probe (white Monte Carlo with MCX-CL).

Only ``drs spectro build-lut``, the Monte Carlo tests and the accuracy benchmark use this module;
the spectrometer itself reads the shipped table with numpy alone (:mod:`services.spectro.mc_table`).

Method (white Monte Carlo, e.g. Kienle & Patterson 1996; Palmer & Ramanujam 2006): one
photon-transport run per boundary condition with **no absorption** in a semi-infinite,
homogeneous medium (tissue index ``n_tissue``, Henyey–Greenstein ``g``), in **scaled units**
where the reduced scattering coefficient is 1 (lengths in transport mean free paths
``1/mu_s'``). Every photon leaving the surface is kept with its exit distance from the source
axis ``rho*``, its path length ``L*`` and its exit direction (in the medium outside, after
refraction). Absorption is applied per photon, ``exp(-mu_a* L*)``, on a grid of ``mu_a* =
mu_a / mu_s'``; reflectance per unit area per annulus is tabulated as ``R*(rho*, mu_a*)`` for all
exit angles and for the photons within the fibre's NA (``n_out sin(theta_out) <= NA``). The
scaling relations give any ``mu_s'`` with ``g`` fixed: ``R(rho; mu_a, mu_s') = mu_s'^2
R*(rho mu_s', mu_a / mu_s')``.

pmcxcl is imported lazily. Its wheel's OpenCL kernel build through POCL needs the system
libstdc++ loaded first (on Debian 12 the build otherwise fails with "'stdint.h' file not
found"); :func:`import_pmcxcl` loads it (``RTLD_GLOBAL``) before the import.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from common.errors import ConfigError

from .mc_table import BOUNDARIES, DEFAULT_TABLE_PATH, TABLE_FORMAT

log = logging.getLogger(__name__)

#: Speed of light in vacuum, mm/s.
C_MM_S = 2.99792458e11

#: Where Debian keeps the system C++ runtime that POCL's kernel compiler needs.
SYSTEM_LIBSTDCXX = "/usr/lib/x86_64-linux-gnu/libstdc++.so.6"


class MonteCarloUnavailable(RuntimeError):
    """pmcxcl (or an OpenCL device for it) is missing; the message names the fix."""


def import_pmcxcl(module: str = "pmcxcl") -> ModuleType:
    """Import ``pmcxcl`` (MCX-CL, OpenCL) or ``pmcx`` (MCX, CUDA), after the system libstdc++."""
    lib = SYSTEM_LIBSTDCXX if Path(SYSTEM_LIBSTDCXX).exists() else ctypes.util.find_library("stdc++")
    if lib:
        ctypes.CDLL(lib, mode=ctypes.RTLD_GLOBAL)
    try:
        return __import__(module)
    except ImportError as exc:
        raise MonteCarloUnavailable(
            f"{module} is not installed: pip install -e '.[mc]' (and the OpenCL runtime: "
            "apt-get install pocl-opencl-icd ocl-icd-libopencl1, see scripts/setup.sh)") from exc


@dataclass(frozen=True)
class McSettings:
    """Settings of one white Monte Carlo run (scaled units: lengths in ``1/mu_s'``).

    ``n_tissue``, ``g``: the medium; ``n_out``: the medium above the surface (probe face or air);
    ``source_half_angle_rad``: uniform cone source along +z (the fibre's NA refracted into the
    tissue); ``box_star``: lateral size of the simulated block (photons leaving it are lost:
    they exit beyond ``rho* = box/2``), ``depth_star`` its depth; ``lmax_star``: longest path
    followed (the time gate); ``voxel_star``: voxel size (the medium is homogeneous, so this only
    sets the cost of voxel crossings).
    """

    n_tissue: float = 1.4
    g: float = 0.9
    n_out: float = 1.46
    source_half_angle_rad: float = math.asin(0.22 / 1.4)
    box_star: float = 40.0
    depth_star: float = 20.0
    lmax_star: float = 200.0
    voxel_star: float = 1.0


@dataclass
class ExitPhotons:
    """Photons that left the surface: ``rho`` and path ``length`` (same unit), ``sin_out`` of
    their exit direction outside, and the count ``launched``."""

    rho: np.ndarray
    length: np.ndarray
    sin_out: np.ndarray
    launched: int


def run_mc(settings: McSettings, n_photons: int, seed: int, *, mu_s_reduced: float = 1.0, mu_a: float = 0.0,
           module: str = "pmcxcl") -> ExitPhotons:
    """One MCX run; lengths in the unit where ``mu_s_reduced`` and ``mu_a`` are given (per unit).

    With the defaults (``mu_s' = 1``, ``mu_a = 0``) this is the white run in scaled units; the
    tests run it at physical ``mu_s'`` and ``mu_a`` (mm) instead, to check the scaling and the
    absorption weighting independently (with ``mu_a > 0`` MCX itself attenuates; the returned
    lengths let the caller weight by ``exp(-mu_a L)``, which is what MCX's weights are).
    """
    pmcx = import_pmcxcl(module)
    unit = settings.voxel_star / mu_s_reduced
    nx = int(round(settings.box_star / settings.voxel_star))
    nz = int(round(settings.depth_star / settings.voxel_star))
    centre = nx / 2.0
    mus = mu_s_reduced / (1.0 - settings.g)
    tend_s = settings.lmax_star / mu_s_reduced * settings.n_tissue / C_MM_S
    cfg: dict[str, Any] = {
        "nphoton": int(n_photons), "vol": np.ones((nx, nx, nz), dtype=np.uint8),
        "prop": np.array([[0.0, 0.0, 1.0, settings.n_out], [mu_a, mus, settings.g, settings.n_tissue]]),
        "srctype": "cone", "srcparam1": [settings.source_half_angle_rad, 0.0, 0.0, 0.0],
        "srcpos": [centre, centre, 0.0], "srcdir": [0.0, 0.0, 1.0], "issrcfrom0": 1,
        "detpos": np.array([[centre, centre, 0.0, centre]]), "savedetflag": "dpxv",
        "maxdetphoton": int(n_photons), "tstart": 0.0, "tend": tend_s, "tstep": tend_s,
        "unitinmm": unit, "isreflect": 1, "issave2pt": 0, "seed": int(seed), "gpuid": 1, "autopilot": 1,
    }
    res = pmcx.run(cfg)
    if "detp" not in res:
        raise MonteCarloUnavailable(f"{module} returned no detected photons (keys {sorted(res)}): "
                                    "is an OpenCL device available (clinfo)?")
    det = np.asarray(res["detp"], dtype=np.float64)
    if det.ndim != 2 or det.shape[0] != 8:
        raise MonteCarloUnavailable(f"unexpected detected-photon array of shape {det.shape}")
    x, y, vz = det[2] - centre, det[3] - centre, det[7]
    return ExitPhotons(rho=np.hypot(x, y) * unit, length=det[1] * unit,
                       sin_out=np.sqrt(np.clip(1.0 - vz * vz, 0.0, 1.0)), launched=int(n_photons))


@dataclass(frozen=True)
class TableGrid:
    """Grid of the table: ``rho*`` bin edges (first bin from 0) and the ``mu_a*`` points."""

    rho_min_star: float = 0.02
    rho_max_star: float = 20.0
    rho_bins: int = 100
    mua_min_star: float = 1e-4
    mua_max_star: float = 10.0
    mua_points: int = 61

    def rho_edges(self) -> np.ndarray:
        """Bin edges of ``rho*``: 0, then log-spaced from ``rho_min_star`` to ``rho_max_star``."""
        return np.concatenate([[0.0], np.geomspace(self.rho_min_star, self.rho_max_star, self.rho_bins)])

    def mua(self) -> np.ndarray:
        """Grid of ``mu_a*`` (log-spaced)."""
        return np.geomspace(self.mua_min_star, self.mua_max_star, self.mua_points)


def tabulate(photons: ExitPhotons, edges: np.ndarray, mua: np.ndarray, na: float, n_out: float
             ) -> tuple[np.ndarray, np.ndarray]:
    """``(R_all, R_na)`` per unit area, shape (bins, len(mua)), in the unit of ``photons``.

    ``R = sum over photons in the annulus of exp(-mu_a L) / (launched * annulus area)``;
    ``R_na`` keeps the photons with ``n_out sin(theta_out) <= NA``.
    """
    nbins = len(edges) - 1
    idx = np.searchsorted(edges, photons.rho, side="right") - 1
    ok = (idx >= 0) & (idx < nbins)
    idx, length, accept = idx[ok], photons.length[ok], (n_out * photons.sin_out[ok] <= na)
    area = math.pi * (edges[1:] ** 2 - edges[:-1] ** 2)
    r_all = np.empty((nbins, len(mua)))
    r_na = np.empty((nbins, len(mua)))
    for j, mu in enumerate(mua):
        w = np.exp(-mu * length)
        r_all[:, j] = np.bincount(idx, weights=w, minlength=nbins)
        r_na[:, j] = np.bincount(idx[accept], weights=w[accept], minlength=nbins)
    norm = photons.launched * area[:, None]
    return r_all / norm, r_na / norm


@dataclass
class BuildSpec:
    """What ``drs spectro build-lut`` runs: photons per boundary, batches, NA, seed."""

    photons: dict[str, int] = field(default_factory=lambda: {"contact": 1_500_000, "air": 500_000})
    batches: int = 10
    na: float = 0.22
    n_tissue: float = 1.4
    g: float = 0.9
    n_probe_face: float = 1.46
    seed: int = 1
    grid: TableGrid = field(default_factory=TableGrid)
    module: str = "pmcxcl"


def boundary_settings(spec: BuildSpec, boundary: str) -> McSettings:
    """The run settings of ``boundary`` (``contact``: the probe face's index; ``air``)."""
    if boundary not in BOUNDARIES:
        raise ConfigError(f"unknown boundary {boundary!r} (want one of {BOUNDARIES})")
    n_out = spec.n_probe_face if boundary == "contact" else 1.0
    return McSettings(n_tissue=spec.n_tissue, g=spec.g, n_out=n_out,
                      source_half_angle_rad=math.asin(spec.na / spec.n_tissue))


def build_table(spec: BuildSpec, out: Path = DEFAULT_TABLE_PATH,
                progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the white Monte Carlo for each boundary, tabulate, write ``out`` (.npz); the metadata.

    Each boundary's photons are split in ``spec.batches`` independent runs (seeds
    ``seed + k``); the table is their mean and ``*_sem`` the standard error of that mean.
    """
    say = progress or log.info
    edges, mua = spec.grid.rho_edges(), spec.grid.mua()
    arrays: dict[str, np.ndarray] = {"rho_edges_star": edges, "mua_star": mua}
    meta: dict[str, Any] = {"format": TABLE_FORMAT, "method": "white Monte Carlo (mu_a = 0), scaled units "
                            "(mu_s' = 1), absorption exp(-mu_a* L*) per photon, R(rho) = mu_s'^2 R*(rho mu_s', "
                            "mu_a / mu_s')", "na": spec.na, "n_tissue": spec.n_tissue, "g": spec.g,
                            "phase_function": "Henyey-Greenstein", "grid": asdict(spec.grid),
                            "module": spec.module, "boundaries": {}}
    pmcx = import_pmcxcl(spec.module)
    meta["module_version"] = getattr(pmcx, "__version__", "?")
    t_all = time.perf_counter()
    for boundary, n_total in spec.photons.items():
        settings = boundary_settings(spec, boundary)
        per_batch = int(math.ceil(n_total / spec.batches))
        parts_all, parts_na = [], []
        t0 = time.perf_counter()
        for k in range(spec.batches):
            tb = time.perf_counter()
            photons = run_mc(settings, per_batch, spec.seed + k + (1000 if boundary == "air" else 0),
                             module=spec.module)
            r_all, r_na = tabulate(photons, edges, mua, spec.na, settings.n_out)
            parts_all.append(r_all)
            parts_na.append(r_na)
            say(f"{boundary}: batch {k + 1}/{spec.batches}, {per_batch} photons, {len(photons.rho)} exits, "
                f"{time.perf_counter() - tb:.1f} s")
        seconds = time.perf_counter() - t0
        for name, parts in (("r_all", parts_all), ("r_na", parts_na)):
            stack = np.stack(parts)
            arrays[f"{boundary}_{name}"] = stack.mean(0)
            arrays[f"{boundary}_{name}_sem"] = stack.std(0, ddof=1) / math.sqrt(len(parts))
        meta["boundaries"][boundary] = {"photons": per_batch * spec.batches, "batches": spec.batches,
                                        "seconds": round(seconds, 1), "settings": asdict(settings)}
    meta["seconds"] = round(time.perf_counter() - t_all, 1)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp.npz")
    payload: dict[str, Any] = {k: v.astype(np.float32) if "r_" in k else v for k, v in arrays.items()}
    payload["meta"] = np.array(json.dumps(meta, sort_keys=True))
    np.savez_compressed(tmp, **payload)
    tmp.replace(out)
    return meta


@dataclass
class FreshEstimate:
    """Fibre-averaged reflectance (mm⁻²) from a fresh run, all exit angles and within the NA,
    per ``mu_a`` (arrays), with standard errors from the per-photon spread."""

    mua_mm: np.ndarray
    r_all: np.ndarray
    r_all_sem: np.ndarray
    r_na: np.ndarray
    r_na_sem: np.ndarray
    photons: int
    seconds: float


def _arc_fraction(r: np.ndarray, dist: np.ndarray, radius: float) -> np.ndarray:
    """Fraction of the circle of radius ``r`` around a point ``dist`` from a disc's centre that lies
    in the disc (of ``radius``)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        c = (r * r + dist * dist - radius * radius) / (2.0 * r * dist)
    c = np.where(r > 0, c, np.where(dist < radius, -1.0, 1.0))
    return np.arccos(np.clip(c, -1.0, 1.0)) / math.pi


def fresh_fibre_average(mua_mm: np.ndarray, musp_mm: float, radius_mm: float, sds_mm: float, n_photons: int,
                        seed: int, settings: McSettings, na: float, *, module: str = "pmcxcl") -> FreshEstimate:
    """Fresh Monte Carlo of the two-fibre probe at physical ``musp_mm``, independent of the table.

    One run without absorption at the physical ``mu_s'`` (no scaling), then for each exit photon a
    random point of the source face and the exact fraction of its exit circle (rotation around
    the launch point) that falls on the detector face: an unbiased estimate of the reflectance
    averaged over the two faces, with no binning, interpolation or pair quadrature; absorption
    weights ``exp(-mu_a L)`` per photon (MCX's own weights), per value of ``mua_mm``.
    """
    t0 = time.perf_counter()
    photons = run_mc(settings, n_photons, seed, mu_s_reduced=musp_mm, module=module)
    rng = np.random.default_rng(seed)
    n_exit = len(photons.rho)
    r_s = radius_mm * np.sqrt(rng.uniform(size=n_exit))
    phi = rng.uniform(0.0, 2.0 * math.pi, size=n_exit)
    dist = np.hypot(sds_mm - r_s * np.cos(phi), r_s * np.sin(phi))
    frac = _arc_fraction(photons.rho, dist, radius_mm) / (math.pi * radius_mm**2)
    accept = settings.n_out * photons.sin_out <= na
    mua = np.atleast_1d(np.asarray(mua_mm, dtype=np.float64))
    out = {k: np.empty(len(mua)) for k in ("r_all", "r_all_sem", "r_na", "r_na_sem")}
    n = photons.launched
    for j, mu in enumerate(mua):
        x = frac * np.exp(-mu * photons.length)
        for name, xs in (("r_all", x), ("r_na", x * accept)):
            mean = xs.sum() / n
            out[name][j] = mean
            out[f"{name}_sem"][j] = math.sqrt(max((xs * xs).sum() / n - mean * mean, 0.0) / n)
    return FreshEstimate(mua_mm=mua, photons=n, seconds=time.perf_counter() - t0, **out)
