"""End to end: the product's evaluation path on the digital twin with every real service as a
process (robot_io rendering both cameras, perception with the shipped weights, servo, spectro,
the recorder) — one approach + scan trial per sample, one (short) hand-held sweep per sample, scored
with simulation truth, and the seed's tables written."""

from __future__ import annotations

import json

import pytest

from drs_scan import launch
from drs_scan.evaluation import SAMPLES, EvalConfig, run_campaign, write_outputs
from drs_scan.trials import SweepConfig

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(900)]


def test_one_scan_per_sample_with_real_perception(tmp_path) -> None:
    cfg = EvalConfig(trials=1, manual_passes=1, ablation_trials=0, jacobian_trials=0, run_dir=str(tmp_path / "run"),
                     ports=launch.free_ports(), sweep=SweepConfig(region_half_mm=8.0, rows=2))  # a 10 s pass
    result = run_campaign(cfg)
    text = write_outputs(result, str(tmp_path / "eval.json"), str(tmp_path / "report"))
    saved = json.loads((tmp_path / "eval.json").read_text())
    assert set(saved["samples"]) == set(SAMPLES)
    assert "Table I" in text and "Table II" in text
    done = 0
    for sample, block in saved["samples"].items():
        (row,) = block["rows"]
        assert all(isinstance(n, int) and n > 0 for n in block["missed_messages"].values()), block["missed_messages"]
        assert row["final_stage"] in ("done", "aborted") and row["servo_reason"], row  # ended, with a reason
        if not row["success"]:
            continue  # the campaign's success rate is ~90 %, not 100 % (docs/evaluation.md)
        done += 1
        assert row["approach_end_px"] <= 3.0 and row["approach_height_err_mm"] <= 1.0, row
        assert block["track_err_px"]["tip"]["mean"] <= 4.0, row
        assert abs(block["speed_mm_s"]["mean"] - 5.0) <= 0.5, row
        spectra = block["spectra"]
        assert "error" not in spectra, f"{sample}: {spectra}"
        assert spectra["n_auto"] > 10 and spectra["n_manual"] > 10
    reasons = [b["rows"][0]["servo_reason"] for b in saved["samples"].values()]
    assert done >= 3, f"only {done} of 4 scans succeeded: {reasons}"
    recordings = list((tmp_path / "run" / "main" / "recordings").glob("*.mcap"))
    assert recordings, "the session recorder wrote no recording"
