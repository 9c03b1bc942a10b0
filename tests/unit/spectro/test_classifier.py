"""The tissue classifier: features, training on labelled twin spectra, OOD flag, the model file,
and the shipped model's metrics."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from common.errors import ConfigError
from services.spectro.classifier import GRID_NM, TissueClassifier, features
from services.spectro.tissue_data import AIR, TISSUES, DataConfig, evaluate, generate, train

ROOT = Path(__file__).resolve().parents[3]
SMALL = DataConfig(per_tissue=150, lifted_per_tissue=40, unknown=40)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple[TissueClassifier, dict]:
    out = tmp_path_factory.mktemp("clf") / "classifier.npz"
    metrics = train(out, SMALL, command="pytest")
    return TissueClassifier.load(out), metrics


def test_features_are_level_free_shape_plus_the_level():
    wl = np.linspace(460, 725, 800)
    mu = 0.2 + 0.1 * np.sin(wl / 30.0)
    f1, f2 = features(wl, mu), features(wl, 3.0 * mu)
    assert f1.shape == (1, len(GRID_NM) + 1)
    np.testing.assert_allclose(f1[0, :-1], f2[0, :-1], atol=1e-9)  # shape unchanged by the level
    assert f2[0, -1] - f1[0, -1] == pytest.approx(np.log(3.0))
    with pytest.raises(ConfigError, match="nm"):
        features(np.linspace(500, 700, 100), np.ones(100))


def test_trained_classifier_meets_the_targets_on_an_unseen_sim_seed(trained):
    model, metrics = trained
    test = metrics["test"]
    assert sorted(model.classes) == sorted((*TISSUES, AIR)) and model.ood_classes == [AIR]
    assert test["accuracy"] >= 0.95
    assert min(test["accuracy_per_class"].values()) >= 0.9
    assert test["ood_recall_lifted_ge_3mm"] >= 0.95
    assert test["false_ood_rate_contact"] <= 0.05
    assert metrics["command"] == "pytest"


def test_lifted_probe_is_flagged_and_contact_is_not(trained):
    model, _ = trained
    data = generate((301,), DataConfig(per_tissue=30, lifted_per_tissue=30, unknown=10), rng_seed=9)
    pred = model.predict(data["wavelength_nm"], data["mu"])
    lifted = (data["kind"] == "lifted") & (data["height_mm"] >= 3.0)
    contact = data["kind"] == "contact"
    assert pred.ood[lifted].mean() >= 0.9
    assert pred.ood[contact].mean() <= 0.1
    assert np.all((pred.probability > 0) & (pred.probability <= 1))
    np.testing.assert_allclose(pred.proba.sum(1), 1.0)


def test_model_file_round_trip_and_refusals(trained, tmp_path):
    model, _ = trained
    data = generate((302,), DataConfig(per_tissue=10, lifted_per_tissue=5, unknown=5), rng_seed=3)
    path = model.save(tmp_path / "m.npz")
    again = TissueClassifier.load(path)
    a, b = model.predict(data["wavelength_nm"], data["mu"]), again.predict(data["wavelength_nm"], data["mu"])
    np.testing.assert_array_equal(a.label, b.label)
    np.testing.assert_array_equal(a.ood, b.ood)
    assert evaluate(again, data)["n"]["contact"] == len(TISSUES) * 10
    with pytest.raises(ConfigError, match="drs train classifier"):
        TissueClassifier.load(tmp_path / "missing.npz")


def test_shipped_model_loads_and_its_metrics_meet_the_targets():
    path = ROOT / "models" / "tissue" / "classifier.npz"
    model = TissueClassifier.load(path)
    metrics = json.loads(Path(str(path) + ".json").read_text())
    assert metrics["command"].startswith("drs ") and "train classifier" in metrics["command"]
    assert metrics["test"]["accuracy"] >= 0.95
    assert metrics["test"]["ood_recall_lifted_ge_3mm"] >= 0.95
    assert set(metrics["sim_seeds"]["train"]).isdisjoint(range(0, 100))  # never an evaluation seed
    assert "tumour" in model.classes
