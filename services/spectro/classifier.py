"""Tissue classifier on processed spectra: features, a scikit-learn pipeline, and an
out-of-distribution (OOD) flag.

Pipeline (fitted by :func:`fit` with scikit-learn, stored as plain arrays so a model file does
not depend on the scikit-learn version that wrote it):

1. features: ``mu_drs`` resampled onto a fixed grid (``GRID_NM``), ``log mu`` minus its mean
   (the spectral shape, level-free) and ``log mu_i`` (the level);
2. standardisation, then PCA (``n_components``);
3. multinomial logistic regression on the PCA scores: a class and its probability;
4. OOD: a spectrum is flagged when its predicted class is not tissue (``ood_classes``: ``air``,
   the probe lifted 2-40 mm, trained as a class of its own), or when it is unlike its predicted
   class: its Mahalanobis distance to that class (PCA space, the class's covariance) or its PCA
   reconstruction residual exceeds that class's threshold, set on the training data (``quantile`` of the class, times
   ``margin``). Catches the probe in air (lifted), specular reflections and tissues not trained on.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import ConfigError

GRID_NM = np.arange(470.0, 718.1, 4.0)
"""Wavelengths (nm) the features are taken at (63 channels, inside the processed band)."""
FORMAT_VERSION = 1


def features(wavelength_nm: np.ndarray, mu_drs: np.ndarray) -> np.ndarray:
    """Feature rows (N, len(GRID_NM) + 1) of spectra ``mu_drs`` (N, C) on ``wavelength_nm`` (C,):
    ``mu`` averaged over 4 nm bins centred on ``GRID_NM``, its log minus the mean log, the mean log."""
    mu = np.atleast_2d(np.asarray(mu_drs, float))
    wl = np.asarray(wavelength_nm, float)
    if wl[0] > GRID_NM[0] + 1.0 or wl[-1] < GRID_NM[-1] - 1.0:
        raise ConfigError(f"spectra cover {wl[0]:.0f}-{wl[-1]:.0f} nm; the classifier needs "
                          f"{GRID_NM[0]:.0f}-{GRID_NM[-1]:.0f} nm")
    edges = np.concatenate([GRID_NM - 2.0, GRID_NM[-1:] + 2.0])
    idx = np.clip(np.searchsorted(wl, edges), 0, len(wl))
    if np.any(np.diff(idx) < 1):  # coarser than the grid: interpolate instead of averaging
        grid = np.stack([np.interp(GRID_NM, wl, row) for row in mu])
    else:
        csum = np.concatenate([np.zeros((len(mu), 1)), np.cumsum(mu, 1)], 1)
        grid = (csum[:, idx[1:]] - csum[:, idx[:-1]]) / np.diff(idx)
    log_mu = np.log(np.clip(grid, 1e-4, None))
    level = log_mu.mean(1, keepdims=True)
    return np.hstack([log_mu - level, level])


@dataclass
class Prediction:
    """Per spectrum: class name, its probability, the OOD flag and the two OOD scores."""

    label: np.ndarray
    probability: np.ndarray
    proba: np.ndarray
    ood: np.ndarray
    mahalanobis: np.ndarray
    residual: np.ndarray


@dataclass
class TissueClassifier:
    """A fitted classifier (arrays only). ``classes``: names; see the module doc."""

    classes: list[str]
    scale_mean: np.ndarray
    scale_std: np.ndarray
    pca_mean: np.ndarray
    pca_components: np.ndarray
    coef: np.ndarray
    intercept: np.ndarray
    class_mean: np.ndarray
    class_prec: np.ndarray
    maha_threshold: np.ndarray
    residual_threshold: np.ndarray
    meta: dict[str, Any]
    ood_classes: list[str] = field(default_factory=list)
    """Classes that are not tissue (``air``: the probe lifted): predicting one raises the OOD flag."""

    def _scores(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        z = (x - self.scale_mean) / self.scale_std
        zc = z - self.pca_mean
        s = zc @ self.pca_components.T
        resid = np.sqrt(((zc - s @ self.pca_components) ** 2).mean(1))
        return s, resid

    def class_distances(self, s: np.ndarray) -> np.ndarray:
        """Mahalanobis distance of PCA scores (N, k) to each class (N, classes)."""
        d = s[:, None, :] - self.class_mean[None]
        return np.sqrt(np.maximum(np.einsum("nci,cij,ncj->nc", d, self.class_prec, d), 0.0))

    def predict(self, wavelength_nm: np.ndarray, mu_drs: np.ndarray) -> Prediction:
        """Class, probability and OOD flag of each spectrum (N, C)."""
        s, resid = self._scores(features(wavelength_nm, mu_drs))
        logits = s @ self.coef.T + self.intercept
        logits -= logits.max(1, keepdims=True)
        p = np.exp(logits)
        p /= p.sum(1, keepdims=True)
        k = p.argmax(1)
        maha = self.class_distances(s)[np.arange(len(k)), k]
        ood = (maha > self.maha_threshold[k]) | (resid > self.residual_threshold[k])
        ood |= np.isin(np.asarray(self.classes)[k], self.ood_classes)
        return Prediction(np.asarray(self.classes)[k], p[np.arange(len(k)), k], p, ood, maha, resid)

    def save(self, path: str | Path) -> Path:
        """Write the model (``.npz``) and its ``.json`` side file (meta and metrics)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, format_version=np.array(FORMAT_VERSION), classes=np.array(self.classes),
                 scale_mean=self.scale_mean, scale_std=self.scale_std, pca_mean=self.pca_mean,
                 pca_components=self.pca_components, coef=self.coef, intercept=self.intercept,
                 class_mean=self.class_mean, class_prec=self.class_prec,
                 maha_threshold=self.maha_threshold, residual_threshold=self.residual_threshold,
                 ood_classes=np.array(self.ood_classes, dtype=str),
                 grid_nm=GRID_NM)
        return path

    @classmethod
    def load(cls, path: str | Path) -> TissueClassifier:
        """Read a model written by :meth:`save` (ConfigError if missing or of another format)."""
        try:
            with np.load(path) as a:
                if int(a["format_version"]) != FORMAT_VERSION or not np.allclose(a["grid_nm"], GRID_NM):
                    raise ConfigError(f"{path}: classifier of another format; retrain (drs train classifier)")
                meta_path = Path(str(path) + ".json")
                meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
                return cls([str(c) for c in a["classes"]], a["scale_mean"], a["scale_std"], a["pca_mean"],
                           a["pca_components"], a["coef"], a["intercept"], a["class_mean"], a["class_prec"],
                           a["maha_threshold"], a["residual_threshold"], meta,
                           [str(c) for c in a["ood_classes"]])
        except (OSError, KeyError, ValueError) as exc:
            raise ConfigError(f"cannot read the tissue classifier {path}: {exc} (drs train classifier)") from exc


