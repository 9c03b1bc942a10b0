"""Image-based visual servoing on the 4-D feature ``s = (u_tip, v_tip, u_light, v_light)``.

Control law (seed, after Chaumette & Hutchinson): ``v = -lambda J⁺ e + J⁺ ṡ*`` with
``e = s - s*`` (both features to the same target pixel) and ``ṡ*`` the target's image velocity
(the scan's feed-forward). ``lambda`` follows an adaptive gain schedule on ``|e|``: high near
zero error (fast final convergence), lower far away (no aggressive start), and the output is
saturated by norm so the direction of motion is kept.
"""

from __future__ import annotations

import math

import numpy as np

from .config import IbvsConfig
from .pid import Pid, PidGains, limit_norm


def feature_error(s: np.ndarray, target_px: np.ndarray) -> np.ndarray:
    """``e = s - s*``: tip and light centre, both to ``target_px`` (4,) px."""
    t = np.asarray(target_px, float)
    return np.asarray(s, float) - np.concatenate([t, t])


def adaptive_gain(error_norm_px: float, cfg: IbvsConfig) -> float:
    """``lambda(x) = (l0 - linf) exp(-slope0 x / (l0 - linf)) + linf`` (1/s) at ``x = |e|`` px."""
    l0, linf, slope = cfg.gain_zero_per_s, cfg.gain_inf_per_s, cfg.gain_slope_per_s_px
    span = l0 - linf
    if span <= 0 or slope <= 0:
        return l0
    return span * math.exp(-slope * error_norm_px / span) + linf


class Ibvs:
    """The visual-servo action ``a_VS``: a PID on the Cartesian error ``J⁺ e`` (m) whose
    proportional gain is the scheduled ``lambda``; plus the feed-forward ``J⁺ ṡ*``."""

    def __init__(self, cfg: IbvsConfig) -> None:
        self.cfg = cfg
        self.pid = Pid(PidGains(kp=cfg.gain_inf_per_s, ki=cfg.ki_per_s2, kd=cfg.kd,
                                integral_limit=cfg.integral_limit_m), dim=3)

    def reset(self) -> None:
        """Forget the PID state (stage change)."""
        self.pid.reset()

    def action(self, j_inv: np.ndarray, error_px: np.ndarray, dt_s: float) -> np.ndarray:
        """Feedback part of ``a_VS`` (m/s, world, norm-limited to ``max_speed_m_s``)."""
        cart_err_m = np.asarray(j_inv, float) @ np.asarray(error_px, float)
        lam = adaptive_gain(float(np.linalg.norm(error_px)), self.cfg)
        return limit_norm(-self.pid.update(cart_err_m, dt_s, kp=lam), self.cfg.max_speed_m_s)


def surface_inverse(j_inv: np.ndarray, weight: float, tip_weight: float = 1.0) -> np.ndarray:
    """``J⁺`` (3×4) with its horizontal rows blended towards the fit by horizontal motion alone.

    The full least squares ``J⁺ e`` explains the difference between the tip's and the light's
    errors by vertical motion (only the tip's image moves with z). In contact that difference
    is measurement bias (the probe hides part of the light spot from the camera; the height
    regressor's offset), and z belongs to height compensation, which holds it: the full fit
    then rests with the light exactly on the target and the whole bias on the tip. Fitting ``e``
    with horizontal motion only (``pinv(J[:, :2])``, ``J = pinv(J⁺)``) splits it between the two
    features instead. ``weight`` 0 keeps ``J⁺``; 1 replaces its x and y rows; z is kept.

    ``tip_weight`` (0..1] weighs the tip's two rows against the light's in that fit (weighted
    least squares ``pinv(W^½ J_xy) W^½``): 1 splits a bias evenly, a small weight leaves it on
    the tip and puts the light on the target (see :func:`tip_weight`)."""
    j_inv = np.asarray(j_inv, float)
    w = float(np.clip(weight, 0.0, 1.0))
    if w <= 0.0:
        return j_inv
    sqrt_w = np.sqrt(np.array([tip_weight, tip_weight, 1.0, 1.0], float))
    xy = np.linalg.pinv(sqrt_w[:, None] * np.linalg.pinv(j_inv)[:, :2]) * sqrt_w[None, :]
    out = j_inv.copy()
    out[:2] = (1.0 - w) * j_inv[:2] + w * xy
    return out


def feedforward(j_inv: np.ndarray, target_rate_px_s: np.ndarray) -> np.ndarray:
    """``J⁺ ṡ*`` for a target moving at ``target_rate_px_s`` (2,) px/s (both features follow it)."""
    r = np.asarray(target_rate_px_s, float)
    return np.asarray(j_inv, float) @ np.concatenate([r, r])


def tip_weight(s: np.ndarray, consistent_px: float) -> float:
    """Weight (0..1] of the tip against the light centre in contact, from how far apart
    perception sees them: 1 up to ``consistent_px``, then ``(consistent_px / distance)²``.

    In contact the tip and the centre of its light spot are the same point on the tissue (a
    pixel apart at most, from the probe hiding part of the spot), so a larger distance is a
    measurement error, and on tissue perception was not trained on it is the tip detector's
    (held-out lamb liver in contact: tip 1.6 px median / 3.6 px p90, some frames 7 px off; light
    centre 0.37 / 0.96 px). Weighting the tip down as the Cauchy-like inverse square of the
    disagreement lets the light settle on the target instead of both features settling half
    the error away, and a single glitched tip frame hardly moves the probe. ``consistent_px``
    <= 0 turns the weighting off (1)."""
    if consistent_px <= 0:
        return 1.0
    d = float(np.linalg.norm(np.asarray(s[:2], float) - np.asarray(s[2:4], float)))
    return 1.0 if d <= consistent_px else (consistent_px / d) ** 2
