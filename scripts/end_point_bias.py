"""Why an approach ends off the line start: for each trial of a ``drs eval`` session recording,
the truth and the perceived tip and light centre at the first scan sample. Prints, per trial,
the truth end-point errors (px) and the perception bias (perceived − truth, u and v in px:
features averaged over the last 0.3 s before the scan), then each sample's median bias.

Usage: ``python scripts/end_point_bias.py runs/eval/main/recordings/session-*.mcap`` (the main
campaign's recording; ~35 s for a 700 MB file on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drs_scan.session import LineRecord, lines_of, load_session  # noqa: E402


def end_point(line: LineRecord, window_s: float = 0.3) -> dict[str, object] | None:
    """Truth errors and perception bias at the first scan sample of one line (None if it never scanned)."""
    tr = line.truth
    if tr is None or not (np.asarray(tr.stage) == "scan").any():
        return None
    i0 = int(np.argmax(np.asarray(tr.stage) == "scan"))
    t_scan = tr.t_s[i0] + line.status_t_s[0]
    sel = (line.features_t_s > t_scan - window_s) & (line.features_t_s <= t_scan)
    if not sel.any():
        return None
    tip, light = line.features_tip_px[sel].mean(0), line.features_light_px[sel].mean(0)
    return {
        "line_id": line.line_id, "sample": line.sample_id,
        "truth_tip_err_px": float(np.linalg.norm(tr.tip_px[i0] - line.start_px)),
        "truth_light_err_px": float(np.linalg.norm(tr.light_px[i0] - line.start_px)),
        "perceived_tip_err_px": float(np.linalg.norm(tip - line.start_px)),
        "perceived_light_err_px": float(np.linalg.norm(light - line.start_px)),
        "tip_bias_uv_px": (tip - tr.tip_px[i0]).round(2).tolist(),
        "light_bias_uv_px": (light - tr.light_px[i0]).round(2).tolist(),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording")
    args = ap.parse_args()
    rows = [r for r in (end_point(ln) for ln in lines_of(load_session(args.recording))) if r is not None]
    by_sample: dict[str, list[dict[str, object]]] = defaultdict(list)
    for r in rows:
        by_sample[str(r["sample"])].append(r)
    medians = {s: {k: np.median([r[k] for r in rs], axis=0).round(2).tolist()
                   for k in ("tip_bias_uv_px", "light_bias_uv_px", "truth_tip_err_px", "truth_light_err_px")}
               for s, rs in by_sample.items()}
    print(json.dumps({"trials": rows, "median_by_sample": medians}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
