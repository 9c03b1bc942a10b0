"""PID controllers on the robot clock (``dt`` from message stamps, never wall time)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class PidGains:
    """Gains and limits of a (vector) PID. ``integral_limit`` bounds each integral component
    (anti-windup by clamping); ``output_limit`` bounds the output's norm (direction kept);
    ``d_filter_s`` is the time constant of the first-order low-pass on the derivative."""

    kp: float
    ki: float = 0.0
    kd: float = 0.0
    integral_limit: float = float("inf")
    output_limit: float = float("inf")
    d_filter_s: float = 0.0


class Pid:
    """A PID on a vector error of fixed dimension. Call :meth:`update` with the error and the
    robot time step; :meth:`reset` on a stage change. ``kp`` can be overridden per call (gain
    scheduling)."""

    def __init__(self, gains: PidGains, dim: int = 1) -> None:
        self.gains = gains
        self.dim = dim
        self.reset()

    def reset(self) -> None:
        """Forget the integral and the derivative history."""
        self.integral = np.zeros(self.dim)
        self._prev: np.ndarray | None = None
        self._d = np.zeros(self.dim)

    def update(self, error: np.ndarray | float, dt_s: float, kp: float | None = None,
               integrate: bool = True) -> np.ndarray:
        """One step: returns ``kp e + ki ∫e + kd de/dt`` (norm-limited). A non-positive ``dt_s``
        (repeated or reordered stamp) gives the proportional and held terms only;
        ``integrate=False`` holds the integral (conditional integration, anti-windup)."""
        g = self.gains
        e = np.atleast_1d(np.asarray(error, float))
        if dt_s > 0:
            if g.ki and integrate:
                self.integral = np.clip(self.integral + e * dt_s, -g.integral_limit, g.integral_limit)
            if self._prev is not None and g.kd:
                raw = (e - self._prev) / dt_s
                a = dt_s / (g.d_filter_s + dt_s) if g.d_filter_s > 0 else 1.0
                self._d = self._d + a * (raw - self._d)
            self._prev = e
        elif self._prev is None:
            self._prev = e
        out = (g.kp if kp is None else kp) * e + g.ki * self.integral + g.kd * self._d
        return limit_norm(out, g.output_limit)


def limit_norm(v: np.ndarray, max_norm: float) -> np.ndarray:
    """Scale ``v`` down so that ``|v| <= max_norm``, keeping its direction."""
    n = float(np.linalg.norm(v))
    if n > max_norm and n > 0:
        return v * (max_norm / n)
    return v
