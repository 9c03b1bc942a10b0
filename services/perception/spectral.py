"""The seed's spectral baseline: contact height from the DRS spectrum with a 1-D ResNet.

Input: ``mu_drs`` resampled to ``n_bins`` wavelengths on [``wl_min_nm``, ``wl_max_nm``] and
standardised per bin with the training set's mean and standard deviation (stored in the
checkpoint's ``meta["norm"]``). It is evaluated beside the image-based regressor, not used by
the service.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from . import checkpoint
from .config import SpectralSpec


def resample(wavelength_nm: np.ndarray, spectra: np.ndarray, spec: SpectralSpec) -> np.ndarray:
    """Spectra (N, L) on ``wavelength_nm`` (L,) → (N, n_bins) on the spec's grid (linear interpolation)."""
    grid = np.linspace(spec.wl_min_nm, spec.wl_max_nm, spec.n_bins)
    wl = np.asarray(wavelength_nm, dtype=np.float64)
    return np.stack([np.interp(grid, wl, s) for s in np.asarray(spectra, dtype=np.float64)]).astype(np.float32)


class SpectralBaseline:
    """A trained 1-D ResNet with its input normalisation."""

    def __init__(
        self, model: torch.nn.Module, spec: SpectralSpec, mean: np.ndarray, std: np.ndarray, device: str = "cpu"
    ) -> None:
        self.model, self.spec, self.device = model, spec, device
        self.mean, self.std = np.asarray(mean, np.float32), np.asarray(std, np.float32)

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu") -> SpectralBaseline:
        """Load ``spectral.pt``."""
        model, spec, meta = checkpoint.load(path, device)
        norm = meta.get("norm", {})
        return cls(model, spec, np.asarray(norm["mean"]), np.asarray(norm["std"]), device)

    def inputs(self, wavelength_nm: np.ndarray, spectra: np.ndarray) -> torch.Tensor:
        """The network input (N, 1, n_bins) for raw spectra."""
        x = (resample(wavelength_nm, spectra, self.spec) - self.mean) / self.std
        return torch.from_numpy(x).unsqueeze(1).to(self.device)

    @torch.inference_mode()
    def predict_mm(self, wavelength_nm: np.ndarray, spectra: np.ndarray, batch: int = 256) -> np.ndarray:
        """Contact height (mm) for each spectrum."""
        x = self.inputs(wavelength_nm, spectra)
        y = torch.cat([self.model(x[i : i + batch]) for i in range(0, len(x), batch)]).cpu().numpy()
        return y * self.spec.scale_mm + self.spec.offset_mm
