"""GMM-LLS (the seed's estimator): a Gaussian mixture on the feature states, one weighted local
least-squares inverse Jacobian ``X_k`` per component, blended by a softmax over the posteriors.

Fitting: scikit-learn's ``GaussianMixture`` (EM, full covariances) on ``s``; the responsibilities
``p(z_k = 1 | s_i)`` weight each sample in the LLS of ``X_k`` (the seed's hard indicator
``z_ik`` made soft, which keeps every ``X_k`` well determined near the borders).

Blending (seed eq. 4): ``J⁺(s) = sum_k softmax_k(p(z_k = 1 | s) / T) X_k``.

Why this is a *heavily smoothed* blend: the softmax is taken over probabilities, values in
``[0, 1]``, not over log-likelihoods. With ``T = 1`` the largest possible ratio between two
weights is ``exp(1) / exp(0) = e ≈ 2.7``: even a state deep inside cluster k gives it only
``e / (e + K - 1)`` of the weight (0.28 for K = 8), and the rest is spread evenly over the
other clusters. The blend therefore sits close to the *average* of the local models, with a
modest pull towards the local one, and it tends to the plain average as K grows. What that
implies: the estimate is smooth everywhere (no switching, hence none of KMeans-LLS's
oscillation at cluster borders; the seed's observation), but it cannot represent a Jacobian
that varies strongly over the workspace; it works because the scene camera's Jacobian varies
slowly over the small workspace, and IBVS only needs a J⁺ whose product with J is positive
definite. ``T < 1`` sharpens the blend (``T → 0`` approaches a hard assignment);
``blend="posterior"`` uses the posteriors directly (a classic mixture of experts). The default
(``T = 1``, softmax) is faithful to the seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.errors import ValidationError

from .base import check_state, local_lls


@dataclass
class GaussianMixtureParams:
    """Plain parameters of a fitted mixture: weights (K,), means (K, 4), covariances (K, 4, 4)."""

    weights: np.ndarray
    means: np.ndarray
    covariances: np.ndarray

    def __post_init__(self) -> None:
        chol = np.linalg.cholesky(self.covariances)  # raises LinAlgError if not SPD
        self._chol_inv = np.linalg.inv(chol)
        self._log_norm = (np.log(self.weights) - np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(1)
                          - 0.5 * self.means.shape[1] * np.log(2 * np.pi))

    def posterior(self, s: np.ndarray) -> np.ndarray:
        """``p(z_k = 1 | s)`` for states (N, 4) → (N, K) (rows sum to 1)."""
        X = np.atleast_2d(s)
        diff = X[:, None, :] - self.means[None, :, :]  # (N, K, D)
        y = np.einsum("kij,nkj->nki", self._chol_inv, diff)
        log_p = self._log_norm[None, :] - 0.5 * (y**2).sum(-1)
        log_p -= log_p.max(1, keepdims=True)
        p = np.exp(log_p)
        return p / p.sum(1, keepdims=True)


def blend_weights(posterior: np.ndarray, temperature: float = 1.0, blend: str = "softmax") -> np.ndarray:
    """Mixing weights from posteriors (N, K): seed softmax of ``p / T``, or the posteriors."""
    if blend == "posterior":
        return posterior
    if blend != "softmax":
        raise ValidationError(f"unknown blend {blend!r} (softmax | posterior)")
    z = posterior / max(temperature, 1e-6)
    z = z - z.max(1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(1, keepdims=True)


class GmmLls:
    """GMM-LLS inverse Jacobian. Build with :meth:`fit` or from saved arrays."""

    method = "gmm-lls"

    def __init__(self, gmm: GaussianMixtureParams, local: np.ndarray, temperature: float = 1.0,
                 blend: str = "softmax") -> None:
        self.gmm = gmm
        self.local = np.asarray(local, float)  # (K, 3, 4)
        self.temperature = float(temperature)
        self.blend = blend
        blend_weights(np.ones((1, len(self.local))) / len(self.local), temperature, blend)  # validates

    @classmethod
    def fit(cls, s: np.ndarray, s_dot: np.ndarray, v: np.ndarray, *, n_clusters: int = 8,
            temperature: float = 1.0, blend: str = "softmax", seed: int = 0,
            reg_covar_px2: float = 1.0, rank: int = 3, fit: str = "forward") -> GmmLls:
        """EM on ``s`` (N, 4), then one responsibility-weighted LLS per component: of
        ``v ≈ X_k ṡ`` (``fit="inverse"``, the seed's) or of ``ṡ ≈ J_k v`` with ``X_k = pinv(J_k)``
        (``fit="forward"``, see :func:`~.base.weighted_forward_lls`)."""
        from sklearn.mixture import GaussianMixture

        S = np.asarray(s, float)
        if len(S) < 5 * n_clusters:
            raise ValidationError(f"{len(S)} samples are too few for {n_clusters} clusters")
        gm = GaussianMixture(n_components=n_clusters, covariance_type="full", reg_covar=reg_covar_px2,
                             random_state=seed, n_init=2, max_iter=300).fit(S)
        params = GaussianMixtureParams(gm.weights_, gm.means_, gm.covariances_)
        resp = params.posterior(S)
        local = np.stack([local_lls(s_dot, v, resp[:, k], rank, fit) for k in range(n_clusters)])
        return cls(params, local, temperature, blend)

    def weights(self, s: np.ndarray) -> np.ndarray:
        """Blend weights (N, K) at states (N, 4)."""
        return blend_weights(self.gmm.posterior(s), self.temperature, self.blend)

    def inverse(self, s: np.ndarray) -> np.ndarray:
        w = self.weights(check_state(s)[None, :])[0]
        return np.tensordot(w, self.local, axes=1)

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"weights": self.gmm.weights, "means": self.gmm.means, "covariances": self.gmm.covariances,
                "local": self.local, "temperature": np.array(self.temperature), "blend": np.array(self.blend)}

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> GmmLls:
        """Inverse of :meth:`to_arrays`."""
        gmm = GaussianMixtureParams(a["weights"], a["means"], a["covariances"])
        return cls(gmm, a["local"], float(a["temperature"]), str(a["blend"]))
