"""The estimator interface and the local least-squares fit shared by the cluster methods."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from common.errors import ValidationError

METHODS = ("gmm-lls", "kmeans-lls", "analytic")


class InverseJacobian(Protocol):
    """``J⁺(s)``: feature state (4,) px → (3, 4) matrix, m/s of tip velocity per px/s."""

    method: str

    def inverse(self, s: np.ndarray) -> np.ndarray:
        """The (3, 4) inverse Jacobian at feature state ``s``."""

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays that fully describe the model (saved to ``.npz``)."""


def weighted_lls(s_dot: np.ndarray, v: np.ndarray, weights: np.ndarray | None = None,
                 ridge: float = 1e-6) -> np.ndarray:
    """Least-squares ``X`` (3, 4) minimising ``sum_i w_i |v_i - X ṡ_i|²`` (seed eq. 3, with the
    hard indicator ``z_ik`` relaxed to a weight).

    ``ridge`` is relative to the mean feature-rate energy: the four feature rates span only a
    3-D subspace (three Cartesian velocities), so ``sum w ṡ ṡᵀ`` is near-singular along the
    fourth direction; the tiny ridge keeps the solve defined and sends that direction to ~0,
    as the pseudo-inverse does.
    """
    S = np.asarray(s_dot, float)
    V = np.asarray(v, float)
    if S.ndim != 2 or S.shape[1] != 4 or V.shape != (S.shape[0], 3):
        raise ValidationError(f"LLS needs s_dot (N, 4) and v (N, 3), got {S.shape} and {V.shape}")
    w = np.ones(len(S)) if weights is None else np.asarray(weights, float)
    if w.sum() <= 0:
        raise ValidationError("LLS weights sum to zero (empty cluster)")
    Sw = S * w[:, None]
    A = Sw.T @ S  # (4, 4)
    B = V.T @ Sw  # (3, 4)
    lam = ridge * max(np.trace(A) / 4.0, 1e-12)
    return np.linalg.solve(A + lam * np.eye(4), B.T).T


def check_state(s: np.ndarray) -> np.ndarray:
    """``s`` as a finite float (4,) array, or ValidationError."""
    arr = np.asarray(s, float).reshape(-1)
    if arr.shape != (4,) or not np.all(np.isfinite(arr)):
        raise ValidationError(f"feature state must be 4 finite numbers, got {s!r}")
    return arr
