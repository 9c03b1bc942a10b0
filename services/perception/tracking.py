"""Constant-velocity Kalman filters (filterpy) for the tip, the light centre and the height.

Every filter runs on the robot clock: ``dt`` is the difference of image stamps, never wall
time. Measurements update the filter; :meth:`Track.estimate` predicts to any later stamp
without changing it (the service publishes such predictions between network outputs).
A track that has had no accepted measurement for longer than the timeout is reported
invalid: it keeps its last estimate but never extrapolates a feature it has not seen.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter

from common.clock import NS_PER_S

log = logging.getLogger(__name__)


@dataclass
class Estimate:
    """A track's estimate at ``stamp_ns``: position (dim,), its covariance (dim, dim), and
    ``valid`` (a measurement was accepted within the timeout)."""

    stamp_ns: int
    pos: np.ndarray
    cov: np.ndarray
    valid: bool


class Track:
    """Constant-velocity Kalman filter on a ``dim``-D position (state ordered p0, v0, p1, v1 …).

    ``accel`` is the standard deviation of the white-noise acceleration (units/s²),
    ``meas_sigma`` the measurement standard deviation (units), ``init_vel_sigma`` the initial
    velocity uncertainty. Measurements further than ``gate_sigma`` (Mahalanobis) from the
    prediction are rejected and leave the filter as it was (the next measurement is gated
    against the prediction from the last accepted one, whose uncertainty has grown meanwhile);
    ``reinit_after`` rejections in a row restart the track there, and so does the first
    measurement after the track was lost (none accepted for ``timeout_s``). :meth:`estimate` extrapolates
    at most ``max_extrapolation_s`` past the last accepted measurement (then holds): a velocity
    estimated from sparse measurements must not carry the output away while the networks lag.
    """

    def __init__(
        self,
        dim: int,
        *,
        accel: float,
        meas_sigma: float,
        init_vel_sigma: float,
        gate_sigma: float = 0.0,
        reinit_after: int = 3,
        timeout_s: float = 0.3,
        max_extrapolation_s: float = 0.15,
    ) -> None:
        self.dim = dim
        self.accel = accel
        self.meas_sigma = meas_sigma
        self.init_vel_sigma = init_vel_sigma
        self.gate_sigma = gate_sigma
        self.reinit_after = reinit_after
        self.timeout_ns = int(timeout_s * NS_PER_S)
        self.max_extrapolation_s = max_extrapolation_s
        self.kf = KalmanFilter(dim_x=2 * dim, dim_z=dim)
        self.kf.H = np.zeros((dim, 2 * dim))
        for i in range(dim):
            self.kf.H[i, 2 * i] = 1.0
        self.kf.R = np.eye(dim) * meas_sigma**2
        self.stamp_ns: int | None = None
        self.last_meas_ns: int | None = None
        self.rejected_in_row = 0
        self.rejected = 0
        self.stale = 0

    @property
    def initialised(self) -> bool:
        """True once a measurement has started the track."""
        return self.stamp_ns is not None

    def reset(self) -> None:
        """Forget everything (e.g. the robot clock restarted)."""
        self.stamp_ns = None
        self.last_meas_ns = None
        self.rejected_in_row = 0

    def _matrices(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Transition ``F`` and process noise ``Q`` over ``dt`` s: per axis ``[[1, dt], [0, 1]]``
        and the discrete white-noise acceleration block ``var·[[dt⁴/4, dt³/2], [dt³/2, dt²]]``
        (filterpy's ``Q_discrete_white_noise(dim=2, block_size=dim)``, written out: it cost ~1 ms a
        call through scipy's ``block_diag``, several times per frame)."""
        n = 2 * self.dim
        f, q = np.eye(n), np.zeros((n, n))
        v = self.accel**2
        for j in range(0, n, 2):
            f[j, j + 1] = dt
            q[j, j], q[j, j + 1], q[j + 1, j + 1] = 0.25 * dt**4 * v, 0.5 * dt**3 * v, dt**2 * v
            q[j + 1, j] = q[j, j + 1]
        return f, q

    def _init(self, stamp_ns: int, z: np.ndarray) -> None:
        x = np.zeros((2 * self.dim, 1))
        x[0::2, 0] = z
        p = np.zeros((2 * self.dim, 2 * self.dim))
        for i in range(self.dim):
            p[2 * i, 2 * i] = self.meas_sigma**2
            p[2 * i + 1, 2 * i + 1] = self.init_vel_sigma**2
        self.kf.x, self.kf.P = x, p
        self.stamp_ns = self.last_meas_ns = stamp_ns
        self.rejected_in_row = 0

    def update(self, stamp_ns: int, z: np.ndarray | tuple[float, ...]) -> bool:
        """Fuse a measurement taken at ``stamp_ns``; False if it was rejected (older than the
        track, not finite, or outside the gate)."""
        zv = np.asarray(z, dtype=float).reshape(self.dim)
        if not np.all(np.isfinite(zv)):
            self.rejected += 1
            return False
        if self.stamp_ns is None or (self.last_meas_ns is not None and stamp_ns - self.last_meas_ns > self.timeout_ns):
            self._init(stamp_ns, zv)  # new, or lost: a velocity from across the gap would be invented
            return True
        if stamp_ns < self.stamp_ns:
            self.stale += 1
            return False
        f, q = self._matrices((stamp_ns - self.stamp_ns) / NS_PER_S)
        x, p = f @ self.kf.x, f @ self.kf.P @ f.T + q
        if self.gate_sigma > 0 and self._mahalanobis(zv, x, p) > self.gate_sigma:
            self.rejected += 1
            self.rejected_in_row += 1
            if self.rejected_in_row >= self.reinit_after:
                log.info("track re-initialised after %d rejected measurements", self.rejected_in_row)
                self._init(stamp_ns, zv)
                return True
            return False
        self.kf.x, self.kf.P = x, p
        self.stamp_ns = stamp_ns
        self.kf.update(zv.reshape(self.dim, 1))
        self.last_meas_ns = stamp_ns
        self.rejected_in_row = 0
        return True

    def _mahalanobis(self, z: np.ndarray, x: np.ndarray, p: np.ndarray) -> float:
        y = z.reshape(self.dim, 1) - self.kf.H @ x
        s = self.kf.H @ p @ self.kf.H.T + self.kf.R
        return float(np.sqrt((y.T @ np.linalg.solve(s, y)).item()))

    def valid_at(self, stamp_ns: int) -> bool:
        """True if a measurement was accepted within the timeout before ``stamp_ns``."""
        return self.last_meas_ns is not None and 0 <= stamp_ns - self.last_meas_ns <= self.timeout_ns

    def estimate(self, stamp_ns: int) -> Estimate | None:
        """Prediction for ``stamp_ns`` (no state change); None before the first measurement.

        A valid track is extrapolated to ``stamp_ns``; an invalid one reports its last
        estimate (position and covariance at its own stamp) so nothing unseen is invented.
        """
        if self.stamp_ns is None:
            return None
        valid = self.valid_at(stamp_ns)
        x, p = self.kf.x, self.kf.P
        if valid and stamp_ns > self.stamp_ns:
            f, q = self._matrices(min((stamp_ns - self.stamp_ns) / NS_PER_S, self.max_extrapolation_s))
            x, p = f @ x, f @ p @ f.T + q
        idx = np.arange(0, 2 * self.dim, 2)
        return Estimate(stamp_ns, x[idx, 0].copy(), p[np.ix_(idx, idx)].copy(), valid)
