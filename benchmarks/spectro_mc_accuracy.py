"""The shipped Monte Carlo table against fresh Monte Carlo runs at the probe's geometry (the
issue's must-reach), and the diffusion model beside both.

For each mu_s' a fresh pmcxcl run at the physical mu_s' (no scaling; random source point per
photon and the exact share of its exit circle on the detector face, no binning) gives the
fibre-averaged reflectance for every mu_a at once (absorption per path length). Printed as
JSON: per mu_s' and mu_a the ratio ``R(mu_a) / R(mu_a 0.005)`` of table and fresh run and
their quotient, the contrast ``R(0.5) / R(0.02)`` likewise, for all exit angles (``all``)
and within the NA (``na``), with the fresh run's relative standard errors; the same quotients
for Farrell's diffusion model (tissue against air, as the issue's check).

``python benchmarks/spectro_mc_accuracy.py [--photons 400000] [--musp 0.5 1 2 3] [--json FILE]``
(needs the ``mc`` extra: pmcxcl and POCL).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

MUA = [0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0]


def run(photons: int, musps: list[float], seed: int) -> dict:
    from services.spectro import optics
    from services.spectro.mc_build import BuildSpec, boundary_settings, fresh_fibre_average
    from services.spectro.mc_table import ReflectanceTable, pair_distance_quantiles

    table = ReflectanceTable.load()
    settings = boundary_settings(BuildSpec(), "contact")
    rho = pair_distance_quantiles(0.2, 1.0)
    mua = np.array(MUA)
    i_ref, i_lo, i_hi = MUA.index(0.005), MUA.index(0.02), MUA.index(0.5)
    rows, worst = [], {"all": 0.0, "na": 0.0}
    t0 = time.perf_counter()
    for k, musp in enumerate(musps):
        fresh = fresh_fibre_average(mua, musp, 0.2, 1.0, photons, seed + k, settings, table.na)
        ms = np.full_like(mua, musp)
        row: dict = {"musp_mm": musp, "photons": photons, "seconds": round(fresh.seconds, 1)}
        for kind, got, err in (("all", fresh.r_all, fresh.r_all_sem), ("na", fresh.r_na, fresh.r_na_sem)):
            want = table.mean_reflectance_mm2("contact", rho, mua, ms, na=kind == "na")
            q_ratio = (want / want[i_ref]) / (got / got[i_ref])
            q_contrast = (want[i_hi] / want[i_lo]) / (got[i_hi] / got[i_lo])
            row[kind] = {
                "table_over_fresh": [round(float(x), 4) for x in want / got],
                "ratio_table_over_fresh": [round(float(x), 4) for x in q_ratio],
                "contrast_table_over_fresh": round(float(q_contrast), 4),
                "fresh_rel_sem": [round(float(x), 4) for x in err / got],
            }
            worst[kind] = max(worst[kind], float(np.abs(q_ratio - 1).max()), abs(float(q_contrast) - 1))
        far = optics.farrell_reflectance(rho, mua, ms, 1.4).mean(0)
        got = fresh.r_all
        row["farrell_air"] = {
            "ratio_over_fresh_contact": [round(float(x), 4) for x in (far / far[i_ref]) / (got / got[i_ref])],
            "contrast_over_fresh_contact": round(float((far[i_hi] / far[i_lo]) / (got[i_hi] / got[i_lo])), 4),
        }
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    return {"mua_mm": MUA, "geometry": {"core_diameter_mm": 0.4, "sds_mm": 1.0, "na": table.na,
                                        "n_tissue": 1.4, "n_probe_face": settings.n_out, "g": 0.9},
            "table_photons": table.meta["boundaries"]["contact"]["photons"], "rows": rows,
            "worst_deviation": {k: round(v, 4) for k, v in worst.items()},
            "seconds": round(time.perf_counter() - t0, 1), "machine": "2-core VM, shared (load varies)"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--photons", type=int, default=400_000)
    ap.add_argument("--musp", type=float, nargs="+", default=[0.5, 1.0, 2.0, 3.0])
    ap.add_argument("--seed", type=int, default=7001)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    out = run(args.photons, args.musp, args.seed)
    text = json.dumps(out, indent=2)
    if args.json:
        Path(args.json).write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
