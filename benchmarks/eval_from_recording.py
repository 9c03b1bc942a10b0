"""Score a campaign from its session recording: the per-sample figures of ``drs eval`` (Table I,
approach, Table II) recomputed from the MCAP the session recorder wrote, with the same scoring
code (``drs_scan.metrics``, ``services.spectro.analysis``). For a campaign whose JSON was lost.

    python benchmarks/eval_from_recording.py runs/eval_full/run/main/recordings/session-*.mcap \
        --json runs/eval_full/eval_main.json

Prints the Markdown tables of ``drs eval`` (main trials only: no ablation or Jacobian runs).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from common.keys import Keys
from common.schemas import Spectrum
from drs_scan.evaluation import json_default, spectra_figures, tables
from drs_scan.metrics import score_trial, summarise
from drs_scan.session import LOG_NS, lines_of, load_session


def _spectrum(body: dict) -> Spectrum:
    names = {f.name for f in dataclasses.fields(Spectrum)}
    return Spectrum(**{k: v for k, v in body.items() if k in names})


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recording")
    ap.add_argument("--json", default="")
    args = ap.parse_args()
    keys = Keys()
    session = load_session(args.recording, keys)
    by_sample: dict[str, list] = {}
    rows: dict[str, list] = {}
    for rec in lines_of(session, keys):
        if rec.truth is None:
            continue
        res = score_trial(rec.truth, rec.start_px, rec.end_px, 0.0, final_stage=rec.final_stage)
        by_sample.setdefault(rec.sample_id, []).append(res)
        rows.setdefault(rec.sample_id, []).append({"line_id": rec.line_id, "success": res.success,
                                                   "reason": res.reason, "servo_reason": rec.reason})
    spectra = [_spectrum({k: v for k, v in b.items() if k != LOG_NS}) for b in session.topic(keys.spectrum)]
    samples: dict[str, dict] = {}
    result = {"samples": samples, "source": str(args.recording)}
    for sample, results in by_sample.items():
        mine = [s for s in spectra if s.sample_id == sample]
        block = summarise(results)
        block["rows"] = rows[sample]
        block["spectra"] = spectra_figures(mine, mine)  # split by stage tag: manual vs scan
        samples[sample] = block
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2, default=json_default) + "\n")
    print(tables(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
