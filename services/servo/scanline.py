"""The scan of one line (or one segment of an area's pass): the line in pixels, the scan's
progress and speed-loop state, and the tip-height history helper of the controller."""

from __future__ import annotations

import bisect
import collections
from dataclasses import dataclass

import numpy as np


@dataclass
class Line:
    """The active target line (pixels) and its scan speed. ``world_dir``: the unit horizontal
    direction (world x, y, 0) the tip moves along it, where known (an area's segment, from its
    plan on the contact plane); None for a line (the Jacobian gives it)."""

    start: np.ndarray
    end: np.ndarray
    speed_mm_s: float
    line_id: str
    sample_id: str
    world_dir: np.ndarray | None = None

    @property
    def length_px(self) -> float:
        return float(np.linalg.norm(self.end - self.start))

    @property
    def direction(self) -> np.ndarray:
        return (self.end - self.start) / self.length_px

    def point(self, sigma_px: float) -> np.ndarray:
        return self.start + self.direction * sigma_px


@dataclass
class ScanState:
    """Progress of the scan: how far the tip has come along the line (px, never decreasing), the
    speed loop (integral, filtered measured tip speed in m/s, feed-forward scale), and when the
    progress last advanced and the end was reached (robot time)."""

    sigma_px: float = 0.0
    speed_integral: float = 0.0
    speed_m_s: float | None = None  # starts at the set speed (no wind-up while the tip accelerates)
    scale: float = 1.0
    end_since_ns: int | None = None
    advanced_ns: int | None = None  # last robot time the progress grew by 1 px
    advanced_px: float = 0.0  # the progress then
    off_line_since_ns: int | None = None  # tracking error above scan_abort_err_px since
    at_end_since_ns: int | None = None  # the features within end_tol_px of the line's end since


def z_at(history: collections.deque[tuple[int, float]], stamp_ns: int) -> float | None:
    """Tip z (m) at ``stamp_ns``, linearly interpolated in ``(stamp_ns, z)`` history; None when
    the history does not cover it."""
    if not history or stamp_ns < history[0][0] or stamp_ns > history[-1][0]:
        return None
    i = bisect.bisect_left(history, stamp_ns, key=lambda item: item[0])
    t1, z1 = history[i]
    if t1 == stamp_ns or i == 0:
        return z1
    t0, z0 = history[i - 1]
    return z0 + (z1 - z0) * (stamp_ns - t0) / (t1 - t0)
