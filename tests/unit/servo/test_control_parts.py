"""PIDs, IBVS law and gain schedule, mixer blend weight and limits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.servo.config import HeightPidConfig, IbvsConfig, MixerConfig, SampleTuning
from services.servo.ibvs import Ibvs, adaptive_gain, feature_error, feedforward, surface_inverse, tip_weight
from services.servo.jacobian.base import weighted_lls
from services.servo.mixer import HeightCompensator, blend_weight, final_limit, limit_descent, mix
from services.servo.pid import Pid, PidGains, limit_norm


def test_pid_terms() -> None:
    pid = Pid(PidGains(kp=2.0, ki=1.0, kd=0.5))
    assert pid.update(1.0, 0.1)[0] == pytest.approx(2.0 + 0.1)  # P + I (no derivative yet)
    assert pid.update(2.0, 0.1)[0] == pytest.approx(4.0 + 0.3 + 0.5 * 10.0)
    pid.reset()
    assert pid.update(1.0, 0.0)[0] == pytest.approx(2.0)  # dt 0: no integration


def test_pid_anti_windup_and_output_limit_keep_direction() -> None:
    pid = Pid(PidGains(kp=0.0, ki=1.0, integral_limit=0.5), dim=2)
    for _ in range(100):
        out = pid.update(np.array([1.0, -1.0]), 0.1)
    assert np.allclose(out, [0.5, -0.5])
    lim = Pid(PidGains(kp=10.0, output_limit=1.0), dim=2).update(np.array([3.0, 4.0]), 0.1)
    assert np.linalg.norm(lim) == pytest.approx(1.0)
    assert lim[1] / lim[0] == pytest.approx(4 / 3)
    assert np.array_equal(limit_norm(np.array([0.1, 0.0]), 1.0), [0.1, 0.0])


def test_pid_derivative_is_low_pass_filtered() -> None:
    raw = Pid(PidGains(kp=0.0, kd=1.0))
    filt = Pid(PidGains(kp=0.0, kd=1.0, d_filter_s=0.1))
    raw.update(0.0, 0.01), filt.update(0.0, 0.01)
    step_raw, step_filt = raw.update(1.0, 0.01)[0], filt.update(1.0, 0.01)[0]
    assert step_raw == pytest.approx(100.0)
    assert 0 < step_filt < 0.2 * step_raw


def test_adaptive_gain_schedule() -> None:
    cfg = IbvsConfig(gain_zero_per_s=3.0, gain_inf_per_s=1.0, gain_slope_per_s_px=0.05)
    assert adaptive_gain(0.0, cfg) == pytest.approx(3.0)
    assert adaptive_gain(1e6, cfg) == pytest.approx(1.0)
    gains = [adaptive_gain(x, cfg) for x in np.linspace(0, 500, 50)]
    assert all(a >= b for a, b in zip(gains, gains[1:], strict=False))  # decreasing with error
    eps = 1e-4
    assert (adaptive_gain(eps, cfg) - 3.0) / eps == pytest.approx(-0.05, rel=1e-3)  # slope at 0


def test_ibvs_law_and_saturation_keep_direction() -> None:
    j_inv = np.random.default_rng(0).normal(0, 1e-3, (3, 4))
    cfg = IbvsConfig(gain_zero_per_s=2.0, gain_inf_per_s=2.0, max_speed_m_s=10.0)
    e = np.array([1.0, -2.0, 0.5, 0.0])
    v = Ibvs(cfg).action(j_inv, e, 0.033)
    assert np.allclose(v, -2.0 * j_inv @ e)  # v = -lambda J⁺ e
    big = Ibvs(IbvsConfig(gain_zero_per_s=2.0, gain_inf_per_s=2.0, max_speed_m_s=0.001)).action(j_inv, 1e3 * e, 0.03)
    assert np.linalg.norm(big) == pytest.approx(0.001)
    cos = big @ v / (np.linalg.norm(big) * np.linalg.norm(v))
    assert cos == pytest.approx(1.0)


def test_feature_error_and_feedforward() -> None:
    assert np.array_equal(feature_error(np.array([10.0, 20, 30, 40]), np.array([1.0, 2.0])), [9, 18, 29, 38])
    j_inv = np.arange(12.0).reshape(3, 4)
    assert np.allclose(feedforward(j_inv, np.array([1.0, 2.0])), j_inv @ [1, 2, 1, 2])


def test_rank3_lls_ignores_the_noise_only_direction_that_plain_ls_fits() -> None:
    rng = np.random.default_rng(1)
    J = rng.normal(0, 2000, (4, 3))
    v = rng.normal(0, 0.01, (300, 3))
    s_dot = v @ J.T + rng.normal(0, 0.05, (300, 4))
    truth = np.linalg.pinv(J)
    err3 = np.linalg.norm(weighted_lls(s_dot, v, rank=3) - truth)
    err4 = np.linalg.norm(weighted_lls(s_dot, v, rank=4) - truth)
    assert err3 < 0.1 * err4


TUNE = SampleTuning(h_star_mm=0.0, alpha=0.2, k_mm=4.0)


def test_blend_weight_formula_and_limits() -> None:
    assert blend_weight(0.0, TUNE) == pytest.approx(0.2)  # at h*: alpha
    d = 3.0
    assert blend_weight(d, TUNE) == pytest.approx(0.2 + 0.8 * (1 - math.exp(-d / 4.0)))
    assert blend_weight(100.0, TUNE) == pytest.approx(1.0)  # far above: visual servo only
    ws = [blend_weight(x, TUNE) for x in np.linspace(0, 40, 41)]
    assert all(a <= b for a, b in zip(ws, ws[1:], strict=False))


def test_pressing_in_is_clamped_to_alpha_never_inverting_the_visual_servo() -> None:
    for d in (-0.5, -1.0, -5.0, -1e4):
        assert blend_weight(d, TUNE) == pytest.approx(0.2)
    assert blend_weight(-0.5, TUNE, beta_min=0.0) == pytest.approx(0.2 + 0.8 * (1 - math.exp(0.125)))
    assert blend_weight(-10.0, TUNE, beta_min=0.0) == 0.0


def test_height_compensation_pushes_towards_h_star() -> None:
    hc = HeightCompensator(HeightPidConfig(kp_m_s_per_mm=0.004, ki_m_s2_per_mm=0.0, max_speed_m_s=0.01))
    assert hc.action(2.0, 0.0, 0.03)[2] == pytest.approx(-0.008)  # above: move down
    assert hc.action(-1.0, 0.0, 0.03)[2] == pytest.approx(0.004)  # pressed in: move up
    assert hc.action(50.0, 0.0, 0.03)[2] == pytest.approx(-0.01)  # saturated
    assert np.array_equal(hc.action(1.0, 0.0, 0.03)[:2], [0.0, 0.0])


def test_height_integral_runs_only_near_h_star_so_a_long_descent_does_not_wind_it_up() -> None:
    hc = HeightCompensator(HeightPidConfig(kp_m_s_per_mm=0.0, ki_m_s2_per_mm=0.002, integrate_band_mm=2.0,
                                           integral_limit_mm_s=5.0, max_speed_m_s=0.012))
    for _ in range(100):  # 3 s of descent from 30 mm above: outside the band, no integration
        hc.action(30.0, 0.0, 0.03)
    assert hc.action(0.0, 0.0, 0.03)[2] == 0.0  # touch-down: nothing wound up to press the probe in
    for _ in range(10):  # 0.3 s at 1 mm above: integrates
        v = hc.action(1.0, 0.0, 0.03)
    assert v[2] == pytest.approx(-0.002 * 1.0 * 0.3, rel=1e-6)


def _integrating_hc(reset_at_touch_down: bool = True) -> HeightCompensator:
    return HeightCompensator(HeightPidConfig(kp_m_s_per_mm=0.0, ki_m_s2_per_mm=0.002, integrate_band_mm=2.0,
                                             integral_limit_mm_s=5.0, max_speed_m_s=0.012,
                                             reset_at_touch_down=reset_at_touch_down))


def test_touch_down_drops_what_the_last_millimetres_of_the_descent_wound_up() -> None:
    descent = np.linspace(2.0, 0.05, 20)  # the last 2 mm at ~3 mm/s: inside the band, integrating
    hc, plain = _integrating_hc(), _integrating_hc(reset_at_touch_down=False)
    for h in descent:
        v = hc.action(float(h), 0.0, 0.03)
        plain.action(float(h), 0.0, 0.03)
    assert v[2] < -0.001 and not hc.touched_down  # wound up, pushing down
    assert hc.action(0.0, 0.0, 0.03)[2] == 0.0 and hc.touched_down  # touch-down: dropped
    assert plain.action(0.0, 0.0, 0.03)[2] == pytest.approx(v[2])  # (without: it keeps pressing)
    for _ in range(10):  # later crossings keep the integral: it holds the contact against a push
        hc.action(0.5, 0.0, 0.03)
    held = hc.action(0.5, 0.0, 0.03)[2]
    assert held < 0 and hc.action(-0.1, 0.0, 0.03)[2] < 0
    hc.reset()
    assert not hc.touched_down and hc.action(0.0, 0.0, 0.03)[2] == 0.0


def test_hover_above_h_star_still_builds_the_integral_that_brings_the_probe_down() -> None:
    hc = _integrating_hc()
    for _ in range(34):  # ~1 s hovering 0.9 mm above h* (an upward push balancing the P term)
        v = hc.action(0.9, 0.0, 0.03)
    assert v[2] == pytest.approx(-0.002 * 0.9 * 34 * 0.03, rel=1e-6)


def test_mix_and_limits() -> None:
    a_vs, a_hc = np.array([0.01, 0.0, -0.01]), np.array([0.0, 0.0, 0.004])
    assert np.allclose(mix(a_vs, a_hc, 0.25), [0.0025, 0.0, -0.0025 + 0.003])
    cfg = MixerConfig(descent_min_m_s=0.002, descent_gain_per_s=1.0)
    v = limit_descent(np.array([0.005, 0.0, -0.02]), 3.0, cfg)
    assert v[2] == pytest.approx(-0.005) and v[0] == 0.005
    assert limit_descent(np.array([0.0, 0.0, 0.02]), 0.0, cfg)[2] == 0.02  # up is never limited
    assert np.linalg.norm(final_limit(np.array([0.03, 0.04, 0.0]), 0.01)) == pytest.approx(0.01)


def test_surface_inverse_splits_a_tip_light_bias_instead_of_putting_it_on_the_tip() -> None:
    """In contact the tip and light pixels move together horizontally; only the tip moves with z.
    A perceived offset between them (bias) is explained by z in the full fit (light exactly on
    target at rest, the whole offset on the tip), and split between them in the horizontal fit."""
    j = np.array([[1000.0, 0.0, 0.0], [0.0, 800.0, 600.0], [1000.0, 0.0, 0.0], [0.0, 800.0, 0.0]])  # px/m
    j_inv = np.linalg.pinv(j)
    e = np.array([0.0, -1.4, 0.0, 0.0])  # tip 1.4 px above the target, light on it
    full = j_inv @ e
    assert abs(full[1]) < 1e-9 and full[2] < 0  # no horizontal correction: z "explains" it
    surf = surface_inverse(j_inv, 1.0) @ e
    assert surf[1] == pytest.approx(-0.7 / 800.0)  # move so both sit 0.7 px either side
    assert surf[2] == pytest.approx(full[2])  # z row unchanged (height compensation owns it)
    assert np.allclose(surface_inverse(j_inv, 0.0), j_inv)
    half = surface_inverse(j_inv, 0.5) @ e
    assert half[1] == pytest.approx(0.5 * surf[1])


def test_tip_weight_falls_with_the_tip_light_disagreement_and_moves_the_fit_to_the_light() -> None:
    assert tip_weight(np.array([100.0, 100.0, 101.0, 100.0]), 1.5) == 1.0  # consistent
    assert tip_weight(np.array([100.0, 93.0, 100.0, 100.0]), 1.5) == pytest.approx((1.5 / 7.0) ** 2)
    assert tip_weight(np.array([100.0, 93.0, 100.0, 100.0]), 0.0) == 1.0  # off
    j = np.array([[1000.0, 0.0, 0.0], [0.0, 800.0, 600.0], [1000.0, 0.0, 0.0], [0.0, 800.0, 0.0]])
    j_inv = np.linalg.pinv(j)
    e = np.array([0.0, -7.0, 0.0, 0.0])  # tip 7 px above the target, light on it
    w = (1.5 / 7.0) ** 2
    v = surface_inverse(j_inv, 1.0, w) @ e
    # the fitted horizontal displacement is the weighted mean of the errors: correcting it leaves
    # the light w d / (1 + w) off the target (equal weights: d / 2 each)
    assert v[1] * 800.0 == pytest.approx(-7.0 * w / (1 + w))
    assert np.allclose(surface_inverse(j_inv, 1.0, 1.0), surface_inverse(j_inv, 1.0))
