"""The seed's processing: (R - D)/(W - D), Savitzky–Golay, band, intensity, fingerprint."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import savgol_filter

from common.errors import CalibrationError, ConfigError
from services.spectro.config import ProcessingConfig
from services.spectro.processing import SpectralProcessor, fingerprint, intensity

WL = np.linspace(340.0, 1000.0, 2048)


@pytest.fixture
def proc() -> SpectralProcessor:
    return SpectralProcessor(WL)


def test_band_is_468_to_720_nm(proc):
    assert proc.wavelength_nm[0] >= 468.0 and proc.wavelength_nm[-1] <= 720.0
    step = WL[1] - WL[0]
    assert proc.wavelength_nm[0] - 468.0 < step and 720.0 - proc.wavelength_nm[-1] < step


def test_known_reflectance_is_recovered(proc):
    dark = 1500.0 + 10 * np.sin(WL)
    white = dark + 30000.0 * np.exp(-((WL - 700) / 300) ** 2)
    truth = 0.2 + 0.3 * (WL - 340) / 660
    raw = dark + truth * (white - dark)
    p = proc.process(raw, dark, white)
    np.testing.assert_allclose(p.mu_drs[0], truth[proc.band], atol=1e-9)  # SG keeps a line exactly
    assert p.intensity[0] == pytest.approx(truth[proc.band].mean())
    assert np.linalg.norm(p.fingerprint[0]) == pytest.approx(1.0)
    assert not p.saturated[0]


def test_band_crop_with_margins_equals_smoothing_the_whole_spectrum(proc):
    rng = np.random.default_rng(0)
    dark = np.full(2048, 1000.0)
    white = np.full(2048, 41000.0)
    raw = dark + rng.uniform(0.1, 0.9, 2048) * 40000.0
    full = savgol_filter((raw - dark) / (white - dark), 21, 3, mode="interp")[proc.band]
    np.testing.assert_allclose(proc.process(raw, dark, white).mu_drs[0], full, atol=1e-12)


def test_a_band_at_the_detector_edge_is_smoothed_like_scipy_interp():
    wl = np.linspace(468.0, 600.0, 300)  # the band starts at pixel 0: no left margin
    proc = SpectralProcessor(wl)
    rng = np.random.default_rng(3)
    dark, white = np.zeros(300), np.full(300, 1000.0)
    raw = rng.uniform(100, 900, 300)
    full = savgol_filter(raw / 1000.0, 21, 3, mode="interp")[proc.band]
    np.testing.assert_allclose(proc.process(raw, dark, white).mu_drs[0], full, atol=1e-12)


def test_batches_equal_one_by_one(proc):
    rng = np.random.default_rng(1)
    dark = np.full(2048, 1000.0)
    white = np.full(2048, 30000.0)
    raw = dark + rng.uniform(0, 1, (16, 2048)) * 29000.0
    batch = proc.process(raw, dark, white)
    for i in range(16):
        one = proc.process(raw[i], dark, white)
        np.testing.assert_allclose(batch.mu_drs[i], one.mu_drs[0])
        assert batch.intensity[i] == pytest.approx(one.intensity[0])


def test_smoothing_reduces_noise(proc):
    rng = np.random.default_rng(2)
    dark, white = np.zeros(2048), np.full(2048, 10000.0)
    raw = 5000.0 + rng.normal(0, 100, 2048)
    mu = proc.process(raw, dark, white).mu_drs[0]
    assert mu.std() < 0.5 * (raw[proc.band] / 10000.0).std()


def test_saturated_raw_spectra_are_flagged(proc):
    dark, white = np.zeros(2048), np.full(2048, 60000.0)
    raw = np.full((2, 2048), 30000.0)
    raw[1, proc.band.start + 5] = 65535.0
    assert proc.process(raw, dark, white).saturated.tolist() == [False, True]


def test_fingerprint_and_intensity_definitions():
    mu = np.array([[1.0, 2.0, 2.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(fingerprint(mu), [[1 / 3, 2 / 3, 2 / 3], [0, 0, 0]])
    np.testing.assert_allclose(intensity(mu), [5 / 3, 0.0])


def test_wrong_pixel_count_and_bad_filter_are_refused(proc):
    with pytest.raises(CalibrationError):
        proc.process(np.ones(100), np.zeros(2048), np.ones(2048))
    with pytest.raises(ConfigError):
        SpectralProcessor(WL, ProcessingConfig(savgol_window_px=20))
    with pytest.raises(ConfigError):
        SpectralProcessor(WL, ProcessingConfig(band_min_nm=500.0, band_max_nm=501.0))
