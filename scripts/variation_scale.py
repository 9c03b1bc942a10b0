"""What the twin's spatial tissue variation does to Table II, by position alone: for each scale
given, every sample's spatial-variation amplitudes (``services.spectro.optics.Variation``: the
relative blood, saturation, scattering and pigment spreads and the marbling) are multiplied by
it, and spectro's simulated spectrometer (no twin, no services) is read at one steady depth
(0.3 mm pressed in) at points every 1.5 mm along the campaign's planned lines (``drs eval``'s
seed 0 and counts) and along the five hand-held sweeps (``plan_sweeps``, ±20 mm). Prints JSON:
per sample and scale, the spectral angle (degrees) between the two mean fingerprints
(``angle_positions``) and the standard deviation of the lines' fingerprints (``sigma_e2``, ×1e-2,
the Table II σ of a scan that varies only with position).

Usage: ``python scripts/variation_scale.py [--scales 1 0.5]`` (about 30 s per scale on 2 cores).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from spectra_rmse_sensitivity import TRIALS, Probe  # noqa: E402
from sweep_region_spatial import DEPTH_MM, points_along  # noqa: E402

from drs_scan.trials import SweepConfig, TrialConfig, plan_sweeps, plan_trials  # noqa: E402
from services.spectro import optics  # noqa: E402
from services.spectro.analysis import fingerprint_std, spectral_angle_deg  # noqa: E402
from services.spectro.processing import fingerprint  # noqa: E402
from services.spectro.scenarios import indentation_force_n  # noqa: E402


def scaled(model: optics.TissueModel, scale: float) -> optics.TissueModel:
    """``model`` with every spatial-variation amplitude multiplied by ``scale``."""
    v = model.variation
    amplitudes = ("blood_rel", "sto2_abs", "scatter_a_rel", "scatter_b_rel", "pigment_rel", "fat_max")
    return dataclasses.replace(model, variation=dataclasses.replace(
        v, **{name: getattr(v, name) * scale for name in amplitudes}))


def fingerprints_at(probe: Probe, sample: str, xy_mm: np.ndarray, depth_mm: float) -> np.ndarray:
    """Fingerprints (N, channels) at the points ``xy_mm`` (sample frame, mm), steady depth."""
    rows = []
    for x_mm, y_mm in xy_mm:
        probe.sim.set_contact(sample, -depth_mm, indentation_force_n(sample, -depth_mm), (x_mm, y_mm))
        rows.append(np.ravel(probe.proc.process(probe.sim.read_counts(), probe.dark, probe.white).mu_drs))
    return np.asarray(fingerprint(np.asarray(rows, float)))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scales", type=float, nargs="+", default=[1.0, 0.5], help="variation scales")
    args = ap.parse_args()
    original = dict(optics.SAMPLES)
    sweeps = np.asarray([pt for path in plan_sweeps((0.0, 0.0), 5, SweepConfig(region_half_mm=20.0))
                         for pt in points_along(path)]) * 1e3
    out: dict[str, dict[str, dict[str, float]]] = {}
    try:
        for scale in args.scales:
            optics.SAMPLES.update({k: scaled(m, scale) if k else m for k, m in original.items()})
            probe = Probe()  # its fields are drawn from the patched models
            for sample, n in TRIALS.items():
                lines = np.asarray([pt for p in plan_trials(sample, (0.0, 0.0), TrialConfig(trials=n, seed=0))
                                    for pt in points_along([p.start_xy_m, p.end_xy_m])]) * 1e3
                auto = fingerprints_at(probe, sample, lines, DEPTH_MM)
                manual = fingerprints_at(probe, sample, sweeps, DEPTH_MM).mean(axis=0)
                out.setdefault(sample, {})[f"x{scale:g}"] = {
                    "angle_positions": round(spectral_angle_deg(manual, auto.mean(axis=0)), 3),
                    "sigma_e2": round(float(fingerprint_std(auto).mean()) * 1e2, 4)}
    finally:
        optics.SAMPLES.update(original)
    print(json.dumps({"command": "python scripts/variation_scale.py " + " ".join(sys.argv[1:]),
                      "depth_mm": DEPTH_MM, "samples": out}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
