"""The seed's spectral baseline: contact height from the DRS spectrum with a 1-D ResNet.

Input: ``mu_drs`` resampled to ``n_bins`` wavelengths on [``wl_min_nm``, ``wl_max_nm``] and
standardised per bin with the training set's mean and standard deviation (stored in the
checkpoint's ``meta["norm"]`` and copied into its export's metadata). It is evaluated beside the
image-based regressor, not used by the service; like the service's networks it runs in the
configured runtime (the exported ``spectral.onnx`` by default, no torch).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .config import PerceptionConfig, SpectralSpec
from .pipeline import Net


def resample(wavelength_nm: np.ndarray, spectra: np.ndarray, spec: SpectralSpec) -> np.ndarray:
    """Spectra (N, L) on ``wavelength_nm`` (L,) → (N, n_bins) on the spec's grid (linear interpolation)."""
    grid = np.linspace(spec.wl_min_nm, spec.wl_max_nm, spec.n_bins)
    wl = np.asarray(wavelength_nm, dtype=np.float64)
    return np.stack([np.interp(grid, wl, s) for s in np.asarray(spectra, dtype=np.float64)]).astype(np.float32)


class SpectralBaseline:
    """A trained 1-D ResNet (a :data:`~.pipeline.Net` on (N, 1, n_bins)) with its input normalisation."""

    def __init__(self, net: Net, spec: SpectralSpec, mean: np.ndarray, std: np.ndarray, batch: int = 256) -> None:
        self.net, self.spec, self.batch = net, spec, batch
        """``batch``: spectra per network call (1 for an export of fixed batch 1)."""
        self.mean, self.std = np.asarray(mean, np.float32), np.asarray(std, np.float32)

    @classmethod
    def load(cls, models_dir: str | Path, cfg: PerceptionConfig | None = None) -> SpectralBaseline:
        """The baseline of ``models_dir`` in ``cfg.runtime`` (default: ONNX Runtime on the CPU):
        ``spectral.onnx`` with its metadata, or with ``runtime: torch`` ``spectral.pt``."""
        cfg = cfg or PerceptionConfig(models_dir=str(models_dir))
        if cfg.runtime == "torch":
            from . import checkpoint
            from .torch_nets import TorchNet

            model, spec, meta = checkpoint.load(checkpoint.path_for(models_dir, "spectral"), cfg.device)
            norm = meta.get("norm", {})
            return cls(TorchNet(model, cfg.device), spec, np.asarray(norm["mean"]), np.asarray(norm["std"]))
        from .runtime import ExportInfo, check_fresh, exported_net

        net, spec = exported_net(models_dir, "spectral", cfg)
        check_fresh(models_dir, ["spectral"])
        info = ExportInfo.read(models_dir, "spectral")
        batch = int(info.input_shape[0]) if isinstance(info.input_shape[0], int) else 256
        return cls(net, spec, np.asarray(info.norm["mean"]), np.asarray(info.norm["std"]), batch)

    def inputs(self, wavelength_nm: np.ndarray, spectra: np.ndarray) -> np.ndarray:
        """The network input (N, 1, n_bins) float32 for raw spectra."""
        x = (resample(wavelength_nm, spectra, self.spec) - self.mean) / self.std
        return np.ascontiguousarray(x[:, None, :], np.float32)

    def predict_mm(self, wavelength_nm: np.ndarray, spectra: np.ndarray) -> np.ndarray:
        """Contact height (mm) for each spectrum."""
        x, batch = self.inputs(wavelength_nm, spectra), self.batch
        y = np.concatenate([np.asarray(self.net(x[i : i + batch])).reshape(-1) for i in range(0, len(x), batch)])
        return y * self.spec.scale_mm + self.spec.offset_mm
