"""The seed's spectral processing, vectorised over batches of spectra.

``mu_DRS = (R - D) / (W - D)`` with dark ``D`` and white ``W`` references, Savitzky–Golay
smoothing along wavelength, then only ``band_min_nm``..``band_max_nm`` (468–720 nm) is kept.
Intensity ``mu_i`` is the mean of ``mu_DRS`` over the band's channels; the fingerprint is
``mu_f = mu_DRS / ||mu_DRS||_2``.

Smoothing runs on the band plus half a filter window on each side (where the detector has
them), so the band's values equal those of smoothing the whole spectrum, at a third of the cost.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_filter

from common.errors import CalibrationError, ConfigError

from .config import ProcessingConfig


@dataclass
class Processed:
    """Processed spectra: ``mu_drs`` and ``fingerprint`` (N, M) on ``wavelength_nm`` (M,),
    ``intensity`` (N,), ``saturated`` (N,) True where a raw band pixel reached full scale."""

    wavelength_nm: np.ndarray
    mu_drs: np.ndarray
    intensity: np.ndarray
    fingerprint: np.ndarray
    saturated: np.ndarray


def fingerprint(mu_drs: np.ndarray) -> np.ndarray:
    """``mu / ||mu||_2`` along the last axis (zero rows stay zero)."""
    mu = np.asarray(mu_drs, dtype=np.float64)
    norm = np.linalg.norm(mu, axis=-1, keepdims=True)
    return np.divide(mu, norm, out=np.zeros_like(mu), where=norm > 0)


def intensity(mu_drs: np.ndarray) -> np.ndarray:
    """``mu_i``: mean of ``mu_DRS`` over channels (last axis)."""
    return np.asarray(mu_drs, dtype=np.float64).mean(axis=-1)


class SpectralProcessor:
    """Processing for one wavelength calibration (one device).

    ``wavelength_nm`` (P,) of the raw pixels. The band must hold at least one filter window.
    """

    def __init__(self, wavelength_nm: np.ndarray, cfg: ProcessingConfig | None = None,
                 max_counts: float = 65535.0) -> None:
        self.cfg = cfg or ProcessingConfig()
        wl = np.asarray(wavelength_nm, dtype=np.float64)
        self.pixels = wl.shape[0]
        self.max_counts = max_counts
        band = np.flatnonzero((wl >= self.cfg.band_min_nm) & (wl <= self.cfg.band_max_nm))
        w, po = self.cfg.savgol_window_px, self.cfg.savgol_polyorder
        if w % 2 == 0 or w < 3 or po >= w:
            raise ConfigError(f"savgol window {w} must be odd, >= 3 and > polyorder {po}")
        if band.size < w:
            raise ConfigError(
                f"band {self.cfg.band_min_nm}-{self.cfg.band_max_nm} nm has {band.size} pixels, "
                f"fewer than the filter window {w}")
        half = w // 2
        self.band = slice(int(band[0]), int(band[-1]) + 1)
        self._lo = max(int(band[0]) - half, 0)
        self._hi = min(int(band[-1]) + 1 + half, self.pixels)
        self.wavelength_nm = wl[self.band].copy()
        # with full margins the filter's edge handling only touches discarded points: use the
        # plain convolution (fast); at a detector edge fit the edge polynomials as scipy does
        full_margins = self._lo == int(band[0]) - half and self._hi == int(band[-1]) + 1 + half
        self._mode = "nearest" if full_margins else "interp"

    def smooth(self, x: np.ndarray) -> np.ndarray:
        """Savitzky–Golay along the last axis of (N, L) of the band plus its margins."""
        return savgol_filter(x, self.cfg.savgol_window_px, self.cfg.savgol_polyorder, axis=-1, mode=self._mode)

    def mu(self, raw: np.ndarray, dark: np.ndarray, white: np.ndarray) -> np.ndarray:
        """Smoothed ``(R - D) / (W - D)`` on the band, (N, M) for raw (N, P) or (P,)."""
        r = np.atleast_2d(np.asarray(raw, dtype=np.float64))
        if r.shape[1] != self.pixels:
            raise CalibrationError(f"spectrum has {r.shape[1]} pixels, processor expects {self.pixels}")
        d = np.asarray(dark, dtype=np.float64)[self._lo:self._hi]
        wd = np.asarray(white, dtype=np.float64)[self._lo:self._hi] - d
        rel = (r[:, self._lo:self._hi] - d) / wd
        sm = self.smooth(rel)
        start = self.band.start - self._lo
        return sm[:, start:start + self.wavelength_nm.shape[0]]

    def process(self, raw: np.ndarray, dark: np.ndarray, white: np.ndarray) -> Processed:
        """Full processing of raw counts (N, P) or (P,) with references ``dark``, ``white`` (P,)."""
        r = np.atleast_2d(np.asarray(raw, dtype=np.float64))
        mu = self.mu(r, dark, white)
        saturated = np.asarray((r[:, self.band] >= self.max_counts).any(axis=1))
        return Processed(self.wavelength_nm, mu, intensity(mu), fingerprint(mu), saturated)
