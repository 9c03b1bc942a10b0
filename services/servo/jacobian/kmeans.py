"""KMeans-LLS (the seed's comparison): k-means clusters on the feature states, one unweighted
LLS inverse Jacobian per cluster, and a hard switch to the nearest centre at run time. The
switch is discontinuous at cluster borders, which is where the seed saw it oscillate."""

from __future__ import annotations

import numpy as np

from common.errors import ValidationError

from .base import check_state, local_lls


class KMeansLls:
    """Nearest-centre inverse Jacobian."""

    method = "kmeans-lls"

    def __init__(self, centres: np.ndarray, local: np.ndarray) -> None:
        self.centres = np.asarray(centres, float)  # (K, 4)
        self.local = np.asarray(local, float)  # (K, 3, 4)

    @classmethod
    def fit(cls, s: np.ndarray, s_dot: np.ndarray, v: np.ndarray, *, n_clusters: int = 8,
            seed: int = 0, rank: int = 3, fit: str = "forward") -> KMeansLls:
        """k-means on ``s`` (N, 4), then one LLS per cluster (``fit`` as :meth:`GmmLls.fit`)."""
        from sklearn.cluster import KMeans

        S = np.asarray(s, float)
        if len(S) < 5 * n_clusters:
            raise ValidationError(f"{len(S)} samples are too few for {n_clusters} clusters")
        km = KMeans(n_clusters=n_clusters, n_init=4, random_state=seed).fit(S)
        labels = km.labels_
        local = np.stack([local_lls(s_dot, v, (labels == k).astype(float), rank, fit) for k in range(n_clusters)])
        return cls(km.cluster_centers_, local)

    def cluster(self, s: np.ndarray) -> int:
        """Index of the nearest centre."""
        return int(np.argmin(((self.centres - check_state(s)) ** 2).sum(1)))

    def inverse(self, s: np.ndarray) -> np.ndarray:
        return self.local[self.cluster(s)]

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"centres": self.centres, "local": self.local}

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> KMeansLls:
        """Inverse of :meth:`to_arrays`."""
        return cls(a["centres"], a["local"])
