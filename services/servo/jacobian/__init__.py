"""Inverse image Jacobian estimators: a map from the feature state ``s`` (4,) px to ``J⁺(s)``
(3×4), the Cartesian tip velocity (m/s, world) per feature velocity (px/s).

Three estimators behind one interface (:class:`InverseJacobian`): ``analytic`` (pinhole model
with an estimated depth, the seed's baseline), ``kmeans-lls`` and ``gmm-lls`` (the seed's method).
Models are saved as ``.npz`` files of plain arrays (no pickled code), see :mod:`.store`.
"""

from .base import METHODS, InverseJacobian
from .store import fit_estimator, load_estimator, save_estimator

__all__ = ["METHODS", "InverseJacobian", "fit_estimator", "load_estimator", "save_estimator"]
