"""How much Table II's figures move with which lines and passes happened to be run: a bootstrap
over the scanning units of a ``drs eval`` session recording.

For each sample the automatic spectra (stage ``scan``) are grouped by line (``line_id``) and the
manual ones (stage ``manual``) by hand-held pass (a new pass after a gap of more than
``--gap-s`` of robot time); ``--resamples`` times, as many lines and passes as were run are drawn
with replacement, and the angle (degrees) between the two mean fingerprints, ``‖Δ‖₂`` (×1e-3)
and ``σ_A < σ_M`` are computed on the draw. Printed as JSON: the figure on the recording itself,
the 5th / 50th / 95th percentiles over the draws, the fraction of draws with the angle at or
below ``--seed-angle`` (the seed's, per sample, by default) and the fraction with σ_A < σ_M.
The seed's own figures come from units drawn the same way (its 10-25 lines and 5 passes), so
this is the scale on which ours and the seed's can be told apart. No truth is read.

Usage: ``python scripts/table2_bootstrap.py runs/eval/main/recordings/session-*.mcap
[--resamples 2000] [--seed 0]`` (about a minute on 2 cores, most of it reading the file).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.keys import Keys  # noqa: E402
from drs_scan.evaluation import SEED_TABLE_II  # noqa: E402
from drs_scan.session import load_session  # noqa: E402
from services.spectro.analysis import spectral_angle_deg  # noqa: E402
from services.spectro.processing import fingerprint  # noqa: E402


@dataclass
class Unit:
    """One line's or pass's fingerprints, kept as their count and per-wavelength sums (a draw's
    pooled mean and standard deviation come from these without stacking the spectra again)."""

    n: int
    s1: np.ndarray
    s2: np.ndarray

    @classmethod
    def of(cls, fps: np.ndarray) -> Unit:
        return cls(len(fps), fps.sum(axis=0), (fps**2).sum(axis=0))


def units(rows: list[dict[str, Any]], by_line: bool, gap_s: float) -> list[Unit]:
    """Each scanning unit's spectra: per line, or per pass split at time gaps."""
    rows = sorted(rows, key=lambda m: m["_log_time_ns"])
    groups: list[list[dict[str, Any]]] = []
    for m in rows:
        new = (not groups or (m["line_id"] != groups[-1][-1]["line_id"] if by_line
                              else m["_log_time_ns"] - groups[-1][-1]["_log_time_ns"] > gap_s * 1e9))
        if new:
            groups.append([])
        groups[-1].append(m)
    return [Unit.of(np.asarray(fingerprint(np.array([m["mu_drs"] for m in g])))) for g in groups]


def pooled(drawn: list[Unit]) -> tuple[np.ndarray, float]:
    """Mean fingerprint of the drawn units' spectra and their per-wavelength standard deviation
    (ddof = 1) averaged over wavelength, as Table II's σ."""
    n = sum(u.n for u in drawn)
    mean = sum(u.s1 for u in drawn) / n
    var = (sum(u.s2 for u in drawn) - n * mean**2) / (n - 1)
    return mean, float(np.sqrt(np.maximum(var, 0.0)).mean())


def figures(auto: list[Unit], manual: list[Unit]) -> tuple[float, float, bool]:
    """(angle in degrees, ‖Δ‖₂ ×1e-3, σ_A < σ_M) of the pooled spectra of the given units."""
    (ma, sa), (mm, sm) = pooled(auto), pooled(manual)
    return spectral_angle_deg(mm, ma), float(np.linalg.norm(ma - mm) * 1e3), sa < sm


def bootstrap(auto: list[Unit], manual: list[Unit], seed_angle: float, n: int,
              rng: np.random.Generator) -> dict[str, Any]:
    """The figures on the units as run, and their spread over ``n`` draws with replacement."""
    draws = [figures([auto[i] for i in rng.integers(len(auto), size=len(auto))],
                     [manual[i] for i in rng.integers(len(manual), size=len(manual))]) for _ in range(n)]
    angle, l2, less = (np.array(col) for col in zip(*draws, strict=True))
    a0, l0, s0 = figures(auto, manual)
    return {"lines": len(auto), "passes": len(manual), "angle_deg": round(a0, 3), "l2_1e3": round(l0, 2),
            "sigma_a_lt_m": s0, "angle_deg_p5_p50_p95": np.round(np.percentile(angle, [5, 50, 95]), 3).tolist(),
            "l2_1e3_p5_p50_p95": np.round(np.percentile(l2, [5, 50, 95]), 2).tolist(),
            "seed_angle_deg": seed_angle, "draws_at_or_below_seed_angle": round(float(np.mean(angle <= seed_angle)), 3),
            "draws_sigma_a_lt_m": round(float(np.mean(less)), 3)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording", help="a drs eval session recording (MCAP)")
    ap.add_argument("--resamples", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--gap-s", type=float, default=2.0, help="a pause that starts a new hand-held pass (s)")
    args = ap.parse_args()
    keys = Keys()
    spectra = load_session(args.recording, keys).by_topic[keys.spectrum]
    rng = np.random.default_rng(args.seed)
    out = {}
    for sample in sorted({m["sample_id"] for m in spectra if m["stage"] == "manual"}):
        auto = units([m for m in spectra if m["sample_id"] == sample and m["stage"] == "scan"], True, args.gap_s)
        manual = units([m for m in spectra if m["sample_id"] == sample and m["stage"] == "manual"], False, args.gap_s)
        if auto and manual:
            out[sample] = bootstrap(auto, manual, float(SEED_TABLE_II[sample][1]), args.resamples, rng)
    print(json.dumps({"command": "python scripts/table2_bootstrap.py " + " ".join(sys.argv[1:]), "samples": out},
                     indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
