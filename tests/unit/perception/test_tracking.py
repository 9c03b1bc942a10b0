"""Kalman tracks on the robot clock: convergence, prediction, timeout, gating, re-initialisation."""

from __future__ import annotations

import numpy as np

from services.perception.tracking import Track

MS = 1_000_000


def _track(**kw) -> Track:
    args = dict(accel=200.0, meas_sigma=0.5, init_vel_sigma=100.0, gate_sigma=6.0, reinit_after=3,
                timeout_s=0.3)
    args.update(kw)
    return Track(2, **args)


def test_constant_velocity_is_learned_and_extrapolated() -> None:
    rng = np.random.default_rng(0)
    t = _track(accel=20.0)
    v = np.array([30.0, -12.0])  # px/s
    for k in range(60):
        stamp = k * 33 * MS
        t.update(stamp, np.array([100.0, 200.0]) + v * stamp / 1e9 + rng.normal(0, 0.5, 2))
    last = 59 * 33 * MS
    est = t.estimate(last + 66 * MS)
    truth = np.array([100.0, 200.0]) + v * (last + 66 * MS) / 1e9
    assert est is not None and est.valid
    sigma = np.sqrt(est.cov[0, 0])
    assert sigma < 0.5  # below the measurement noise
    assert np.all(np.abs(est.pos - truth) < 3 * sigma + 0.05)


def test_estimate_does_not_change_the_filter() -> None:
    t = _track()
    t.update(0, (10.0, 10.0))
    t.update(33 * MS, (11.0, 10.0))
    before = t.kf.x.copy()
    t.estimate(200 * MS)
    assert np.array_equal(before, t.kf.x)


def test_track_goes_invalid_after_timeout_and_stops_extrapolating() -> None:
    t = _track()
    for k in range(10):
        t.update(k * 33 * MS, (10.0 + k, 20.0))
    last = 9 * 33 * MS
    assert t.estimate(last + 290 * MS).valid
    late = t.estimate(last + 310 * MS)
    assert late is not None and not late.valid
    assert np.allclose(late.pos, t.estimate(last).pos)  # last estimate, not extrapolated


def test_before_any_measurement_there_is_no_estimate() -> None:
    assert _track().estimate(0) is None


def test_outlier_is_gated_and_a_persistent_jump_reinitialises() -> None:
    t = _track()
    for k in range(10):
        t.update(k * 33 * MS, (50.0, 50.0))
    assert not t.update(10 * 33 * MS, (150.0, 50.0))
    assert not t.update(11 * 33 * MS, (150.0, 50.0))
    assert t.update(12 * 33 * MS, (150.0, 50.0))  # third in a row: the object really moved
    assert np.allclose(t.estimate(12 * 33 * MS).pos, (150.0, 50.0))


def test_older_and_non_finite_measurements_are_rejected() -> None:
    t = _track()
    t.update(100 * MS, (1.0, 1.0))
    assert not t.update(50 * MS, (2.0, 2.0))
    assert not t.update(150 * MS, (np.nan, 2.0))
    assert t.stale == 1 and t.rejected == 1


def test_dt_comes_from_irregular_stamps() -> None:
    """Irregularly spaced frames of a point moving at 50 px/s: the velocity is still right."""
    t = _track()
    stamp = 0
    for dt_ms in [20, 50, 33, 70, 15, 40, 90, 25, 33, 60, 45, 30]:
        stamp += dt_ms * MS
        t.update(stamp, (50.0 * stamp / 1e9, 0.0))
    ahead = t.estimate(stamp + 100 * MS)
    assert abs(ahead.pos[0] - 50.0 * (stamp + 100 * MS) / 1e9) < 0.3


def test_a_rejected_measurement_leaves_the_filter_where_it_was() -> None:
    t = _track()
    for k in range(10):
        t.update(k * 33 * MS, (100.0 + k, 50.0))
    x, p, stamp = t.kf.x.copy(), t.kf.P.copy(), t.stamp_ns
    assert not t.update(10 * 33 * MS, (300.0, 50.0))  # a glitch far outside the gate
    assert np.array_equal(t.kf.x, x) and np.array_equal(t.kf.P, p) and t.stamp_ns == stamp
    assert t.update(11 * 33 * MS, (111.0, 50.0))  # the track goes on from the last accepted one


def test_prediction_holds_after_max_extrapolation() -> None:
    """Sparse measurements of a fast motion: the output never runs further than the velocity
    times max_extrapolation_s past the last accepted measurement."""
    t = _track(max_extrapolation_s=0.1)
    for k in range(10):
        t.update(k * 33 * MS, (100.0 + 3.0 * k, 50.0))  # ~90 px/s
    last = 9 * 33 * MS
    near, far = t.estimate(last + 100 * MS), t.estimate(last + 280 * MS)
    assert near is not None and far is not None and far.valid
    assert np.allclose(far.pos, near.pos)  # held, not extrapolated another 0.18 s
    assert 127.0 + 5.0 < near.pos[0] < 127.0 + 13.0  # ~0.1 s × 90 px/s ahead of the last one


def test_a_lost_track_restarts_without_a_velocity_from_across_the_gap() -> None:
    t = _track()
    for k in range(10):
        t.update(k * 33 * MS, (100.0, 50.0))
    last = 9 * 33 * MS
    assert t.update(last + 400 * MS, (60.0, 50.0))  # after 0.4 s (> timeout 0.3 s), 40 px away
    est = t.estimate(last + 500 * MS)
    assert est is not None and np.allclose(est.pos, (60.0, 50.0))  # no -100 px/s carried on


def test_the_transition_and_process_noise_are_filterpys_white_noise_model() -> None:
    from filterpy.common import Q_discrete_white_noise

    for dim in (1, 2):
        t = Track(dim=dim, accel=400.0, meas_sigma=0.8, init_vel_sigma=50.0, gate_sigma=6.0, reinit_after=5,
                  timeout_s=0.3, max_extrapolation_s=0.15)
        for dt in (0.0, 1 / 30, 0.1):
            f, q = t._matrices(dt)
            assert np.allclose(f, np.kron(np.eye(dim), np.array([[1.0, dt], [0.0, 1.0]])))
            assert np.allclose(q, Q_discrete_white_noise(dim=2, dt=dt, var=400.0**2, block_size=dim))
