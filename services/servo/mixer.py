"""The motion mixer (seed sec. III-F): blend the visual-servo action and the height
compensation by ``beta = alpha + (1 - alpha)(1 - exp(-d / k))``, ``d = h - h*``.

``a = beta a_VS + (1 - beta) a_HC``. Far above the settle height (``d >> k``) ``beta → 1``: the
visual servo drives (it also brings the tip down, since the tip pixel only meets the light
centre at contact). At ``d = 0``, ``beta = alpha``: height compensation holds the contact and the
visual servo still moves the tip along the surface with weight ``alpha``.

Negative ``d`` (pressed in below ``h*``): the formula gives ``beta < alpha`` and, for
``d < k ln(1 - alpha)`` (only -0.9 mm for alpha = 0.2, k = 4 mm), a negative weight, which
would *invert* the visual-servo action and give height compensation a weight above 1. We clamp
``beta`` to ``[alpha, 1]`` (or ``[beta_min, 1]`` if configured): pressing in hands the most
control to height compensation (weight ``1 - alpha``) without ever reversing the visual servo.
"""

from __future__ import annotations

import math

import numpy as np

from .config import HeightPidConfig, MixerConfig, SampleTuning
from .pid import Pid, PidGains, limit_norm


def blend_weight(d_mm: float, tuning: SampleTuning, beta_min: float | None = None) -> float:
    """``beta`` for distance error ``d_mm = h - h*`` (mm), clamped to ``[floor, 1]`` with
    ``floor = alpha`` unless ``beta_min`` is given."""
    a, k = tuning.alpha, max(tuning.k_mm, 1e-9)
    x = -d_mm / k
    beta = a + (1.0 - a) * (1.0 - math.exp(x)) if x < 700 else -math.inf  # exp overflows past 709
    floor = a if beta_min is None else beta_min
    return min(1.0, max(floor, beta))


class HeightCompensator:
    """``a_HC``: a PID on the height error ``h* - h`` (mm) → vertical tip velocity (m/s, +z up).

    The integral only runs while ``|h* - h| <= integrate_band_mm`` (conditional integration):
    during a descent from far above, an integral of the large error would otherwise saturate and
    press the probe in after touch-down until it unwound. With ``reset_at_touch_down`` the
    first time the height reaches ``h*`` after :meth:`reset` (the touch-down), the integral's
    downward part is dropped: what the last ``integrate_band_mm`` of the descent wound up would
    otherwise press the probe in at the scan's start. The integral still builds up to hold the
    probe down against a steady upward push before touch-down (a hover above ``h*``)."""

    def __init__(self, cfg: HeightPidConfig) -> None:
        self.band_mm = cfg.integrate_band_mm
        self.reset_at_touch_down = cfg.reset_at_touch_down
        self.pid = Pid(PidGains(kp=cfg.kp_m_s_per_mm, ki=cfg.ki_m_s2_per_mm, kd=cfg.kd_m_per_mm,
                                integral_limit=cfg.integral_limit_mm_s, output_limit=cfg.max_speed_m_s,
                                d_filter_s=cfg.d_filter_s))
        self.touched_down = False

    def reset(self) -> None:
        """Forget the PID state (and the touch-down)."""
        self.pid.reset()
        self.touched_down = False

    def action(self, height_mm: float, h_star_mm: float, dt_s: float) -> np.ndarray:
        """(3,) world velocity, only z non-zero."""
        err = h_star_mm - height_mm
        if err >= 0.0 and not self.touched_down:
            self.touched_down = True
            if self.reset_at_touch_down:
                self.pid.integral = np.maximum(self.pid.integral, 0.0)
        vz = float(self.pid.update(err, dt_s, integrate=abs(err) <= self.band_mm)[0])
        return np.array([0.0, 0.0, vz])


def mix(a_vs: np.ndarray, a_hc: np.ndarray, beta: float) -> np.ndarray:
    """``beta a_VS + (1 - beta) a_HC``."""
    return beta * np.asarray(a_vs, float) + (1.0 - beta) * np.asarray(a_hc, float)


def limit_descent(v: np.ndarray, d_mm: float, cfg: MixerConfig) -> np.ndarray:
    """Cap the downward speed near contact (soft landing), keeping the horizontal part."""
    cap = cfg.descent_min_m_s + cfg.descent_gain_per_s * max(d_mm, 0.0) / 1000.0
    out = np.array(v, float)
    if out[2] < -cap:
        out[2] = -cap
    return out


def final_limit(v: np.ndarray, max_speed_m_s: float) -> np.ndarray:
    """Norm saturation of the mixed command (direction kept)."""
    return limit_norm(np.asarray(v, float), max_speed_m_s)
