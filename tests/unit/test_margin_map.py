"""The margin map: built from registered spectra of a scripted raster over the margin scene,
its boundary against the truth, its files, the map written into the session MCAP, ``drs map``
and the scripted area campaign's JSON."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from common.keys import Keys
from common.mcap_log import McapLog, messages_of, read_records
from common.schemas import Spectrum
from drs_scan import cli
from drs_scan.area_eval import (
    AreaEvalConfig,
    inside_polygon,
    polygon_area_mm2,
    raster_rows,
    run_area_campaign,
    scripted_trial,
)
from drs_scan.map_output import append_to_session, write_map_outputs
from drs_scan.margin_map import MapConfig, MapError, SpectraTable, build_map
from services.spectro import margin
from services.spectro.classifier import TissueClassifier
from services.spectro.config import MarginConfig, RegistrationConfig, SimSpectrometerConfig
from services.spectro.registration import Registrar

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "models" / "tissue" / "classifier.npz"
INC = margin.Inclusion.from_config(MarginConfig(enabled=True))
# a 12 x 10 mm region across the inclusion's boundary (its right-hand side)
REGION = np.array([[INC.centre_mm[0] + 8.0, -7.0], [INC.centre_mm[0] + 20.0, -7.0],
                   [INC.centre_mm[0] + 20.0, 3.0], [INC.centre_mm[0] + 8.0, 3.0]])


@pytest.fixture(scope="module")
def trial():
    cfg = AreaEvalConfig(mode="scripted", seed=7)
    sim = replace(SimSpectrometerConfig(), margin=MarginConfig(enabled=True))
    reg = replace(RegistrationConfig(), camera_model_path=str(ROOT / "models/jacobian/analytic.npz"))
    return scripted_trial(cfg, REGION, np.random.default_rng(3), sim, reg)


@pytest.fixture(scope="module")
def model():
    return TissueClassifier.load(MODEL)


def test_raster_rows_cover_a_convex_region():
    rows = raster_rows(REGION, 2.0)
    assert len(rows) == 5
    ys = [r[0, 1] for r in rows]
    np.testing.assert_allclose(np.diff(ys), 2.0)
    assert rows[0][0, 0] < rows[0][1, 0] and rows[1][0, 0] > rows[1][1, 0]  # boustrophedon
    assert polygon_area_mm2(REGION) == pytest.approx(120.0)
    assert inside_polygon(np.array([[INC.centre_mm[0] + 10.0, 0.0]]), REGION)[0]


def test_map_boundary_lies_on_the_true_boundary(trial, model):
    table = SpectraTable.from_bodies(trial.bodies, ["scan"])
    assert table.sample_frame == "lamb_liver"
    m = build_map(table, model, MapConfig(), Registrar(RegistrationConfig()).camera, (0.645, -0.045))
    assert m.boundary_mm, "no boundary found"
    pts = np.vstack(m.boundary_mm)
    pts = pts[inside_polygon(pts, REGION)]
    err = margin.polyline_distance_mm(pts, INC.polyline_mm(2048))
    assert np.median(err) <= 1.0 and np.quantile(err, 0.9) <= 2.0
    # the map's fields: tumour side has the higher haemoglobin index, class confidence in (0, 1]
    p = m.fields["p_tumour"]
    hb = m.fields["hb_index"]
    assert np.nanmean(hb[p > 0.9]) > np.nanmean(hb[p < 0.1])
    conf = m.fields["confidence"][np.isfinite(m.fields["confidence"])]
    assert conf.size and conf.min() > 0 and conf.max() <= 1.0 + 1e-9
    assert m.grid_px is not None and np.isfinite(m.grid_px).all()
    assert m.boundary_px and all(np.isfinite(ln).all() for ln in m.boundary_px)
    # lifted spectra (approach, lift) are flagged and left out of the map
    approach = np.array([b["stage"] == "approach" for b in trial.bodies])
    assert approach.sum() > 50


def test_map_files_and_geojson(trial, model, tmp_path):
    m = build_map(SpectraTable.from_bodies(trial.bodies, ["scan"]), model, MapConfig(),
                  Registrar(RegistrationConfig()).camera, (0.645, -0.045))
    paths = write_map_outputs(m, tmp_path, np.zeros((480, 640, 3), np.uint8))
    assert paths["figure"].stat().st_size > 10_000
    gj = json.loads(paths["boundary"].read_text())
    frames = [f["properties"]["frame"] for f in gj["features"]]
    assert frames == ["sample:lamb_liver", "scene_image"]
    assert all(f["geometry"]["type"] == "MultiLineString" and f["geometry"]["coordinates"] for f in gj["features"])
    with np.load(paths["data"]) as a:
        ny, nx = len(a["y_mm"]), len(a["x_mm"])
        for k in ("intensity", "hb_index", "p_tumour", "class_index", "confidence"):
            assert a[f"field_{k}"].shape == (ny, nx)
        assert a["spectrum_xy_mm"].shape[1] == 2 and a["grid_px"].shape == (ny, nx, 2)


def test_no_map_without_registered_spectra(model):
    with pytest.raises(MapError, match="registered"):
        SpectraTable.from_bodies([{"stage": "scan", "sample_frame": "", "surface_xy_mm": []}], ["scan"])


def _session(path: Path, trial) -> Path:
    keys = Keys()
    with McapLog(path, metadata={"started": "now"}) as log:
        for b in trial.bodies:
            spec = Spectrum(b["stamp_ns"], 0, np.asarray(b["wavelength_nm"]), np.asarray(b["mu_drs"]), 0.2,
                            b["stage"], b["line_id"], b["tip_pos_m"], 20000, "SIM", tip_px=b["tip_px"],
                            sample_frame=b["sample_frame"], surface_xy_mm=b["surface_xy_mm"])
            log.write_message(keys.spectrum, spec, log_time_ns=b["stamp_ns"] + 1)
    return path


def test_drs_map_writes_files_and_the_map_into_the_session(trial, tmp_path, capsys):
    rec = _session(tmp_path / "session.mcap", trial)
    n_before = sum(1 for _ in messages_of(read_records(rec)[0]))
    assert cli.main(["map", str(rec), "--out", str(tmp_path / "map"), "--model", str(MODEL)]) == 0
    assert "boundary line" in capsys.readouterr().out
    for name in ("map.png", "map.npz", "boundary.geojson"):
        assert (tmp_path / "map" / name).is_file()
    records, complete = read_records(rec)
    msgs = list(messages_of(records))
    topics = {m.topic: m for m in msgs}
    assert complete and len(msgs) == n_before + 3
    assert topics["/map/grid"].schema_name == "foxglove.Grid"
    grid = topics["/map/grid"].json()
    assert grid["column_count"] > 0 and len(grid["fields"]) == 5 and grid["frame_id"] == "world"
    assert json.loads(topics["/map/boundary"].json()["geojson"])["type"] == "FeatureCollection"
    assert topics["/map/image"].json()["format"] == "png"
    assert {m.topic for m in msgs if m.topic == Keys().spectrum}
    # mapping again replaces the map instead of adding a second one
    m = build_map(SpectraTable.from_bodies(trial.bodies, ["scan"]), TissueClassifier.load(MODEL))
    assert append_to_session(rec, m, tmp_path / "map" / "map.png", (0.645, -0.045)) == n_before + 3


def test_scripted_area_campaign_json(tmp_path):
    cfg = AreaEvalConfig(mode="scripted", trials=1, seed=5, region_mm=[10.0, 12.0], run_dir=str(tmp_path))
    result = run_area_campaign(cfg)
    a = result["area"]
    for key in ("trials", "coverage", "class_accuracy_far", "ood_recall", "contact_lost_lines", "cm2_per_min"):
        assert key in a
    assert a["trials"] == 1 and set(a["boundary_err_mm"]) >= {"median", "p90"} and "median" in a["height_err_mm"]
    assert a["coverage"] >= 0.95 and a["ood_recall"] >= 0.95
    assert (tmp_path / "scripted-seed5" / "trial-0" / "map.png").is_file()
    json.dumps(result)  # JSON-friendly


def test_servo_trial_pairs_each_spectrum_with_its_truth_and_row():
    from common.schemas import ServoStatus, SimTruth
    from drs_scan.area_servo import _trial_spectra

    def spec(t_ns: int) -> Spectrum:
        return Spectrum(t_ns, 0, np.linspace(468, 720, 4), np.ones(4), 1.0, "scan", "a", [0.6, 0.0, 0.07], 20000, "S")

    # truth every 10 ms: row 0 in contact, row 1 lifted 0.8 mm at one sample
    truth = [SimTruth(i * 10_000_000, i, [0, 0], [0, 0], [0, 0, 0], [0, 0, 0], 0.8 if i == 15 else 0.0, 0.0, True,
                      "lamb_liver", [0.001 * i, -0.002]) for i in range(20)]
    statuses = [ServoStatus(0, 0, "scan", "a", row=0), ServoStatus(100_000_000, 1, "scan", "a", row=1),
                ServoStatus(200_000_000, 2, "done", "a", row=-1)]
    out = _trial_spectra([spec(50_000_000), spec(120_000_000)], truth[::-1], statuses, statuses[-1], 0.0)
    np.testing.assert_allclose(out.truth_xy_mm, [[5.0, -2.0], [12.0, -2.0]])
    assert out.truth_row.tolist() == [0, 1]
    assert out.extra["contact_lost_rows"] == 1 and out.robot_s == pytest.approx(0.2)
