"""Where Table II's manual-versus-automatic difference comes from, per sample of a ``drs eval``
session recording (the twin's truth is read here: this is an evaluation tool).

For each sample, the manual (``manual``) and automatic (``scan``) spectra of the recording and
the truth contact height at each spectrum's stamp give:

- ``angle_deg``: the spectral angle between the two mean fingerprints (Table II's angle);
- ``manual_h_mm_pct`` / ``auto_h_mm_pct``: the 5th, 25th, 50th, 75th and 95th percentiles of
  the contact height (mm, 0 = contact plane, > 0 an air gap) of each set, and
  ``manual_out_of_contact`` the fraction of manual spectra with ``h`` > 0.05 mm;
- ``auto_out_of_contact``: the same for the automatic spectra (the twin's contact flag is no
  measure of it: a block resting on a sliding tip takes its force in 1-ms bursts, so the flag is
  off in most truth samples even 0.3 mm pressed in, while the mean force is the spring's);
- ``by_height``: per bin of the manual spectra's contact height, their count and the angle of
  their mean fingerprint to the automatic mean;
- ``spatial_only_deg``: the angle between the mean fingerprints of spectro's simulated
  spectrometer at the *same* steady depth (0.3 mm pressed in, no noise of contact) at every
  third spectrum's point on the sample (the truth's ``surface_xy_m``, the point the simulated
  spectrometer used), manual against automatic: the part of the difference that where the two
  sets sampled the tissue explains.

Usage: ``python scripts/manual_spectra_split.py runs/eval/main/recordings/session-*.mcap
[--samples ...]`` (about a minute per sample on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from spectra_rmse_sensitivity import Probe  # noqa: E402

from common.keys import Keys  # noqa: E402
from drs_scan.session import load_session  # noqa: E402
from services.spectro.analysis import spectral_angle_deg  # noqa: E402
from services.spectro.processing import fingerprint  # noqa: E402

HEIGHT_BINS_MM = ((-9.0, -0.5), (-0.5, -0.2), (-0.2, 0.05), (0.05, 0.5), (0.5, 9.0))
MODEL_DEPTH_MM = 0.3


def split(spectra: list[dict[str, Any]], truth: dict[str, np.ndarray], sample: str, probe: Probe) -> dict[str, Any]:
    """The figures of one sample (see the module docstring); ``truth`` holds the columns ``t``
    (stamp ns), ``h`` (contact height mm) and ``xy_mm``."""
    def stage(name: str) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        rows = [m for m in spectra if m["sample_id"] == sample and m["stage"] == name]
        i = np.clip(np.searchsorted(truth["t"], [m["stamp_ns"] for m in rows]), 0, len(truth["t"]) - 1)
        return np.asarray(fingerprint(np.array([m["mu_drs"] for m in rows]))), {k: v[i] for k, v in truth.items()}
    fm, tru_m = stage("manual")
    fa, tru_a = stage("scan")
    hm, tm, ha, ta = tru_m["h"], tru_m["xy_mm"], tru_a["h"], tru_a["xy_mm"]
    mean_a = fa.mean(axis=0)
    pct = [5, 25, 50, 75, 95]
    bins = []
    for lo, hi in HEIGHT_BINS_MM:
        sel = (hm > lo) & (hm <= hi)
        bins.append({"h_mm": [lo, hi], "n": int(sel.sum()),
                     "angle_deg": round(spectral_angle_deg(fm[sel].mean(axis=0), mean_a), 3) if sel.sum() else None})
    return {
        "n_manual": len(fm), "n_auto": len(fa),
        "angle_deg": round(spectral_angle_deg(fm.mean(axis=0), mean_a), 3),
        "manual_h_mm_pct": np.round(np.percentile(hm, pct), 2).tolist(),
        "auto_h_mm_pct": np.round(np.percentile(ha, pct), 2).tolist(),
        "manual_out_of_contact": round(float(np.mean(hm > 0.05)), 3),
        "auto_out_of_contact": round(float(np.mean(ha > 0.05)), 3),
        "by_height": bins,
        "spatial_only_deg": round(spectral_angle_deg(probe.mean_fingerprint_at(sample, tm[::3], MODEL_DEPTH_MM),
                                                     probe.mean_fingerprint_at(sample, ta[::3], MODEL_DEPTH_MM)), 3),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording", help="a drs eval session recording (MCAP)")
    ap.add_argument("--samples", nargs="*", default=None, help="samples (default: every one with both sets)")
    args = ap.parse_args()
    keys = Keys()
    ses = load_session(args.recording, keys)
    rows = ses.by_topic[keys.sim_truth]
    truth = {"t": np.array([m["stamp_ns"] for m in rows]),
             "h": np.array([m["contact_height_mm"] for m in rows]),
             "xy_mm": np.array([m["surface_xy_m"] for m in rows], float) * 1e3}  # the point spectro's sim used
    spectra = ses.by_topic[keys.spectrum]
    found = sorted({m["sample_id"] for m in spectra if m["stage"] == "manual"}
                   & {m["sample_id"] for m in spectra if m["stage"] == "scan"})
    probe = Probe()
    out = {s: split(spectra, truth, s, probe) for s in (args.samples or found)}
    print(json.dumps({"command": "python scripts/manual_spectra_split.py " + " ".join(sys.argv[1:]),
                      "model_depth_mm": MODEL_DEPTH_MM, "samples": out}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
