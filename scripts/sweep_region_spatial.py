"""How well the hand-held sweeps sample where the campaign's lines lie, by position alone: the
spectral angle (degrees) between the mean fingerprints of spectro's simulated spectrometer at one
steady depth (0.3 mm pressed in) at points every 1.5 mm along the campaign's planned lines
(``drs eval``'s seed 0 and counts) and along the five sweeps of ``plan_sweeps``, for each sweep
region half-size given. No twin, no services.

Usage: ``python scripts/sweep_region_spatial.py [--half-mm 20 25]`` (about 20 s on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from spectra_rmse_sensitivity import TRIALS, Probe  # noqa: E402

from drs_scan.trials import SweepConfig, TrialConfig, plan_sweeps, plan_trials  # noqa: E402
from services.spectro.analysis import spectral_angle_deg  # noqa: E402

DEPTH_MM = 0.3
STEP_M = 0.0015


def points_along(path: list[tuple[float, float]], step_m: float = STEP_M) -> list[np.ndarray]:
    """Points every ``step_m`` along a polyline (sample frame, m)."""
    out: list[np.ndarray] = []
    for a, b in zip(path[:-1], path[1:], strict=True):
        pa, pb = np.asarray(a), np.asarray(b)
        n = max(int(np.linalg.norm(pb - pa) / step_m), 1)
        out += [pa + (pb - pa) * t for t in np.linspace(0.0, 1.0, n, endpoint=False)]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--half-mm", type=float, nargs="+", default=[20.0, 25.0], help="sweep region half-sizes")
    args = ap.parse_args()
    probe = Probe()
    out: dict[str, dict[str, float]] = {}
    for sample, n in TRIALS.items():
        lines = [pt for p in plan_trials(sample, (0.0, 0.0), TrialConfig(trials=n, seed=0))
                 for pt in points_along([p.start_xy_m, p.end_xy_m])]
        auto = probe.mean_fingerprint_at(sample, np.asarray(lines) * 1e3, DEPTH_MM)
        out[sample] = {}
        for half in args.half_mm:
            sweeps = [pt for path in plan_sweeps((0.0, 0.0), 5, SweepConfig(region_half_mm=half))
                      for pt in points_along(path)]
            angle = spectral_angle_deg(probe.mean_fingerprint_at(sample, np.asarray(sweeps) * 1e3, DEPTH_MM), auto)
            out[sample][f"half_{half:g}_mm"] = round(angle, 3)
    print(json.dumps({"command": "python scripts/sweep_region_spatial.py " + " ".join(sys.argv[1:]),
                      "depth_mm": DEPTH_MM, "angle_deg": out}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
