"""The shipped spectral height baseline (``models/perception/spectral.pt``) on spectra of the
checkout's forward model, for contact states drawn like the data set's wrist frames.

Contact states: ``--n`` heights uniform in [-10, 40] mm on one sample (default the held-out
lamb liver), surface points uniform in ±15 mm, force from the flat-punch indentation below the
contact plane (``scenarios.indentation_force_n``); one noisy calibrated exposure each through
``calibrated_sim(seed)``. Prints JSON: the network's MAE within ±5 mm of contact and over the
whole range. Runs from whatever checkout it sits in (its own ``services``), so one script
compares two forward models on the same states and the same network (``--models``).

``python benchmarks/spectral_baseline_models.py [--n 1000] [--seed 0] [--models models/perception] [--json FILE]``
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def run(n: int, seed: int, models: str, sample: str) -> dict:
    import torch

    from services.perception.spectral import SpectralBaseline
    from services.spectro.scenarios import calibrated_sim, indentation_force_n

    torch.set_num_threads(1)
    rng = np.random.default_rng(seed + 12345)
    heights = rng.uniform(-10.0, 40.0, n)
    xy = rng.uniform(-15.0, 15.0, (n, 2))
    cs = calibrated_sim(seed)
    spectra, wl = [], None
    for h, (x, y) in zip(heights, xy, strict=True):
        p = cs.spectrum(sample, float(h), indentation_force_n(sample, float(h)), (float(x), float(y)))
        spectra.append(p.mu_drs[0])
        wl = p.wavelength_nm
    base = SpectralBaseline.load(Path(models) / "spectral.pt")
    pred = np.asarray(base.predict_mm(wl, np.asarray(spectra, np.float32))).reshape(-1)
    err = np.abs(pred - heights)
    near = np.abs(heights) <= 5.0
    return {"sample": sample, "n": n, "seed": seed, "near_frames": int(near.sum()),
            "height_mae_mm_spectral": round(float(err[near].mean()), 3),
            "height_mae_mm_spectral_full": round(float(err.mean()), 3), "models": models}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sample", default="lamb_liver")
    ap.add_argument("--models", default=str(ROOT / "models" / "perception"))
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    text = json.dumps(run(args.n, args.seed, args.models, args.sample), indent=2)
    if args.json:
        Path(args.json).write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
