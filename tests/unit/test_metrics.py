"""Evaluation metrics on synthetic trials with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from drs_scan.metrics import TrialSeries, point_to_segment_px, score_trial, summarise, window_speeds_mm_s


def _trial(offset_px: float = 2.0, speed_mm_s: float = 5.0, height_mm: float = 0.2) -> TrialSeries:
    t = np.arange(0, 10, 0.01)
    stage = ["approach" if ti < 3 else "scan" if ti < 9 else "done" for ti in t]
    frac = np.clip((t - 3) / 6, 0, 1)
    start, end = np.array([100.0, 200.0]), np.array([400.0, 200.0])
    tip = start + frac[:, None] * (end - start) + [0, offset_px]
    light = tip - [0, 2 * offset_px]
    pos = np.zeros((len(t), 3))
    pos[:, 0] = np.clip(t - 3, 0, 6) * speed_mm_s / 1000
    return TrialSeries(t, tip, light, pos, np.full(len(t), height_mm), stage)


def test_segment_distance() -> None:
    d = point_to_segment_px(np.array([[0, 1.0], [5, -2], [12, 0]]), np.array([0, 0.0]), np.array([10, 0.0]))
    assert d == pytest.approx([1, 2, 2])


def test_window_speed_of_uniform_motion() -> None:
    t = np.arange(0, 2, 0.01)
    pos = np.stack([t * 0.005, np.zeros_like(t), np.zeros_like(t)], axis=1)
    assert window_speeds_mm_s(t, pos) == pytest.approx(5.0, rel=1e-6)


def test_score_known_trial() -> None:
    r = score_trial(_trial(), np.array([100.0, 200.0]), np.array([400.0, 200.0]), 0.0, final_stage="done")
    assert r.success, r.reason
    assert r.approach_time_s == pytest.approx(3.0, abs=0.011)
    assert r.approach_end_px == pytest.approx(2.0)
    assert r.approach_height_err_mm == pytest.approx(0.2)
    assert r.track_err_tip_px.mean() == pytest.approx(2.0) and r.track_err_light_px.mean() == pytest.approx(2.0)
    assert r.speed_mm_s.mean() == pytest.approx(5.0, rel=0.02)
    assert r.coverage == pytest.approx(1.0, abs=0.01)


def test_failures_are_explained() -> None:
    r = score_trial(_trial(height_mm=6.0), np.array([100.0, 200.0]), np.array([400.0, 200.0]), 0.0,
                    final_stage="aborted")
    assert not r.success and "aborted" in r.reason and "in contact" in r.reason
    never = _trial()
    never.stage = ["approach"] * len(never.t_s)
    r2 = score_trial(never, np.array([100.0, 200.0]), np.array([400.0, 200.0]), 0.0, final_stage="aborted")
    assert not r2.success and np.isnan(r2.approach_time_s)
    s = summarise([r, r2])
    assert s["trials"] == 2 and s["success_rate"] == 0.0 and len(s["failures"]) == 2
