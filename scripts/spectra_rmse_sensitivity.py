"""How much of Table II's manual-versus-automatic RMSE the campaign's *lines* explain, and how
much a difference of contact depth does: spectra from spectro's simulated spectrometer (no twin,
no services) at 60 points along each line the campaign plans (``drs eval``'s auto trials, seed
0, the seed's counts; the five hand-held passes, seed 1000), every point at a steady contact
depth. Prints JSON: per sample, RMSE ×1e-3 of the mean fingerprints for

- ``same_depth``: auto lines vs manual lines, both 0.3 mm pressed in (the spatial part alone);
- ``manual_at_<d>``: auto lines at 0.3 mm vs manual lines at ``d`` mm;
- ``auto_halves``: the first half of the auto lines vs the second half, same depth.

Usage: ``python scripts/spectra_rmse_sensitivity.py [--points 60]`` (about a minute on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drs_scan.trials import TrialConfig, TrialPlan, plan_trials  # noqa: E402
from services.spectro.config import SimSpectrometerConfig  # noqa: E402
from services.spectro.processing import SpectralProcessor, fingerprint  # noqa: E402
from services.spectro.scenarios import indentation_force_n  # noqa: E402
from services.spectro.sim import SimSpectrometer  # noqa: E402

TRIALS = {"liver_phantom": 12, "stomach_phantom": 10, "rump_steak": 15, "lamb_liver": 25}
AUTO_DEPTH_MM = 0.3


class Probe:
    """Calibrated ``mu_drs`` fingerprints of the simulated spectrometer at steady contact."""

    def __init__(self) -> None:
        self.sim = SimSpectrometer(SimSpectrometerConfig(seed=0))
        self.proc = SpectralProcessor(self.sim.info.wavelength_nm)
        with self.sim.reference_conditions("dark"):
            self.dark = self.sim.read_counts()
        with self.sim.reference_conditions("white"):
            self.white = self.sim.read_counts()

    def mean_fingerprint_at(self, sample: str, xy_mm: np.ndarray, depth_mm: float) -> np.ndarray:
        """Mean fingerprint over the points ``xy_mm`` (N, 2; sample frame, mm), each at a steady
        ``depth_mm`` pressed in."""
        rows = []
        for x_mm, y_mm in np.asarray(xy_mm, float):
            self.sim.set_contact(sample, -depth_mm, indentation_force_n(sample, -depth_mm), (x_mm, y_mm))
            rows.append(np.ravel(self.proc.process(self.sim.read_counts(), self.dark, self.white).mu_drs))
        return np.asarray(fingerprint(np.asarray(rows, float)).mean(axis=0))

    def mean_fingerprint(self, sample: str, plans: list[TrialPlan], depth_mm: float, points: int) -> np.ndarray:
        """Mean fingerprint over ``points`` points along each plan's line."""
        t = np.linspace(0.0, 1.0, points)[:, None]
        xy_mm = [(np.asarray(p.start_xy_m) + t * (np.asarray(p.end_xy_m) - np.asarray(p.start_xy_m))) * 1000.0
                 for p in plans]
        return self.mean_fingerprint_at(sample, np.concatenate(xy_mm), depth_mm)


def rmse_e3(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)) * 1e3)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=60, help="points per line")
    args = ap.parse_args()
    probe = Probe()
    out: dict[str, dict[str, float]] = {}
    for sample, n in TRIALS.items():
        auto = plan_trials(sample, (0.0, 0.0), TrialConfig(trials=n, seed=0))
        manual = plan_trials(sample, (0.0, 0.0), TrialConfig(trials=5, seed=1000))
        fa = probe.mean_fingerprint(sample, auto, AUTO_DEPTH_MM, args.points)
        row = {"same_depth": rmse_e3(fa, probe.mean_fingerprint(sample, manual, AUTO_DEPTH_MM, args.points))}
        for d in (0.0, 0.6, 1.0):
            row[f"manual_at_{d:g}"] = rmse_e3(fa, probe.mean_fingerprint(sample, manual, d, args.points))
        half = len(auto) // 2
        row["auto_halves"] = rmse_e3(probe.mean_fingerprint(sample, auto[:half], AUTO_DEPTH_MM, args.points),
                                     probe.mean_fingerprint(sample, auto[half:], AUTO_DEPTH_MM, args.points))
        out[sample] = {k: round(v, 3) for k, v in row.items()}
    print(json.dumps({"command": f"python scripts/spectra_rmse_sensitivity.py --points {args.points}",
                      "auto_depth_mm": AUTO_DEPTH_MM, "rmse_e3": out}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
