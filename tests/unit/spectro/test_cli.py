"""``drs spectro simulate`` and ``drs compare`` end to end (scripted sessions through the service)."""

from __future__ import annotations

import json

import numpy as np

from drs_scan.cli import main
from services.spectro.recording import read_recording
from services.spectro.scenarios import hand_scan, robot_line, scripted_session


def test_simulate_writes_one_processed_spectrum(tmp_path):
    out = tmp_path / "s.json"
    assert main(["spectro", "simulate", "--sample", "rump_steak", "--height-mm", "0", "--json", str(out)]) == 0
    body = json.loads(out.read_text())
    wl, mu = np.asarray(body["wavelength_nm"]), np.asarray(body["mu_drs"])
    assert wl.shape == mu.shape and wl[0] >= 468 and wl[-1] <= 720
    assert abs(body["intensity"] - mu.mean()) < 1e-6
    lifted = tmp_path / "l.json"
    assert main(["spectro", "simulate", "--sample", "rump_steak", "--height-mm", "1", "--no-noise",
                 "--json", str(lifted)]) == 0
    assert json.loads(lifted.read_text())["intensity"] > body["intensity"]


def test_scripted_sessions_are_recorded_and_compared(tmp_path):
    traj, _ = hand_scan(duration_s=3.0, seed=1)
    manual = scripted_session(tmp_path / "m.mcap", "lamb_liver", traj, 3.0, stage="manual")
    traj, dur = robot_line(length_mm=10.0, seed=2)
    auto = scripted_session(tmp_path / "a.mcap", "lamb_liver", traj, dur, stage="scan", line_id="L1")
    assert len(manual) == 61 and {s.stage for s in manual} == {"manual"}
    assert {s.stage for s in auto} == {"scan"} and {s.line_id for s in auto} == {"L1"}
    rec = read_recording(tmp_path / "a.mcap")
    assert rec.complete and [s.seq for s in rec.spectra] == [s.seq for s in auto]
    assert {r.kind for r in rec.references} == {"dark", "white"}
    out = tmp_path / "report"
    assert main(["compare", "--manual", str(tmp_path / "m.mcap"), "--auto", str(tmp_path / "a.mcap"),
                 "--out", str(out)]) == 0
    md = (out / "compare.md").read_text()
    assert "| Lamb Liver |" in md
    summary = json.loads((out / "compare.json").read_text())
    assert summary[0]["n_manual"] == 61 and summary[0]["n_auto"] == len(auto)


def test_reflectance_writes_the_table_model_in_contact(tmp_path):
    out = tmp_path / "r.json"
    assert main(["spectro", "reflectance", "--mua-mm", "0.5", "--musp-mm", "1.0", "--json", str(out)]) == 0
    body = json.loads(out.read_text())
    assert body["core_diameter_mm"] == 0.4 and body["sds_mm"] == 1.0 and body["na"] == 0.22
    low = tmp_path / "low.json"
    assert main(["spectro", "reflectance", "--mua-mm", "0.02", "--musp-mm", "1.0", "--core-diameter-mm", "0.4",
                 "--sds-mm", "1.0", "--json", str(low)]) == 0
    weak = json.loads(low.read_text())
    assert 0 < body["fibre_averaged_r_mm2"] < weak["fibre_averaged_r_mm2"]
    assert 0 < body["collected_fraction"] < weak["collected_fraction"]
    assert main(["spectro", "reflectance", "--mua-mm", "0", "--musp-mm", "1.0", "--json", str(out)]) == 1