def fit(x: np.ndarray, y: np.ndarray, *, n_components: int = 12, c: float = 1.0, quantile: float = 0.995,
        margin: float = 1.5, seed: int = 0, ood_classes: tuple[str, ...] = ()) -> TissueClassifier:
    """Fit the pipeline on features ``x`` (N, F) with class names ``y`` (N,); ``ood_classes``
    are trained like the others but flag OOD when predicted."""
    from sklearn.decomposition import PCA
    from sklearn.linear_model import LogisticRegression
    from sklearn.preprocessing import StandardScaler

    classes = sorted({str(v) for v in y})
    yi = np.searchsorted(classes, y)
    scaler = StandardScaler().fit(x)
    z = scaler.transform(x)
    pca = PCA(n_components=n_components, random_state=seed).fit(z)
    s = pca.transform(z)
    lr = LogisticRegression(C=c, max_iter=2000).fit(s, yi)
    means, precs = [], []
    for k in range(len(classes)):
        sk = s[yi == k]
        cov = np.cov(sk, rowvar=False) + 1e-6 * np.eye(n_components)
        means.append(sk.mean(0))
        precs.append(np.linalg.inv(cov))
    inf = np.full(len(classes), np.inf)
    model = TissueClassifier(classes, scaler.mean_, scaler.scale_, pca.mean_, pca.components_, lr.coef_,
                             lr.intercept_, np.asarray(means), np.asarray(precs), inf, inf.copy(), {})
    _, resid = model._scores(x)
    dist = model.class_distances(s)
    model.maha_threshold = np.array([np.quantile(dist[yi == k, k], quantile) * margin for k in range(len(classes))])
    model.residual_threshold = np.array([np.quantile(resid[yi == k], quantile) * margin for k in range(len(classes))])
    model.ood_classes = [cl for cl in classes if cl in ood_classes]
    return model
