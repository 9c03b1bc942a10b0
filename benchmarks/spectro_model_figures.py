"""The forward model's physiology figures quoted in docs/spectro.md, as JSON.

Noise-free model (``calibrated_sim(seed, noise=False)``), processed as the service does:
per sample in contact the intensity ``mu_i``, the local minima in 520–600 nm, the band
contrast ``1 - (mu542 + mu576) / (2 mu560)`` and the **band depths** (``1 - mu(lambda) /
continuum``, the continuum the straight line between mu at 520 and at 600 nm) at 542, 556 and
576 nm; the rump steak's intensity and contrast against height; the lamb liver's intensity
against steady force (h = -0.5 mm); the spread of fingerprints over 60 random surface points
(noisy, as the figure). Runs from whatever checkout it sits in (its own ``services``), so the
same script measures an older model for comparison.

``python benchmarks/spectro_model_figures.py [--seed 0] [--json FILE]``
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _at(wl: np.ndarray, mu: np.ndarray, nm: float) -> float:
    return float(np.interp(nm, wl, mu))


def _features(wl: np.ndarray, mu: np.ndarray) -> dict:
    sel = (wl >= 520.0) & (wl <= 600.0)
    w, m = wl[sel], mu[sel]
    is_min = (m[1:-1] < m[:-2]) & (m[1:-1] <= m[2:])
    cont = lambda nm: _at(wl, mu, 520.0) + (nm - 520.0) / 80.0 * (_at(wl, mu, 600.0) - _at(wl, mu, 520.0))  # noqa: E731
    return {
        "intensity": round(float(mu.mean()), 4),
        "minima_nm": [round(float(x), 1) for x in w[1:-1][is_min]],
        "contrast": round(1.0 - 0.5 * (_at(wl, mu, 542.0) + _at(wl, mu, 576.0)) / _at(wl, mu, 560.0), 4),
        "band_depth": {str(nm): round(1.0 - _at(wl, mu, nm) / cont(nm), 4) for nm in (542.0, 556.0, 576.0)},
    }


def run(seed: int) -> dict:
    from services.spectro import analysis
    from services.spectro.optics import SAMPLE_IDS
    from services.spectro.scenarios import calibrated_sim

    ideal = calibrated_sim(seed, noise=False)
    out: dict = {"seed": seed, "contact": {}, "height_rump_steak": {}, "pressure_lamb_liver": {}, "spatial_sigma": {}}
    for sid in (*SAMPLE_IDS, ""):
        p = ideal.spectrum(sid, 0.0)
        out["contact"][sid or "table"] = _features(p.wavelength_nm, p.mu_drs[0])
    for h in (0.0, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0):
        p = ideal.spectrum("rump_steak", h)
        f = _features(p.wavelength_nm, p.mu_drs[0])
        out["height_rump_steak"][str(h)] = {"intensity": f["intensity"], "contrast": f["contrast"]}
    for force in (0.0, 0.05, 0.1, 0.3, 1.0):
        out["pressure_lamb_liver"][str(force)] = round(float(ideal.spectrum("lamb_liver", -0.5, force).intensity[0]), 4)
    noisy = calibrated_sim(seed)
    rng = np.random.default_rng(7)
    for sid in SAMPLE_IDS:
        pts = rng.uniform(-15.0, 15.0, size=(60, 2))
        fps = np.concatenate([noisy.spectrum(sid, 0.0, 0.0, (float(x), float(y))).fingerprint for x, y in pts])
        out["spatial_sigma"][sid] = round(float(analysis.fingerprint_std(fps).mean()), 6)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    text = json.dumps(run(args.seed), indent=2)
    if args.json:
        Path(args.json).write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
