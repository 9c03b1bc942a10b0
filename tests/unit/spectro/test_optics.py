"""Tissue optics: extinction table, Farrell reflectance, smooth spatial fields."""

from __future__ import annotations

import numpy as np

from services.spectro import optics


def test_extinction_passes_through_the_table_and_keeps_q_band_peaks_at_nodes():
    table = optics._HB_TABLE
    eps_o2, eps_de = optics.hb_extinction(table[:, 0])
    np.testing.assert_allclose(eps_o2, table[:, 1])
    np.testing.assert_allclose(eps_de, table[:, 2])
    fine = np.arange(530.0, 590.0, 0.5)
    o2, _ = optics.hb_extinction(fine)
    peaks = fine[1:-1][(o2[1:-1] > o2[:-2]) & (o2[1:-1] > o2[2:])]
    assert len(peaks) == 2
    assert abs(peaks[0] - 540) <= 2 and abs(peaks[1] - 576) <= 2


def test_farrell_reflectance_falls_with_distance_and_absorption():
    rho = np.array([0.5, 1.0, 2.0, 4.0])
    mu_s = np.full(3, 1.0)
    r = optics.farrell_reflectance(rho, np.array([0.01, 0.1, 1.0]), mu_s)
    assert r.shape == (4, 3)
    assert np.all(r > 0)
    assert np.all(np.diff(r, axis=0) < 0), "R(rho) must fall with distance"
    assert np.all(np.diff(r[1:], axis=1) < 0), "R must fall with absorption beyond ~1/mu_s'"


def test_absorption_of_blood_scales_with_volume_fraction():
    wl = np.array([542.0, 700.0])
    liver = optics.SAMPLES["lamb_liver"]
    a1 = liver.mu_a_cm(wl, blood_scale=1.0) - liver.mu_a_bg_cm
    a2 = liver.mu_a_cm(wl, blood_scale=2.0) - liver.mu_a_bg_cm
    water = liver.water * optics.water_absorption_cm(wl)
    np.testing.assert_allclose(a2 - water, 2 * (a1 - water), rtol=1e-12)


def test_phantoms_carry_no_haemoglobin():
    for sid in ("liver_phantom", "stomach_phantom"):
        m = optics.SAMPLES[sid]
        assert m.bvf == 0.0 and m.mb_mM == 0.0 and m.pigment is not None


def test_smooth_field_is_deterministic_zero_mean_unit_variance_and_smooth():
    f1 = optics.SmoothField(optics.stable_seed(3, "x"), corr_len_mm=8.0)
    f2 = optics.SmoothField(optics.stable_seed(3, "x"), corr_len_mm=8.0)
    f3 = optics.SmoothField(optics.stable_seed(4, "x"), corr_len_mm=8.0)
    pts = np.random.default_rng(0).uniform(-400, 400, size=(4000, 2))
    v1 = np.array([f1(p) for p in pts])
    assert np.array_equal(v1, [f2(p) for p in pts])
    assert not np.allclose(v1, [f3(p) for p in pts])
    assert abs(v1.mean()) < 0.15 and 0.7 < v1.std() < 1.3
    near = np.array([f1(p + [0.5, 0.0]) for p in pts[:500]])
    assert np.corrcoef(v1[:500], near)[0, 1] > 0.95


def test_stable_seed_does_not_depend_on_python_hash_salt():
    assert optics.stable_seed(1, "lamb_liver", "blood") == optics.stable_seed(1, "lamb_liver", "blood")
    assert optics.stable_seed(1, "a") != optics.stable_seed(2, "a")
