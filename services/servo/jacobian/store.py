"""Fitting by method name, and saving/loading models as ``.npz`` of plain arrays (loaded with
``allow_pickle=False``: a model file can carry no code)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from common.errors import ConfigError, ValidationError

from .analytic import AnalyticJacobian
from .base import METHODS, InverseJacobian
from .gmm import GmmLls
from .kmeans import KMeansLls

FORMAT_VERSION = 1
_CLASSES: dict[str, Any] = {"gmm-lls": GmmLls, "kmeans-lls": KMeansLls, "analytic": AnalyticJacobian}


def fit_estimator(method: str, s: np.ndarray, s_dot: np.ndarray, v: np.ndarray, tip_pos_m: np.ndarray,
                  *, n_clusters: int = 8, temperature: float = 1.0, blend: str = "softmax", seed: int = 0,
                  light_model: str = "surface", rank: int = 3, fit: str = "forward") -> InverseJacobian:
    """Fit ``method`` on a data set: feature states ``s`` (N, 4), their rates ``s_dot`` (N, 4),
    tip velocities ``v`` (N, 3) and tip positions ``tip_pos_m`` (N, 3, for the analytic DLT).
    ``fit``/``rank``: how the local models are fitted (:func:`~.base.local_lls`)."""
    if method == "gmm-lls":
        return GmmLls.fit(s, s_dot, v, n_clusters=n_clusters, temperature=temperature, blend=blend, seed=seed,
                          rank=rank, fit=fit)
    if method == "kmeans-lls":
        return KMeansLls.fit(s, s_dot, v, n_clusters=n_clusters, seed=seed, rank=rank, fit=fit)
    if method == "analytic":
        return AnalyticJacobian.calibrate(tip_pos_m, np.asarray(s)[:, :2], light_model)
    raise ValidationError(f"unknown Jacobian method {method!r} (one of {', '.join(METHODS)})")


def save_estimator(est: InverseJacobian, path: str | Path, meta: dict[str, Any] | None = None) -> Path:
    """Write ``est`` to ``path`` (``.npz``). ``meta`` values are stored as strings."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"m_{k}": v for k, v in est.to_arrays().items()}
    for k, v in (meta or {}).items():
        arrays[f"meta_{k}"] = np.array(str(v))
    with p.open("wb") as fh:
        np.savez(fh, method=np.array(est.method), format_version=np.array(FORMAT_VERSION), **arrays)  # type: ignore[arg-type]
    return p


def load_estimator(path: str | Path) -> InverseJacobian:
    """Read a model written by :func:`save_estimator` (ConfigError if missing or malformed)."""
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"Jacobian model {p} does not exist (fit one with `drs jacobian fit`)")
    try:
        with np.load(p, allow_pickle=False) as z:
            method = str(z["method"])
            version = int(z["format_version"])
            arrays = {k[2:]: z[k] for k in z.files if k.startswith("m_")}
    except (OSError, ValueError, KeyError) as exc:
        raise ConfigError(f"Jacobian model {p} is not a valid model file: {exc}") from exc
    if version != FORMAT_VERSION:
        raise ConfigError(f"Jacobian model {p}: format {version} not supported (want {FORMAT_VERSION})")
    cls = _CLASSES.get(method)
    if cls is None:
        raise ConfigError(f"Jacobian model {p}: unknown method {method!r}")
    try:
        return cls.from_arrays(arrays)
    except (KeyError, ValueError, np.linalg.LinAlgError) as exc:
        raise ConfigError(f"Jacobian model {p}: bad arrays for {method}: {exc}") from exc
