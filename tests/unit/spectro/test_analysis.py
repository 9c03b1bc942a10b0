"""Manual vs automatic comparison: metric definitions, filters, the table and the plots."""

from __future__ import annotations

import numpy as np
import pytest

from common.schemas import Spectrum
from services.spectro import analysis
from services.spectro.processing import fingerprint

WL = np.linspace(468.0, 720.0, 120)


def _spectra(mus: np.ndarray, stage: str, sample: str = "rump_steak", wl: np.ndarray = WL) -> list[Spectrum]:
    return [Spectrum(i, i, wl, mu, float(mu.mean()), stage, "L", [0.0, 0.0, 0.0], 20000, "SIM:1",
                     sample_id=sample) for i, mu in enumerate(mus)]


def _set(seed: int, n: int = 40, scale: float = 1.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = 0.2 + 0.2 * np.tanh((WL - 590) / 15)
    return scale * (base + rng.normal(0, 0.01, (n, WL.size)))


def test_identical_sets_give_zero_difference_and_the_defined_sigma():
    mus = _set(0)
    (r,) = analysis.compare(_spectra(mus, "manual"), _spectra(mus, "scan"))
    assert r.rmse == pytest.approx(0.0, abs=1e-15) and r.angle_deg == pytest.approx(0.0, abs=1e-5)
    fps = fingerprint(mus)
    assert r.sigma_manual == pytest.approx(fps.std(axis=0, ddof=1).mean())
    assert r.sigma_auto == r.sigma_manual
    assert r.intensity_pct_manual == pytest.approx(np.percentile(mus.mean(axis=1), [25, 50, 75]).tolist())


def test_brightness_changes_intensity_but_not_fingerprint_metrics():
    mus = _set(1)
    (r,) = analysis.compare(_spectra(mus, "manual"), _spectra(mus * 1.7, "scan"))
    assert r.rmse == pytest.approx(0.0, abs=1e-12)
    assert r.sigma_auto == pytest.approx(r.sigma_manual)
    np.testing.assert_allclose(r.intensity_pct_auto, 1.7 * np.asarray(r.intensity_pct_manual))


def test_rmse_and_angle_of_a_known_shape_difference():
    mus_m = _set(2)
    mus_a = _set(3) * (1 + 0.1 * np.sin(WL / 20))
    (r,) = analysis.compare(_spectra(mus_m, "manual"), _spectra(mus_a, "scan"))
    mean_m, mean_a = fingerprint(mus_m).mean(0), fingerprint(mus_a).mean(0)
    assert r.rmse == pytest.approx(np.sqrt(np.mean((mean_a - mean_m) ** 2)))
    cos = mean_a @ mean_m / np.linalg.norm(mean_a) / np.linalg.norm(mean_m)
    assert r.angle_deg == pytest.approx(np.degrees(np.arccos(cos)))
    assert r.rmse > 1e-4 and r.angle_deg > 0.1
    assert r.n_channels == WL.size
    assert r.rmse_l2 == pytest.approx(np.linalg.norm(mean_a - mean_m))
    assert r.rmse_l2 == pytest.approx(r.rmse * np.sqrt(WL.size))
    # unit-norm means: the norm of the difference is the chord of the angle between them
    assert r.rmse_l2 == pytest.approx(2 * np.sin(np.radians(r.angle_deg) / 2), rel=0.02)


def test_only_scan_spectra_of_auto_files_count_and_manual_falls_back_to_all():
    good, bad = _set(4, 20), _set(5, 20, scale=3.0) * (1 + 0.5 * np.cos(WL / 10))
    auto = _spectra(good, "scan") + _spectra(bad, "approach")
    manual_untagged = _spectra(good, "unknown")
    (r,) = analysis.compare(manual_untagged, auto)
    assert r.n_auto == 20 and r.n_manual == 20 and r.rmse == pytest.approx(0.0, abs=1e-12)
    (r_any,) = analysis.compare(manual_untagged, auto, auto_stage="any")
    assert r_any.n_auto == 40 and r_any.rmse > 1e-3
    with pytest.raises(analysis.AnalysisError):
        analysis.compare(manual_untagged, auto, manual_fallback=False)


def test_samples_are_compared_separately_and_saturated_spectra_dropped():
    m = _spectra(_set(6), "manual", "lamb_liver") + _spectra(_set(7), "manual", "liver_phantom")
    a = _spectra(_set(8), "scan", "lamb_liver") + _spectra(_set(9), "scan", "stomach_phantom")
    a[0].saturated = True
    results = analysis.compare(m, a)
    assert [r.sample_id for r in results] == ["lamb_liver"]
    assert results[0].n_auto == 39
    with pytest.raises(analysis.AnalysisError, match="no sample in both"):
        analysis.compare(_spectra(_set(6), "manual", "a"), _spectra(_set(6), "scan", "b"))


def test_spectra_on_another_grid_are_resampled():
    fine = np.linspace(468.0, 720.0, 400)
    mus = _set(10)
    resampled = np.stack([np.interp(fine, WL, mu) for mu in mus])
    (r,) = analysis.compare(_spectra(mus, "manual"), _spectra(resampled, "scan", wl=fine))
    assert r.rmse < 1e-4


def test_a_coarser_common_grid_scales_sigma_by_the_channel_count():
    mus = _set(15, n=200)
    (native,) = analysis.compare(_spectra(mus, "manual"), _spectra(mus, "scan"))
    (coarse,) = analysis.compare(_spectra(mus, "manual"), _spectra(mus, "scan"), grid_step_nm=8.4)
    n = len(coarse.wavelength_nm)
    assert np.all(np.diff(coarse.wavelength_nm) == pytest.approx(8.4)) and 25 <= n <= 31
    ratio = coarse.sigma_manual / native.sigma_manual
    # unit-norm fingerprints: per-channel values (and their spread) grow as sqrt(N / n); linear
    # interpolation between two noisy channels averages some noise away (down to 1/sqrt(2))
    assert 0.7 * np.sqrt(WL.size / n) < ratio < 1.05 * np.sqrt(WL.size / n)


def test_report_has_the_seed_table_and_plots(tmp_path):
    m = _spectra(_set(11), "manual", "lamb_liver") + _spectra(_set(12, scale=0.5), "manual", "rump_steak")
    a = _spectra(_set(13), "scan", "lamb_liver") + _spectra(_set(14, scale=0.5), "scan", "rump_steak")
    results = analysis.compare(m, a)
    paths = analysis.write_report(results, tmp_path)
    md = paths["markdown"].read_text()
    assert "| Lamb Liver |" in md and "| Rump Steak |" in md and "RMSE (×10⁻³)" in md
    row = next(line for line in md.splitlines() if line.startswith("| Lamb Liver | "))
    r = results[0]
    assert f"{r.rmse * 1e3:.3f}" in row and f"{r.angle_deg:.3f}" in row and f"{r.rmse_l2 * 1e3:.2f} |" in row
    lower = min(r.sigma_manual, r.sigma_auto)
    assert f"**{lower * 1e2:.2f}**" in row
    for key in ("fingerprint_png", "intensity_png"):
        assert paths[key].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
