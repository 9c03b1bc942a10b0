"""The probe's reflectance in contact for one pair of optical coefficients (``drs spectro reflectance``).

``fibre_averaged_r_mm2``: the Monte Carlo reflectance per unit area (all exit angles, into the
probe face, before any collection factor) averaged over the source–detector point pairs of the
two fibre faces. ``collected_fraction``: the part of the source power that enters the detector
fibre within its NA, ``A_f <R_NA>``. The diffusion model's value of the first (Farrell 1992, the
tissue against air as it assumes) is given beside it for comparison only.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from . import optics
from .config import ProbeConfig
from .mc_table import DEFAULT_TABLE_PATH, load_table, pair_distance_quantiles


def contact_reflectance(mua_mm: float, musp_mm: float, *, core_diameter_mm: float | None = None,
                        sds_mm: float | None = None, probe: ProbeConfig | None = None,
                        table_path: str | None = None) -> dict[str, Any]:
    """Fibre-averaged reflectance and collected fraction in contact (see the module docstring).

    ``mua_mm``, ``musp_mm``: absorption and reduced scattering, mm⁻¹ (> 0); geometry from
    ``probe`` (default :class:`ProbeConfig`) unless ``core_diameter_mm`` / ``sds_mm`` are given.
    """
    if not (mua_mm > 0.0 and musp_mm > 0.0 and math.isfinite(mua_mm) and math.isfinite(musp_mm)):
        raise ValueError(f"need finite mu_a > 0 and mu_s' > 0 (got {mua_mm}, {musp_mm} /mm)")
    cfg = probe or ProbeConfig()
    radius = 0.5 * core_diameter_mm if core_diameter_mm is not None else cfg.fibre_core_radius_mm
    sds = sds_mm if sds_mm is not None else cfg.source_detector_mm
    if not (radius > 0.0 and sds >= 2.0 * radius):
        raise ValueError(f"need core diameter > 0 and fibres not overlapping (diameter {2 * radius}, sds {sds} mm)")
    table = load_table(table_path or cfg.table_path or str(DEFAULT_TABLE_PATH))
    rho = pair_distance_quantiles(radius, sds, points=cfg.points_per_fibre, quantiles=cfg.pair_quantiles)
    mua, musp = np.array([mua_mm]), np.array([musp_mm])
    r_all = float(table.mean_reflectance_mm2("contact", rho, mua, musp)[0])
    r_na = float(table.mean_reflectance_mm2("contact", rho, mua, musp, na=True)[0])
    area = math.pi * radius**2
    contact = table.meta["boundaries"]["contact"]
    return {
        "mua_mm": mua_mm, "musp_mm": musp_mm, "core_diameter_mm": 2.0 * radius, "sds_mm": sds,
        "na": table.na, "n_tissue": table.meta["n_tissue"], "n_probe_face": contact["settings"]["n_out"],
        "g": table.meta["g"],
        "fibre_averaged_r_mm2": r_all,
        "fibre_averaged_r_mm2_rel_sem_max": float(table.mean_relative_sem("contact", rho, mua, musp)[0]),
        "collected_fraction": area * r_na,
        "collected_fraction_rel_sem_max": float(table.mean_relative_sem("contact", rho, mua, musp, na=True)[0]),
        "farrell_r_mm2_air_boundary": float(optics.farrell_reflectance(rho, mua, musp, table.meta["n_tissue"])
                                            .mean(0)[0]),
        "table": {"photons": contact["photons"], "batches": contact["batches"], "format": table.meta["format"]},
    }
