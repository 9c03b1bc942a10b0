"""The campaign's spectra figures and the seed's tables as ``drs eval`` prints them."""

from __future__ import annotations

import dataclasses
import types

import numpy as np
import pytest

from common.schemas import Spectrum
from drs_scan.evaluation import SEED_TABLE_II, spectra_figures, tables

WL = np.linspace(468.0, 720.0, 200)


def _spectra(seed: int, stage: str, tilt: float) -> list[Spectrum]:
    rng = np.random.default_rng(seed)
    base = (0.2 + 0.2 * np.tanh((WL - 590) / 15)) * (1 + tilt * (WL - 590) / 250)
    return [Spectrum(i, i, WL, mu, float(mu.mean()), stage, "L", [0.0, 0.0, 0.0], 20000, "SIM:1",
                     sample_id="liver_phantom") for i, mu in enumerate(base + rng.normal(0, 0.005, (30, WL.size)))]


def _block(spectra: dict) -> dict:
    stat = {"median": 1.0, "p90": 2.0, "max": 3.0, "mean": 1.0}
    return {"trials": 12, "success_rate": 1.0, "approach_time_s": stat, "approach_end_px": stat,
            "approach_height_err_mm": stat, "track_err_px": {"tip": stat, "light": stat},
            "speed_mm_s": {"mean": 5.0, "std": 0.05}, "spectra": spectra}


def test_spectra_figures_carry_the_channel_free_difference_in_the_seeds_units() -> None:
    sp = spectra_figures(_spectra(1, "manual", 0.0), _spectra(2, "scan", 0.05))
    assert sp["n_channels"] == WL.size and sp["n_manual"] == 30 and sp["n_auto"] == 30
    assert sp["rmse_l2"] == pytest.approx(sp["rmse"] * np.sqrt(WL.size))  # both ×1e-3
    assert sp["rmse_l2"] * 1e-3 == pytest.approx(np.radians(sp["angle"]), rel=0.05)  # ≈ the angle, radians


def test_table_ii_shows_ours_beside_the_seed_in_both_readings() -> None:
    sp = spectra_figures(_spectra(1, "manual", 0.0), _spectra(2, "scan", 0.05))
    text = tables({"samples": {"liver_phantom": _block(sp)}})
    row = next(line for line in text.splitlines() if line.startswith("| liver_phantom |") and "×" not in line
               and line.count("|") == 8)
    seed_rmse, seed_angle = SEED_TABLE_II["liver_phantom"][:2]
    assert f"{sp['rmse']:.3f} / {seed_rmse:.3f}" in row and f"{sp['angle']:.3f} / {seed_angle:.3f}" in row
    assert row.rstrip().endswith(f"| {sp['rmse_l2']:.2f} / {seed_rmse:.3f} |")
    assert "‖Δ‖₂ ×1e-3" in text


def test_the_tables_say_what_the_system_survived_and_where_the_campaign_stopped() -> None:
    sp = spectra_figures(_spectra(1, "manual", 0.0), _spectra(2, "scan", 0.05))
    quiet = tables({"samples": {"liver_phantom": {**_block(sp), "incidents": []}}})
    assert "System incidents" not in quiet
    hit = {**_block(sp), "incidents": ["L-000: servo aborted L-000: robot_io liveliness token gone "
                                       "(recovery: robot_io restarted (pid 1 -> 2))"]}
    text = tables({"samples": {"liver_phantom": hit}, "ablation": {}, "jacobian": {},
                   "aborted": "lamb_liver: trial L-007: simulation truth stopped arriving"})
    section = text[text.index("## System incidents"):]
    assert "- liver_phantom: L-000: servo aborted" in section and "robot_io restarted (pid 1 -> 2)" in section
    assert "**The campaign stopped**: lamb_liver: trial L-007" in section


def test_the_tables_list_messages_the_campaign_never_received() -> None:
    sp = spectra_figures(_spectra(1, "manual", 0.0), _spectra(2, "scan", 0.05))
    quiet = tables({"samples": {"liver_phantom": {**_block(sp), "incidents": [], "missed_messages": {}}}})
    assert "System incidents" not in quiet
    lossy = {**_block(sp), "incidents": [], "missed_messages": {"drs/sim/truth": 2, "drs/spectro/spectrum": 1}}
    section = tables({"samples": {"liver_phantom": lossy}})
    section = section[section.index("## System incidents"):]
    assert "Run again" not in section and "never received by the campaign" in section
    assert "- liver_phantom: 2 on `drs/sim/truth`" in section
    assert "- liver_phantom: 1 on `drs/spectro/spectrum`" in section


def test_a_block_sums_the_trials_missed_messages_and_adds_the_spectra(monkeypatch) -> None:
    import drs_scan.evaluation as ev

    monkeypatch.setattr(ev, "summary", lambda records: {"trials": len(records)})  # the figures are not the point
    rows = [types.SimpleNamespace(missed_messages=m, system_errors=[]) for m in
            ({"drs/sim/truth": 2}, {}, {"drs/sim/truth": 1, "drs/robot/state": 4})]
    b = ev._block(rows, missed_spectra=5)  # type: ignore[arg-type]
    assert b["missed_messages"] == {"drs/sim/truth": 3, "drs/robot/state": 4, "drs/spectro/spectrum": 5}
    assert b["trials"] == 3 and b["incidents"] == []


def test_only_the_spectra_of_finished_trials_count_as_automatic() -> None:
    from drs_scan.evaluation import _scan_spectra

    kept = _spectra(1, "scan", 0.0)  # line "L"
    cut = [dataclasses.replace(s, line_id="L0") for s in _spectra(2, "scan", 0.3)]  # an attempt cut short
    rec = types.SimpleNamespace(plan=types.SimpleNamespace(line_id="L"))
    assert _scan_spectra(kept + cut, [rec]) == kept  # type: ignore[list-item]
