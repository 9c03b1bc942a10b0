"""The three inverse-Jacobian estimators on synthetic data with a known Jacobian."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import ConfigError, ValidationError
from services.servo.camera import PinholeCamera, calibrate_dlt
from services.servo.jacobian import fit_estimator, load_estimator, save_estimator
from services.servo.jacobian.analytic import AnalyticJacobian
from services.servo.jacobian.base import weighted_lls
from services.servo.jacobian.gmm import GmmLls, blend_weights
from services.servo.jacobian.kmeans import KMeansLls

CAM = PinholeCamera.look_at(fx_px=1100, fy_px=1100, cx_px=320, cy_px=240,
                            position_m=np.array([0.6, -0.45, 0.45]), target_m=np.array([0.6, 0.0, 0.1]))
SURFACE_Z = 0.1


def features_at(x: np.ndarray) -> np.ndarray:
    """(N, 4) tip and light pixels of tips at x (N, 3) above a flat surface."""
    light = x.copy()
    light[:, 2] = SURFACE_Z
    return np.hstack([CAM.project(x), CAM.project(light)])


def true_jacobian(x: np.ndarray) -> np.ndarray:
    """(4, 3) exact d(features)/d(tip position) at x (3,)."""
    eps = 1e-6
    cols = [(features_at((x + eps * e)[None])[0] - features_at((x - eps * e)[None])[0]) / (2 * eps)
            for e in np.eye(3)]
    return np.stack(cols, 1)


def camera_data(n: int, seed: int, noise_px_s: float = 0.0):
    rng = np.random.default_rng(seed)
    x = rng.uniform([0.56, -0.04, SURFACE_Z + 0.001], [0.64, 0.04, SURFACE_Z + 0.035], (n, 3))
    v = rng.normal(0, 0.01, (n, 3))
    s = features_at(x)
    s_dot = np.stack([true_jacobian(xi) @ vi for xi, vi in zip(x, v, strict=True)])
    return x, s, s_dot + rng.normal(0, noise_px_s, s_dot.shape), v


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def test_lls_recovers_a_constant_inverse_jacobian() -> None:
    rng = np.random.default_rng(0)
    J = rng.normal(0, 2000, (4, 3))
    v = rng.normal(0, 0.01, (500, 3))
    s_dot = v @ J.T + rng.normal(0, 0.05, (500, 4))
    assert rel_err(weighted_lls(s_dot, v), np.linalg.pinv(J)) < 0.01


@pytest.mark.parametrize("method", ["gmm-lls", "kmeans-lls"])
def test_cluster_methods_recover_a_constant_jacobian(method: str) -> None:
    rng = np.random.default_rng(1)
    J = rng.normal(0, 2000, (4, 3))
    s = rng.uniform(0, 400, (600, 4))
    v = rng.normal(0, 0.01, (600, 3))
    s_dot = v @ J.T + rng.normal(0, 0.05, (600, 4))
    est = fit_estimator(method, s, s_dot, v, np.zeros((600, 3)), n_clusters=4)
    for probe in s[:20]:
        assert rel_err(est.inverse(probe), np.linalg.pinv(J)) < 0.02


@pytest.mark.parametrize("method", ["gmm-lls", "kmeans-lls"])
def test_cluster_methods_recover_the_camera_jacobian(method: str) -> None:
    x, s, s_dot, v = camera_data(2000, seed=2, noise_px_s=0.5)
    est = fit_estimator(method, s, s_dot, v, x, n_clusters=6)
    x_test, s_test, _, _ = camera_data(50, seed=3)
    errs = [rel_err(est.inverse(si), np.linalg.pinv(true_jacobian(xi))) for xi, si in zip(x_test, s_test, strict=True)]
    assert np.median(errs) < 0.10
    # ... and the estimated J⁺ is a usable IBVS inverse: J⁺ J close to identity
    for xi, si in zip(x_test, s_test, strict=True):
        assert np.all(np.linalg.eigvals(est.inverse(si) @ true_jacobian(xi)).real > 0.5)


def test_gmm_posterior_matches_scikit_learn() -> None:
    from sklearn.mixture import GaussianMixture

    x, s, s_dot, v = camera_data(400, seed=4)
    est = GmmLls.fit(s, s_dot, v, n_clusters=3, seed=0)
    gm = GaussianMixture(3, covariance_type="full", reg_covar=1.0, random_state=0, n_init=2, max_iter=300).fit(s)
    ours = est.gmm.posterior(s[:50])
    theirs = gm.predict_proba(s[:50])
    assert np.allclose(ours, theirs, atol=1e-6)


def test_softmax_of_probabilities_is_a_heavily_smoothed_blend() -> None:
    post = np.array([[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    w = blend_weights(post)  # the seed's eq. 4, T = 1
    assert w.max() / w.min() == pytest.approx(np.e)
    assert w[0, 0] == pytest.approx(np.e / (np.e + 7))
    assert blend_weights(post, temperature=0.01)[0, 0] > 0.999  # T → 0: hard assignment
    assert np.array_equal(blend_weights(post, blend="posterior"), post)
    with pytest.raises(ValidationError):
        blend_weights(post, blend="argmax")


def test_gmm_blend_is_continuous_where_kmeans_switches() -> None:
    x, s, s_dot, v = camera_data(1500, seed=5, noise_px_s=0.5)
    gmm = fit_estimator("gmm-lls", s, s_dot, v, x, n_clusters=6)
    km = fit_estimator("kmeans-lls", s, s_dot, v, x, n_clusters=6)
    path = np.linspace(s.min(0) + 20, s.max(0) - 20, 400)
    jumps_g = [np.linalg.norm(gmm.inverse(b) - gmm.inverse(a)) for a, b in zip(path[:-1], path[1:], strict=True)]
    jumps_k = [np.linalg.norm(km.inverse(b) - km.inverse(a)) for a, b in zip(path[:-1], path[1:], strict=True)]
    assert max(jumps_k) > 5 * max(jumps_g)  # KMeans jumps at a border, GMM-LLS moves smoothly


def test_analytic_with_the_known_camera_matches_the_projection() -> None:
    x0 = np.array([0.6, 0.01, SURFACE_Z + 0.02])
    est = AnalyticJacobian(CAM, float(CAM.depth_m(x0[None])[0]), "surface")
    s0 = features_at(x0[None])[0]
    J = est.jacobian(s0)
    Jt = true_jacobian(x0)
    assert rel_err(J[:2], Jt[:2]) < 1e-6  # the tip at its true depth: exact
    assert rel_err(J[2:], Jt[2:]) < 0.05  # the light is a little deeper than the tip
    assert np.allclose(J[2:, 2], 0.0)  # surface model: the light ignores v_z
    rigid = AnalyticJacobian(CAM, est.depth_m, "rigid").jacobian(s0)
    assert not np.allclose(rigid[2:, 2], 0.0)


def test_analytic_calibrated_from_tip_data() -> None:
    x, s, s_dot, v = camera_data(300, seed=6)
    est = fit_estimator("analytic", s, s_dot, v, x)
    assert isinstance(est, AnalyticJacobian)
    assert np.allclose(est.camera.K, CAM.K, rtol=1e-4, atol=1e-3)
    assert np.allclose(est.camera.R, CAM.R, atol=1e-5)


def test_dlt_refuses_degenerate_points() -> None:
    from common.errors import CalibrationError

    flat = np.random.default_rng(0).uniform(0, 1, (20, 3))
    flat[:, 2] = 0.1
    with pytest.raises(CalibrationError):
        calibrate_dlt(flat, CAM.project(flat))
    with pytest.raises(CalibrationError):
        calibrate_dlt(flat[:4], CAM.project(flat[:4]))


@pytest.mark.parametrize("method", ["gmm-lls", "kmeans-lls", "analytic"])
def test_save_load_round_trip(method: str, tmp_path) -> None:
    x, s, s_dot, v = camera_data(300, seed=7)
    est = fit_estimator(method, s, s_dot, v, x, n_clusters=3)
    path = save_estimator(est, tmp_path / f"{method}.npz", meta={"note": "test"})
    back = load_estimator(path)
    assert back.method == method
    for probe in s[:5]:
        assert np.array_equal(back.inverse(probe), est.inverse(probe))
    with np.load(path, allow_pickle=False) as z:  # plain arrays only
        assert str(z["meta_note"]) == "test"


def test_load_rejects_missing_and_foreign_files(tmp_path) -> None:
    with pytest.raises(ConfigError):
        load_estimator(tmp_path / "none.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ConfigError):
        load_estimator(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", method=np.array("magic"), format_version=np.array(1))
    with pytest.raises(ConfigError):
        load_estimator(tmp_path / "other.npz")


def test_bad_inputs_are_named_errors() -> None:
    with pytest.raises(ValidationError):
        fit_estimator("newton", np.zeros((10, 4)), np.zeros((10, 4)), np.zeros((10, 3)), np.zeros((10, 3)))
    with pytest.raises(ValidationError):
        KMeansLls.fit(np.zeros((10, 4)), np.zeros((10, 4)), np.zeros((10, 3)), n_clusters=8)
    est = AnalyticJacobian(CAM, 0.5)
    with pytest.raises(ValidationError):
        est.inverse(np.array([1.0, np.nan, 2.0, 3.0]))


def test_forward_fit_is_unbiased_where_the_inverse_fit_is_attenuated_by_feature_noise() -> None:
    """Noise in ṡ (feature noise over short windows) shrinks an LLS of v on ṡ towards zero
    (errors in variables); fitting ṡ on the nearly exact v and pseudo-inverting does not."""
    from services.servo.jacobian.base import weighted_forward_lls

    rng = np.random.default_rng(4)
    J = true_jacobian(np.array([0.6, 0.0, SURFACE_Z + 0.01]))
    v = rng.normal(0, 0.01, (4000, 3))
    clean = v @ J.T
    s_dot = clean + rng.normal(0, 0.6 * clean.std(), clean.shape)  # R² of the inverse fit ~0.7
    inverse, forward = weighted_lls(s_dot, v), weighted_forward_lls(s_dot, v)
    gain_inv = np.linalg.eigvals(inverse @ J).real
    gain_fwd = np.linalg.eigvals(forward @ J).real
    assert gain_inv.max() < 0.9  # J⁺J well below the identity: every direction attenuated
    assert np.allclose(np.sort(gain_fwd), 1.0, atol=0.03)
    assert rel_err(forward, np.linalg.pinv(J)) < 0.03 < 0.1 < rel_err(inverse, np.linalg.pinv(J))


@pytest.mark.parametrize("method", ["gmm-lls", "kmeans-lls"])
def test_cluster_methods_take_the_forward_fit(method: str) -> None:
    x, s, s_dot, v = camera_data(1500, 6, noise_px_s=2.0)
    est = fit_estimator(method, s, s_dot, v, x, n_clusters=4, fit="forward")
    errs = [rel_err(est.inverse(si), np.linalg.pinv(true_jacobian(xi))) for si, xi in zip(s[:50], x[:50], strict=True)]
    assert np.median(errs) < 0.1
    with pytest.raises(ValidationError, match="unknown LLS fit"):
        fit_estimator(method, s, s_dot, v, x, n_clusters=4, fit="sideways")
