"""deploy/servo.yaml mirrors the defaults; the estimator is chosen as configured."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.config import load_config
from common.errors import ConfigError
from services.servo.config import SEED_TUNING, ServoConfig
from services.servo.jacobian import save_estimator
from services.servo.jacobian.analytic import AnalyticJacobian
from services.servo.jacobian.kmeans import KMeansLls
from services.servo.service import build_estimator

ROOT = Path(__file__).resolve().parents[3]


def test_deploy_yaml_mirrors_the_defaults() -> None:
    assert load_config(ServoConfig, ROOT / "deploy" / "servo.yaml") == ServoConfig()


def test_seed_tuning_is_kept_beside_ours() -> None:
    assert [SEED_TUNING[s].h_star_mm for s in ("liver_phantom", "stomach_phantom", "rump_steak", "lamb_liver")] \
        == [0.0, -2.0, 0.0, 1.0]
    assert [SEED_TUNING[s].alpha for s in ("liver_phantom", "stomach_phantom", "rump_steak", "lamb_liver")] \
        == [0.2, 0.3, 0.4, 0.2]
    assert set(ServoConfig().mixer.samples) == set(SEED_TUNING)


def test_estimator_selection(tmp_path: Path) -> None:
    cfg = ServoConfig()
    cfg.jacobian.model_path = str(tmp_path / "missing.npz")
    assert isinstance(build_estimator(cfg.jacobian), AnalyticJacobian)  # logged fallback
    cfg.jacobian.allow_analytic_fallback = False
    with pytest.raises(ConfigError):
        build_estimator(cfg.jacobian)
    km = KMeansLls(np.zeros((2, 4)), np.ones((2, 3, 4)))
    save_estimator(km, tmp_path / "km.npz")
    cfg.jacobian.model_path = str(tmp_path / "km.npz")
    with pytest.raises(ConfigError):  # file holds kmeans-lls, config asks for gmm-lls
        build_estimator(cfg.jacobian)
    cfg.jacobian.method = "kmeans-lls"
    assert build_estimator(cfg.jacobian).method == "kmeans-lls"
    cfg.jacobian.method, cfg.jacobian.model_path = "analytic", ""
    est = build_estimator(cfg.jacobian)
    assert isinstance(est, AnalyticJacobian)
    assert est.depth_m == pytest.approx(np.linalg.norm(np.subtract(cfg.jacobian.camera.look_at_m,
                                                                   cfg.jacobian.camera.position_m)))
