"""Hand-held mode: the probe moved along a line or a path by a model of a human operator.

The seed paper compares robotic scans with manual ones (a clinician holding the probe). This
module replaces the clinician by a stochastic model so the manual baseline can be produced in the
twin. The model generates a *hand trajectory* (where the hand wants the tip to be, world frame,
metres, sampled at ``sample_rate_hz``):

1. ``lead_in``: from the current tip position up to ``lead_in_height_mm`` above the line start,
   then down into contact (minimum-jerk segments at about ``lead_in_speed_mm_s``);
2. ``scan``: along the line, or through the waypoints of a path (a sweep over a region, as the
   seed's operator covered it; corners rounded over ``corner_radius_mm``), at a speed that
   wanders between ``speed_min_mm_s`` and ``speed_max_mm_s``, with slow lateral drift, a contact
   height wandering around the contact plane and occasional lifts or presses of 1-2 mm;
3. ``lift``: straight up by ``lift_off_mm``; then ``done``.

Physiological tremor (8-12 Hz, 0.1-0.3 mm, frequency and amplitude varying slowly) is added
throughout. Every figure is a modelling **assumption** (order of magnitude from the tremor and
manual-scanning literature), exposed in :class:`HandheldParams`. The trajectory is a pure
function of the parameters, the line and the seed (deterministic).

:class:`HandheldDriver` turns the trajectory into tip-velocity commands (feed-forward hand
velocity plus a P term on the tracking error) that go through the same safety layer and
controller as servo's twists.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

LEAD_IN, SCAN, LIFT, DONE = "lead_in", "scan", "lift", "done"


@dataclass
class HandheldParams:
    """Parameters of the operator model. All are modelling assumptions, not measurements."""

    speed_mean_mm_s: float = 5.0
    """Mean scan speed along the line (assumption: manual scans of ~30 s over a few cm)."""
    speed_min_mm_s: float = 3.0
    """Lowest scan speed (assumption)."""
    speed_max_mm_s: float = 8.0
    """Highest scan speed (assumption)."""
    speed_sd_mm_s: float = 1.5
    """Standard deviation of the slowly varying speed (assumption)."""
    speed_tau_s: float = 2.0
    """Correlation time of the speed variation (assumption)."""
    tremor_freq_min_hz: float = 8.0
    """Lowest physiological tremor frequency (assumption, 8-12 Hz band)."""
    tremor_freq_max_hz: float = 12.0
    """Highest physiological tremor frequency (assumption)."""
    tremor_freq_tau_s: float = 1.0
    """Correlation time of the tremor frequency wander (assumption)."""
    tremor_amp_min_mm: float = 0.1
    """Smallest tremor amplitude (assumption, 0.1-0.3 mm)."""
    tremor_amp_max_mm: float = 0.3
    """Largest tremor amplitude (assumption)."""
    tremor_amp_tau_s: float = 0.5
    """Correlation time of the tremor amplitude (assumption)."""
    tremor_vertical_ratio: float = 0.5
    """Vertical tremor amplitude relative to the horizontal one (assumption)."""
    drift_sd_mm: float = 0.7
    """Standard deviation of the slow lateral drift off the line (assumption)."""
    drift_tau_s: float = 3.0
    """Correlation time of the lateral drift (assumption)."""
    height_sd_mm: float = 0.3
    """Standard deviation of the contact-height wander around the contact plane (assumption)."""
    height_tau_s: float = 1.0
    """Correlation time of the height wander (assumption)."""
    contact_offset_mm: float = -0.3
    """Mean hand height relative to the standard contact plane (negative = pressing). The seed's
    operator was told to scan "with minimal force while maintaining firm contact": the hand aims
    at the same firm contact as servo's settle height (``services.servo.config.FIRM_CONTACT_MM``),
    its wander and excursions around that (assumption)."""
    excursion_rate_hz: float = 0.15
    """Rate of lifts/presses during the scan (assumption)."""
    excursion_min_mm: float = 1.0
    """Smallest lift/press depth (assumption)."""
    excursion_max_mm: float = 2.0
    """Largest lift/press depth (assumption)."""
    excursion_min_s: float = 0.5
    """Shortest lift/press (assumption)."""
    excursion_max_s: float = 1.5
    """Longest lift/press (assumption)."""
    lift_probability: float = 0.5
    """Probability that an excursion is a lift rather than a press (assumption)."""
    lead_in_speed_mm_s: float = 10.0
    """Mean speed of the lead-in moves (assumption)."""
    lead_in_height_mm: float = 10.0
    """Height above the line start from which the hand descends into contact (assumption)."""
    lift_off_mm: float = 10.0
    """Lift at the end of the scan (assumption)."""
    ramp_s: float = 0.5
    """Time the hand takes to reach its scan speed (and to slow at the end) (assumption)."""
    corner_radius_mm: float = 2.0
    """The hand rounds the corners of a multi-segment path over this distance (assumption)."""
    sample_rate_hz: float = 1000.0
    """Sampling of the generated hand trajectory (not a human property)."""
    tracking_gain_1_s: float = 20.0
    """P gain of the driver on the tip tracking error (not a human property)."""


def _ou(rng: np.random.Generator, n: int, dt: float, tau: float, sd: float) -> np.ndarray:
    """Smooth random process: white noise through two cascaded first-order low-passes of time
    constant ``tau`` (differentiable, unlike a plain Ornstein-Uhlenbeck path), zero mean, stationary
    standard deviation ``sd`` (a warm-up of 5 tau is discarded)."""
    a = np.exp(-dt / tau)
    warm = int(np.ceil(5 * tau / dt))
    noise = rng.standard_normal(n + warm)
    out = lfilter([1.0], [1.0, -a], lfilter([1.0], [1.0, -a], noise))[warm:]
    var = (1 + a * a) / (1 - a * a) ** 3  # stationary variance of the cascade for unit noise
    return np.asarray(out) * (sd / np.sqrt(var))


def _min_jerk(p0: np.ndarray, p1: np.ndarray, speed_m_s: float, dt: float) -> np.ndarray:
    """Minimum-jerk samples from p0 to p1 (excluding p0) at mean speed ``speed_m_s``."""
    dist = float(np.linalg.norm(p1 - p0))
    n = max(int(np.ceil(dist / speed_m_s / dt)), 1)
    s = np.arange(1, n + 1) / n
    shape = 10 * s**3 - 15 * s**4 + 6 * s**5
    return p0 + np.outer(shape, p1 - p0)


@dataclass
class HandheldTrajectory:
    """A sampled hand trajectory: ``t_s`` (N,), ``pos_m`` (N, 3) world, ``vel_m_s`` (N, 3) and
    the phase of each sample."""

    t_s: np.ndarray
    pos_m: np.ndarray
    vel_m_s: np.ndarray
    phase: np.ndarray
    tremor_m: np.ndarray

    @property
    def duration_s(self) -> float:
        """Length of the trajectory (s)."""
        return float(self.t_s[-1])

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray, str]:
        """Hand position (m), velocity (m/s) and phase at time ``t_s`` after the start (held at the end)."""
        dt = self.t_s[1] - self.t_s[0] if len(self.t_s) > 1 else 1.0
        i = int(np.clip(np.floor(t_s / dt), 0, len(self.t_s) - 1))
        if t_s >= self.t_s[-1]:
            return self.pos_m[-1].copy(), np.zeros(3), DONE
        frac = (t_s - self.t_s[i]) / dt
        j = min(i + 1, len(self.t_s) - 1)
        pos = self.pos_m[i] + frac * (self.pos_m[j] - self.pos_m[i])
        return pos, self.vel_m_s[i].copy(), str(self.phase[i])


def _scan_progress(p: HandheldParams, rng: np.random.Generator, length_m: float, dt: float) -> np.ndarray:
    """Distance along the line (m) per sample until ``length_m`` is reached: a speed wandering in
    [speed_min, speed_max], ramped up over ``ramp_s`` and eased out over the last stretch."""
    mean = p.speed_mean_mm_s / 1000.0
    lo, hi = p.speed_min_mm_s / 1000.0, p.speed_max_mm_s / 1000.0
    n_est = int(np.ceil((length_m / lo + 3 * p.ramp_s) / dt)) + 10
    speed = np.clip(mean + _ou(rng, n_est, dt, p.speed_tau_s, p.speed_sd_mm_s / 1000.0), lo, hi)
    decel_m = max(mean * p.ramp_s / 2.0, 1e-4)
    floor = 0.1 * lo  # keeps the end reachable while easing out
    out = []
    s = 0.0
    i = 0
    while length_m - s > 1e-9:
        ramp = min(1.0, i * dt / p.ramp_s) if p.ramp_s > 0 else 1.0
        ease = min(1.0, np.sqrt((length_m - s) / decel_m))
        v = max(speed[min(i, n_est - 1)] * ramp * ease, floor)
        s = min(length_m, s + v * dt)
        out.append(s)
        i += 1
    return np.asarray(out)


def _excursions(p: HandheldParams, rng: np.random.Generator, n: int, dt: float) -> np.ndarray:
    """Occasional smooth lifts (+) and presses (-) of the hand height (m), per sample."""
    out = np.zeros(n)
    t_total = n * dt
    t = rng.exponential(1.0 / p.excursion_rate_hz) if p.excursion_rate_hz > 0 else t_total
    while t < t_total:
        dur = rng.uniform(p.excursion_min_s, p.excursion_max_s)
        depth = rng.uniform(p.excursion_min_mm, p.excursion_max_mm) / 1000.0
        sign = 1.0 if rng.random() < p.lift_probability else -1.0
        i0, i1 = int(t / dt), min(int((t + dur) / dt), n)
        if i1 > i0:
            phase = np.linspace(0.0, 1.0, i1 - i0)
            out[i0:i1] += sign * depth * 0.5 * (1.0 - np.cos(2 * np.pi * phase))
        t += dur + rng.exponential(1.0 / p.excursion_rate_hz)
    return out


def _tremor(p: HandheldParams, rng: np.random.Generator, n: int, dt: float) -> np.ndarray:
    """Tremor displacement (N, 3) m: a narrow-band oscillation per axis in the tremor band."""
    f_mid = 0.5 * (p.tremor_freq_min_hz + p.tremor_freq_max_hz)
    f_half = 0.5 * (p.tremor_freq_max_hz - p.tremor_freq_min_hz)
    a_mid = 0.5 * (p.tremor_amp_min_mm + p.tremor_amp_max_mm) / 1000.0
    a_half = 0.5 * (p.tremor_amp_max_mm - p.tremor_amp_min_mm) / 1000.0
    out = np.zeros((n, 3))
    for axis in range(3):
        freq = np.clip(f_mid + _ou(rng, n, dt, p.tremor_freq_tau_s, f_half / 2.0),
                       p.tremor_freq_min_hz, p.tremor_freq_max_hz)
        amp = np.clip(a_mid + _ou(rng, n, dt, p.tremor_amp_tau_s, a_half / 2.0),
                      p.tremor_amp_min_mm / 1000.0, p.tremor_amp_max_mm / 1000.0)
        phase = rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.cumsum(freq) * dt
        scale = p.tremor_vertical_ratio if axis == 2 else 1.0
        out[:, axis] = scale * amp * np.sin(phase)
    return out


def _follow_surface(xy: np.ndarray, surface_z: Callable[[float, float], float], every: int) -> np.ndarray:
    """Surface height (m) below each (x, y) row, evaluated every ``every`` samples and interpolated."""
    idx = np.unique(np.append(np.arange(0, len(xy), every), len(xy) - 1))
    z = np.array([surface_z(float(xy[i, 0]), float(xy[i, 1])) for i in idx])
    return np.interp(np.arange(len(xy)), idx, z)


class Polyline:
    """A path through waypoints (K, 3) m, parametrised by arc length ``s`` (m), with its corners
    rounded: a point is the mean of the raw path over ``s ± w``, ``w = min(corner_radius, s,
    length - s)``, so straight stretches and both ends are exact and a corner becomes a fillet."""

    QUADRATURE = np.linspace(-1.0, 1.0, 9)

    def __init__(self, points_m: np.ndarray, corner_radius_m: float) -> None:
        self.points = np.asarray(points_m, dtype=float)
        seg = np.diff(self.points, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        if np.any(seg_len < 1e-3):
            raise ValueError("hand-held line is too short: a segment shorter than 1 mm "
                             f"({seg_len.min() * 1000:.2f} mm)")
        self.cum = np.concatenate([[0.0], np.cumsum(seg_len)])
        self.length = float(self.cum[-1])
        self.dirs = seg / seg_len[:, None]
        self.corner_radius_m = corner_radius_m

    def _raw(self, s: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(s, self.cum, self.points[:, k]) for k in range(3)], axis=-1)

    def _raw_dir(self, s: np.ndarray) -> np.ndarray:
        i = np.clip(np.searchsorted(self.cum, s, side="right") - 1, 0, len(self.dirs) - 1)
        return self.dirs[i]

    def _window_mean(self, fn: Callable[[np.ndarray], np.ndarray], s: np.ndarray) -> np.ndarray:
        w = np.clip(np.minimum.reduce([np.full_like(s, self.corner_radius_m), s, self.length - s]), 0.0, None)
        return np.mean([fn(np.clip(s + w * q, 0.0, self.length)) for q in self.QUADRATURE], axis=0)

    def at(self, s: np.ndarray) -> np.ndarray:
        """Points (N, 3) m at arc lengths ``s`` (N,)."""
        return self._window_mean(self._raw, s)

    def lateral(self, s: np.ndarray) -> np.ndarray:
        """Unit horizontal vectors (N, 3) to the left of the (rounded) direction of travel."""
        up = np.array([0.0, 0.0, 1.0])
        lat = np.cross(up, self._window_mean(self._raw_dir, s))
        norm = np.linalg.norm(lat, axis=1, keepdims=True)
        fallback = np.array([0.0, 1.0, 0.0])  # a vertical segment: any horizontal direction
        return np.where(norm > 1e-9, lat / np.maximum(norm, 1e-12), fallback)


def make_trajectory(start_m: np.ndarray, end_m: np.ndarray, current_tip_m: np.ndarray,
                    params: HandheldParams, seed: int,
                    surface_z: Callable[[float, float], float] | None = None) -> HandheldTrajectory:
    """Generate the hand trajectory for a scan from ``start_m`` to ``end_m`` (world, m) starting at
    ``current_tip_m`` (:func:`make_path_trajectory` with two points)."""
    return make_path_trajectory(np.stack([np.asarray(start_m, float).reshape(3), np.asarray(end_m, float).reshape(3)]),
                                current_tip_m, params, seed, surface_z)


def make_path_trajectory(points_m: np.ndarray, current_tip_m: np.ndarray, params: HandheldParams, seed: int,
                         surface_z: Callable[[float, float], float] | None = None) -> HandheldTrajectory:
    """Generate the hand trajectory for a scan along the waypoints ``points_m`` (K >= 2, 3) world
    m (a line, or a sweep over a region), starting at ``current_tip_m``. Deterministic for ``seed``.

    The contact plane is the straight path between the waypoints' z, or, with ``surface_z``
    (rest surface height below (x, y), m), the surface itself: the hand follows it by feel.
    Corners are rounded over ``corner_radius_mm``. Raises ``ValueError`` for fewer than two
    points, a segment shorter than 1 mm or non-finite points.
    """
    pts = np.asarray(points_m, dtype=float)
    cur = np.asarray(current_tip_m, dtype=float).reshape(3)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 2:
        raise ValueError(f"hand-held path needs at least two 3-D points, got shape {pts.shape}")
    if not (np.all(np.isfinite(pts)) and np.all(np.isfinite(cur))):
        raise ValueError("hand-held line points must be finite")
    p = params
    path = Polyline(pts, p.corner_radius_mm / 1000.0)
    start = pts[0]
    rng = np.random.default_rng(seed)
    dt = 1.0 / p.sample_rate_hz
    up = np.array([0.0, 0.0, 1.0])
    # lead-in: up to the hover point above the start, then down into contact
    hover = start + up * p.lead_in_height_mm / 1000.0
    lead_speed = p.lead_in_speed_mm_s / 1000.0
    above_cur = np.array([cur[0], cur[1], max(cur[2], hover[2])])
    lead = [cur[None, :]]
    for a, b in ((cur, above_cur), (above_cur, hover), (hover, start)):
        if np.linalg.norm(b - a) > 1e-6:
            lead.append(_min_jerk(a, b, lead_speed, dt))
    lead_pos = np.concatenate(lead)
    # scan: progress along the path, lateral drift, height wander, excursions
    s = _scan_progress(p, rng, path.length, dt)
    n = len(s)
    ramp = np.clip(np.arange(n) * dt / max(p.ramp_s, dt), 0.0, 1.0)  # wander grows in once in contact
    drift = ramp * _ou(rng, n, dt, p.drift_tau_s, p.drift_sd_mm / 1000.0)
    height = ramp * (p.contact_offset_mm / 1000.0 + _ou(rng, n, dt, p.height_tau_s, p.height_sd_mm / 1000.0)
                     + _excursions(p, rng, n, dt))
    base = path.at(s)
    scan_pos = base + drift[:, None] * path.lateral(s) + np.outer(height, up)
    if surface_z is not None:  # contact plane = the surface under the hand, not the chord
        scan_pos[:, 2] += _follow_surface(scan_pos, surface_z, max(int(0.01 * p.sample_rate_hz), 1)) - base[:, 2]
    lift_pos = _min_jerk(scan_pos[-1], scan_pos[-1] + up * p.lift_off_mm / 1000.0, lead_speed, dt)
    pos = np.concatenate([lead_pos, scan_pos, lift_pos])
    phase = np.array([LEAD_IN] * len(lead_pos) + [SCAN] * n + [LIFT] * len(lift_pos))
    fade_in = np.clip(np.arange(len(pos)) * dt / max(p.ramp_s, dt), 0.0, 1.0)[:, None]
    tremor = fade_in * _tremor(p, rng, len(pos), dt)  # the hand starts exactly where the tip is
    pos = pos + tremor
    vel = np.gradient(pos, dt, axis=0)
    return HandheldTrajectory(np.arange(len(pos)) * dt, pos, vel, phase, tremor)


class HandheldDriver:
    """Follows a :class:`HandheldTrajectory` on the robot clock, producing tip velocities."""

    def __init__(self, traj: HandheldTrajectory, gain_1_s: float) -> None:
        self.traj = traj
        self.gain_1_s = gain_1_s
        self.start_ns: int | None = None
        self.phase = LEAD_IN

    def velocity(self, now_ns: int, tip_pos_m: np.ndarray) -> np.ndarray:
        """Tip velocity command (world, m/s) at robot time ``now_ns``: hand velocity plus a P
        term pulling the tip onto the hand position."""
        if self.start_ns is None:
            self.start_ns = now_ns
        t = (now_ns - self.start_ns) / 1e9
        pos, vel, self.phase = self.traj.sample(t)
        return vel + self.gain_1_s * (pos - np.asarray(tip_pos_m, dtype=float))

    @property
    def done(self) -> bool:
        """True once the trajectory has ended."""
        return self.phase == DONE

    def elapsed_s(self, now_ns: int) -> float:
        """Time since the first command (s)."""
        return 0.0 if self.start_ns is None else (now_ns - self.start_ns) / 1e9
