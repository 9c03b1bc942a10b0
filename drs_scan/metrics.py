"""Trial metrics of the evaluation, computed from what was recorded during a trial.

Inputs are plain arrays on the robot clock (seconds from the target's arrival), so the same
functions score a twin trial (truth from ``drs/sim/truth``) and any other recording. Figures
follow the seed paper (Deng et al. 2025, Table I and section V-A):

- approach time: target received → servo enters ``scan``;
- approach end point: distance (px) of both features to the line start when ``scan`` begins
  (the larger of tip and light);
- approach height error: |contact height − h*| (mm) when ``scan`` begins;
- tracking error: perpendicular distance (px) of tip and light to the target line during
  ``scan`` (mean and 90th percentile);
- scan speed: Cartesian tip speed (mm/s) during ``scan`` from positions over 0.1 s windows
  (mean and standard deviation);
- in-contact success: the scan reached ``done`` without abort, covered most of the line, and
  the probe stayed in contact (height band) for most of it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class TrialSeries:
    """Time series of one trial. ``t_s`` is robot time (s); arrays have one row per sample."""

    t_s: np.ndarray
    tip_px: np.ndarray  # (N, 2)
    light_px: np.ndarray  # (N, 2)
    tip_pos_m: np.ndarray  # (N, 3)
    contact_height_mm: np.ndarray  # (N,)
    stage: list[str] = field(default_factory=list)  # servo stage at each sample


@dataclass
class TrialResult:
    """Scores of one trial (NaN where a stage was never reached)."""

    success: bool
    reason: str
    approach_time_s: float
    approach_end_px: float
    approach_height_err_mm: float
    track_err_tip_px: np.ndarray
    track_err_light_px: np.ndarray
    speed_mm_s: np.ndarray
    coverage: float


def point_to_segment_px(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (px) of each point (N, 2) to the segment a→b."""
    ab = b - a
    denom = float(ab @ ab)
    t = np.clip(((points - a) @ ab) / denom, 0.0, 1.0) if denom > 0 else np.zeros(len(points))
    nearest = a + t[:, None] * ab
    return np.linalg.norm(points - nearest, axis=1)


def window_speeds_mm_s(t_s: np.ndarray, pos_m: np.ndarray, window_s: float = 0.1) -> np.ndarray:
    """Speeds (mm/s) from positions resampled every ``window_s`` (linear interpolation)."""
    if len(t_s) < 2 or t_s[-1] - t_s[0] < 2 * window_s:
        return np.zeros(0)
    grid = np.arange(t_s[0], t_s[-1], window_s)
    resampled = np.stack([np.interp(grid, t_s, pos_m[:, i]) for i in range(pos_m.shape[1])], axis=1)
    return np.linalg.norm(np.diff(resampled, axis=0), axis=1) / window_s * 1000.0


def progress_along(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Fraction (0..1) of the way from a to b of each point's projection."""
    ab = b - a
    return np.clip(((points - a) @ ab) / float(ab @ ab), 0.0, 1.0)


def score_trial(series: TrialSeries, start_px: np.ndarray, end_px: np.ndarray, h_star_mm: float, *,
                final_stage: str, contact_band_mm: tuple[float, float] = (-3.0, 1.5),
                min_coverage: float = 0.9, min_in_contact: float = 0.9) -> TrialResult:
    """Score one trial against its target line (image px) and settle height ``h_star_mm``.

    ``contact_band_mm`` is the band of contact heights (relative to ``h_star_mm``) that counts
    as "in contact" for the success criterion.
    """
    stages = np.asarray(series.stage)
    scan = stages == "scan"
    nan = float("nan")
    empty = np.zeros(0)
    if not scan.any():
        return TrialResult(False, f"never scanned (ended {final_stage})", nan, nan, nan, empty, empty, empty, 0.0)
    i0 = int(np.argmax(scan))
    approach_time = float(series.t_s[i0] - series.t_s[0])
    end_err = max(float(np.linalg.norm(series.tip_px[i0] - start_px)),
                  float(np.linalg.norm(series.light_px[i0] - start_px)))
    height_err = abs(float(series.contact_height_mm[i0]) - h_star_mm)
    tip_err = point_to_segment_px(series.tip_px[scan], start_px, end_px)
    light_err = point_to_segment_px(series.light_px[scan], start_px, end_px)
    speeds = window_speeds_mm_s(series.t_s[scan], series.tip_pos_m[scan])
    coverage = float(progress_along(series.tip_px[scan], start_px, end_px).max())
    rel = series.contact_height_mm[scan] - h_star_mm
    in_contact = float(np.mean((rel >= contact_band_mm[0]) & (rel <= contact_band_mm[1])))
    reasons = []
    if final_stage != "done":
        reasons.append(f"ended {final_stage}")
    if coverage < min_coverage:
        reasons.append(f"covered {coverage:.0%} of the line")
    if in_contact < min_in_contact:
        reasons.append(f"in contact {in_contact:.0%} of the scan")
    return TrialResult(not reasons, "; ".join(reasons), approach_time, end_err, height_err,
                       tip_err, light_err, speeds, coverage)


def summarise(results: list[TrialResult]) -> dict[str, object]:
    """Campaign figures over trials, in the JSON layout of ``drs eval``."""

    def stat(values: list[float], fn) -> float:
        arr = np.asarray([v for v in values if np.isfinite(v)])
        return float(fn(arr)) if arr.size else float("nan")

    ok = [r for r in results if np.isfinite(r.approach_time_s)]
    cat = lambda name: np.concatenate([getattr(r, name) for r in ok]) if ok else np.zeros(0)  # noqa: E731
    tip, light, speed = cat("track_err_tip_px"), cat("track_err_light_px"), cat("speed_mm_s")
    p90 = lambda a: float(np.percentile(a, 90)) if a.size else float("nan")  # noqa: E731
    mean = lambda a: float(a.mean()) if a.size else float("nan")  # noqa: E731
    return {
        "trials": len(results),
        "success_rate": float(np.mean([r.success for r in results])) if results else float("nan"),
        "approach_time_s": {"median": stat([r.approach_time_s for r in ok], np.median),
                            "p90": stat([r.approach_time_s for r in ok], lambda a: np.percentile(a, 90))},
        "approach_end_px": {"median": stat([r.approach_end_px for r in ok], np.median),
                            "max": stat([r.approach_end_px for r in ok], np.max)},
        "approach_height_err_mm": {"median": stat([r.approach_height_err_mm for r in ok], np.median),
                                   "max": stat([r.approach_height_err_mm for r in ok], np.max)},
        "track_err_px": {"tip": {"mean": mean(tip), "p90": p90(tip)},
                         "light": {"mean": mean(light), "p90": p90(light)}},
        "speed_mm_s": {"mean": mean(speed), "std": float(speed.std()) if speed.size else float("nan")},
        "failures": [r.reason for r in results if not r.success],
    }
