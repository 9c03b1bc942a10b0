"""The estimator interface and the local least-squares fit shared by the cluster methods."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from common.errors import ValidationError

METHODS = ("gmm-lls", "kmeans-lls", "analytic")
LLS_FITS = ("inverse", "forward")


class InverseJacobian(Protocol):
    """``J⁺(s)``: feature state (4,) px → (3, 4) matrix, m/s of tip velocity per px/s."""

    method: str

    def inverse(self, s: np.ndarray) -> np.ndarray:
        """The (3, 4) inverse Jacobian at feature state ``s``."""

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays that fully describe the model (saved to ``.npz``)."""


def weighted_lls(s_dot: np.ndarray, v: np.ndarray, weights: np.ndarray | None = None,
                 rank: int = 3, ridge: float = 1e-9) -> np.ndarray:
    """Least-squares ``X`` (3, 4) minimising ``sum_i w_i |v_i - X ṡ_i|²`` (seed eq. 3, with the
    hard indicator ``z_ik`` relaxed to a weight).

    ``rank`` = 3 (default) restricts ``X`` to the top-3 principal directions of the weighted
    feature rates (principal-component regression). Reason: the four feature rates are driven
    by three Cartesian velocities, so ``ṡ`` spans a 3-D subspace plus noise. Plain least squares
    (``rank`` = 4, the seed's literal estimator) also fits the fourth, noise-only direction,
    where its coefficient is ``cov(v, noise) / var(noise)``: pure chance, and large when the
    noise is small. The pseudo-inverse of a rank-3 Jacobian maps that direction to 0, and so does
    the rank-3 fit. ``ridge`` (relative to the mean eigenvalue) only keeps the solve defined.
    """
    S = np.asarray(s_dot, float)
    V = np.asarray(v, float)
    if S.ndim != 2 or S.shape[1] != 4 or V.shape != (S.shape[0], 3):
        raise ValidationError(f"LLS needs s_dot (N, 4) and v (N, 3), got {S.shape} and {V.shape}")
    if rank not in (3, 4):
        raise ValidationError(f"LLS rank must be 3 or 4, got {rank}")
    w = np.ones(len(S)) if weights is None else np.asarray(weights, float)
    if w.sum() <= 0:
        raise ValidationError("LLS weights sum to zero (empty cluster)")
    Sw = S * w[:, None]
    A = Sw.T @ S  # (4, 4) weighted scatter of the feature rates
    B = V.T @ Sw  # (3, 4)
    evals, evecs = np.linalg.eigh(A)
    Q = evecs[:, -rank:]  # top principal directions
    lam = ridge * max(float(evals.mean()), 1e-18)
    inner = Q.T @ A @ Q + lam * np.eye(rank)
    return B @ Q @ np.linalg.solve(inner, Q.T)


def weighted_forward_lls(s_dot: np.ndarray, v: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """The local inverse Jacobian ``X`` (3, 4) as the pseudo-inverse of the forward least-squares
    Jacobian ``J`` (4, 3) minimising ``sum_i w_i |ṡ_i - J v_i|²``.

    Why forward: the noise is in ``ṡ`` (feature noise over short windows), while ``v`` comes
    from the robot's kinematics and is nearly exact. Regressing ``v`` on noisy ``ṡ`` (the seed's
    inverse fit, :func:`weighted_lls`) is the best *predictor* of ``v`` but its coefficients are
    attenuated towards zero by ``var(signal) / (var(signal) + var(noise))`` (errors in
    variables): the fitted ``J⁺`` is too small. Regressing ``ṡ`` on ``v`` puts the noise where
    least squares expects it, so ``J`` is unbiased and ``pinv(J)`` is the inverse Jacobian
    servoing needs (``J⁺ J = I``).
    """
    S = np.asarray(s_dot, float)
    V = np.asarray(v, float)
    if S.ndim != 2 or S.shape[1] != 4 or V.shape != (S.shape[0], 3):
        raise ValidationError(f"LLS needs s_dot (N, 4) and v (N, 3), got {S.shape} and {V.shape}")
    w = np.ones(len(S)) if weights is None else np.asarray(weights, float)
    if w.sum() <= 0:
        raise ValidationError("LLS weights sum to zero (empty cluster)")
    Vw = V * w[:, None]
    A = Vw.T @ V  # (3, 3) weighted scatter of the velocities
    if np.linalg.cond(A) > 1e8:
        raise ValidationError("LLS: the velocities of this cluster do not span 3-D space")
    J = (S.T @ Vw) @ np.linalg.inv(A)  # (4, 3)
    return np.linalg.pinv(J)


def local_lls(s_dot: np.ndarray, v: np.ndarray, weights: np.ndarray | None, rank: int, fit: str) -> np.ndarray:
    """One local model by ``fit`` = ``forward`` (:func:`weighted_forward_lls`) or ``inverse``
    (:func:`weighted_lls` of that ``rank``)."""
    if fit == "forward":
        return weighted_forward_lls(s_dot, v, weights)
    if fit == "inverse":
        return weighted_lls(s_dot, v, weights, rank=rank)
    raise ValidationError(f"unknown LLS fit {fit!r} (one of {', '.join(LLS_FITS)})")


def check_state(s: np.ndarray) -> np.ndarray:
    """``s`` as a finite float (4,) array, or ValidationError."""
    arr = np.asarray(s, float).reshape(-1)
    if arr.shape != (4,) or not np.all(np.isfinite(arr)):
        raise ValidationError(f"feature state must be 4 finite numbers, got {s!r}")
    return arr
