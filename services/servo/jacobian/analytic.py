"""The analytic inverse Jacobian (the seed's baseline): the pinhole interaction matrix of the two
feature points at an *estimated*, constant depth, stacked into J (4×3) and pseudo-inverted.

The tip is a point moving with the tool: ``d(tip px)/dx = L(s_tip, Z)``. The light centre is
modelled either as sliding on a horizontal surface below the tip (``surface``: it follows
``v_x, v_y`` only) or, as in the textbook/seed baseline, as a point rigidly attached to the tool
(``rigid``: it follows ``v`` like the tip). The camera comes from the configuration or from a DLT
calibration on tip positions (robot kinematics) and detected tip pixels (:func:`calibrate`).
"""

from __future__ import annotations

import numpy as np

from common.errors import CalibrationError, ValidationError

from ..camera import PinholeCamera, calibrate_dlt
from .base import check_state

LIGHT_MODELS = ("surface", "rigid")


class AnalyticJacobian:
    """Pinhole model with a constant estimated depth ``depth_m``."""

    method = "analytic"

    def __init__(self, camera: PinholeCamera, depth_m: float, light_model: str = "surface") -> None:
        if light_model not in LIGHT_MODELS:
            raise ValidationError(f"light_model must be one of {LIGHT_MODELS}, got {light_model!r}")
        if not depth_m > 0:
            raise CalibrationError(f"estimated depth must be positive, got {depth_m}")
        self.camera = camera
        self.depth_m = float(depth_m)
        self.light_model = light_model

    def jacobian(self, s: np.ndarray) -> np.ndarray:
        """The (4, 3) image Jacobian ``ṡ = J v`` at ``s``."""
        s = check_state(s)
        j_tip = self.camera.point_jacobian(s[:2], self.depth_m)
        j_light = self.camera.point_jacobian(s[2:], self.depth_m)
        if self.light_model == "surface":
            j_light = j_light @ np.diag([1.0, 1.0, 0.0])
        return np.vstack([j_tip, j_light])

    def inverse(self, s: np.ndarray) -> np.ndarray:
        return np.linalg.pinv(self.jacobian(s))

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"K": self.camera.K, "R": self.camera.R, "t": self.camera.t,
                "depth_m": np.array(self.depth_m), "light_model": np.array(self.light_model)}

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> AnalyticJacobian:
        """Inverse of :meth:`to_arrays`."""
        return cls(PinholeCamera(a["K"], a["R"], a["t"]), float(a["depth_m"]), str(a["light_model"]))

    @classmethod
    def calibrate(cls, tip_pos_m: np.ndarray, tip_px: np.ndarray, light_model: str = "surface") -> AnalyticJacobian:
        """Camera by DLT from tip positions (N, 3) and tip pixels (N, 2); depth = median depth."""
        cam = calibrate_dlt(tip_pos_m, tip_px)
        return cls(cam, float(np.median(cam.depth_m(tip_pos_m))), light_model)
