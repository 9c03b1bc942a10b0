"""The hand-held operator model and the hand-held mode of the service."""

from __future__ import annotations

import numpy as np
import pytest

from common.schemas import EStop, RobotMode
from services.robot_io.handheld import LEAD_IN, LIFT, SCAN, HandheldParams, make_path_trajectory, make_trajectory

from .conftest import make_rig

START = np.array([0.55, -0.02, 0.10])
END = np.array([0.55, 0.03, 0.10])
CUR = np.array([0.58, 0.0, 0.128])


def peak_frequency_hz(x: np.ndarray, rate_hz: float, smooth_s: float = 0.25) -> float:
    """Frequency of the largest spectral peak of ``x`` after removing a moving average."""
    n = max(int(smooth_s * rate_hz), 1)
    trend = np.convolve(x, np.ones(n) / n, mode="same")
    hp = (x - trend)[n:-n]
    freqs = np.fft.rfftfreq(len(hp), 1.0 / rate_hz)
    power = np.abs(np.fft.rfft(hp * np.hanning(len(hp)))) ** 2
    power[freqs < 2.0] = 0.0
    return float(freqs[np.argmax(power)])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tremor_spectrum_peaks_in_the_physiological_band(seed):
    traj = make_trajectory(START, END, CUR, HandheldParams(), seed)
    scan = traj.phase == SCAN
    for axis in range(3):
        assert 8.0 <= peak_frequency_hz(traj.pos_m[scan, axis], 1000.0) <= 12.0
    amp = np.abs(traj.tremor_m[scan, :2])
    assert 0.1e-3 <= amp.max() <= 0.3e-3 + 1e-9


def test_deterministic_for_a_seed_and_different_across_seeds():
    a = make_trajectory(START, END, CUR, HandheldParams(), 7)
    b = make_trajectory(START, END, CUR, HandheldParams(), 7)
    c = make_trajectory(START, END, CUR, HandheldParams(), 8)
    np.testing.assert_array_equal(a.pos_m, b.pos_m)
    assert not np.array_equal(a.pos_m[: len(c.pos_m)], c.pos_m[: len(a.pos_m)])


@pytest.mark.parametrize("seed", range(4))
def test_scan_phase_speed_drift_and_height_stay_in_the_modelled_ranges(seed):
    p = HandheldParams()
    traj = make_trajectory(START, END, CUR, p, seed)
    assert traj.phase[0] == LEAD_IN and traj.phase[-1] == LIFT
    np.testing.assert_allclose(traj.pos_m[0], CUR)
    scan = traj.phase == SCAN
    hand = traj.pos_m - traj.tremor_m
    along = (hand[scan] - START) @ ((END - START) / np.linalg.norm(END - START))
    assert along[0] < 0.5e-3 and along[-1] == pytest.approx(0.05, abs=1e-6)  # start to end of the line
    duration = scan.sum() / p.sample_rate_hz
    assert 0.05 / 8e-3 <= duration <= 0.05 / 3e-3 + 2 * p.ramp_s  # mean speed within 3-8 mm/s
    speed = np.gradient(along, 1.0 / p.sample_rate_hz)
    assert speed.max() <= 8e-3 + 1e-9
    height_mm = (hand[scan, 2] - START[2]) * 1000.0
    assert height_mm.min() > -3.5 and height_mm.max() < 3.5  # wander + lifts/presses of 1-2 mm
    assert np.abs(np.diff(hand[:, 2])).max() < 1e-4  # smooth: no jumps in the hand path


def test_hand_follows_an_uneven_surface_when_given_one():
    def bumps(x: float, y: float) -> float:
        return 0.10 + 0.004 * np.sin(2 * np.pi * y / 0.03)

    p = HandheldParams(excursion_rate_hz=0.0, height_sd_mm=0.0, drift_sd_mm=0.0, contact_offset_mm=0.0)
    traj = make_trajectory(START, END, CUR, p, 5, surface_z=bumps)
    scan = traj.phase == SCAN
    hand = traj.pos_m[scan] - traj.tremor_m[scan]
    below = np.array([bumps(x, y) for x, y in hand[:, :2]])
    np.testing.assert_allclose(hand[:, 2], below, atol=2e-5)  # on the surface, not the chord
    flat = make_trajectory(START, END, CUR, p, 5)
    np.testing.assert_allclose((flat.pos_m - flat.tremor_m)[flat.phase == SCAN, 2], 0.10, atol=1e-9)


def test_the_operator_presses_in_by_the_contact_offset_on_average():
    # "minimal force while maintaining firm contact": the hand's mean height is the offset below
    # the contact plane, with the wander and the excursions around it
    p = HandheldParams(excursion_rate_hz=0.0, drift_sd_mm=0.0, contact_offset_mm=-0.3)
    heights = []
    for seed in range(6):
        traj = make_trajectory(START, END, CUR, p, seed)
        scan = traj.phase == SCAN
        ramped = np.arange(scan.sum()) / p.sample_rate_hz >= p.ramp_s
        heights.append(((traj.pos_m - traj.tremor_m)[scan, 2][ramped] - START[2]) * 1000.0)
    h = np.concatenate(heights)
    assert h.mean() == pytest.approx(-0.3, abs=0.1)
    assert 0.15 < h.std() < 0.45  # the 0.3 mm wander is still there
    assert np.mean(h < 0.0) > 0.75  # mostly pressed in, not hovering at the verge of contact


def test_rejects_degenerate_lines():
    with pytest.raises(ValueError, match="too short"):
        make_trajectory(START, START + 1e-4, CUR, HandheldParams(), 0)
    with pytest.raises(ValueError, match="finite"):
        make_trajectory(START, END * np.nan, CUR, HandheldParams(), 0)


def test_handheld_mode_drives_the_arm_through_the_safety_path():
    rig = make_rig()
    rig.step(2)
    data = rig.svc._cmd_handheld({"start": START[:2].tolist(), "end": END[:2].tolist(), "seed": 3})
    assert data["start_m"][2] == pytest.approx(0.10)  # z from the surface height
    rig.step(int(6.0 / rig.twin.control_period_s))
    modes = {s.mode for s in rig.log[-100:]}
    assert modes == {RobotMode.HANDHELD}
    # the arm follows the hand: tip tremor shows in the published state (200 Hz)
    scan = rig.svc.handheld.phase == SCAN
    assert scan
    rig.step(int(4.0 / rig.twin.control_period_s))
    ys = np.array([s.tip_pos_m[0] for s in rig.log[-600:]])  # lateral (x) axis of a y-line
    assert 8.0 <= peak_frequency_hz(ys, 200.0) <= 12.0
    # servo twists are refused while the hand-held run owns the arm
    rig.twist([0.01, 0.0, 0.0])
    rig.step(1)
    assert rig.svc.safety.rejected["not_owner"] == 1
    # an e-stop aborts the run; it does not resume after release
    rig.peer.publish(rig.keys.estop, EStop(engage=True, reason="test"))
    rig.step(3)
    assert rig.svc.handheld is None and "e-stop" in rig.svc.handheld_result["reason"]
    rig.peer.publish(rig.keys.estop, EStop(engage=False))
    rig.step(50)
    assert rig.state.mode == RobotMode.IDLE


def test_handheld_run_completes_and_returns_control_to_servo():
    rig = make_rig()
    rig.svc._cmd_handheld({"start": [0.57, 0.0, 0.12], "end": [0.57, 0.006, 0.12], "seed": 1,
                           "params": {"lead_in_height_mm": 2.0, "lift_off_mm": 2.0}})
    duration = rig.svc.handheld.traj.duration_s
    rig.step(int((duration + 0.1) / rig.twin.control_period_s))
    assert rig.svc.handheld is None and rig.svc.handheld_result["reason"] == "done"
    np.testing.assert_allclose(rig.tip(), [0.57, 0.006, 0.122], atol=1.5e-3)
    rig.step(60)
    rig.twist([0.005, 0.0, 0.0])
    rig.step(3)
    assert rig.state.mode == RobotMode.SERVO


SWEEP = np.array([[0.55, -0.02, 0.10], [0.59, -0.02, 0.10], [0.59, 0.0, 0.10], [0.55, 0.0, 0.10]])


def _distance_to_polyline(q: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Horizontal distance (m) of each row of ``q`` (N, 3) to the polyline ``pts``."""
    best = np.full(len(q), np.inf)
    for a, b in zip(pts[:-1, :2], pts[1:, :2], strict=True):
        t = np.clip((q[:, :2] - a) @ (b - a) / np.dot(b - a, b - a), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(q[:, :2] - (a + t[:, None] * (b - a)), axis=1))
    return best


def test_a_path_is_swept_end_to_end_with_rounded_corners():
    p = HandheldParams(excursion_rate_hz=0.0, height_sd_mm=0.0, drift_sd_mm=0.0, contact_offset_mm=0.0)
    traj = make_path_trajectory(SWEEP, CUR, p, 4)
    scan = traj.phase == SCAN
    hand = traj.pos_m[scan] - traj.tremor_m[scan]
    np.testing.assert_allclose(hand[0], SWEEP[0], atol=1e-6)  # its first step
    np.testing.assert_allclose(hand[-1], SWEEP[-1], atol=1e-9)
    off = _distance_to_polyline(hand, SWEEP)
    assert off.max() < p.corner_radius_mm / 1000.0  # a fillet cuts each corner by less than its radius
    assert off.max() > 0.2e-3  # ...but it does cut them
    for corner in SWEEP[1:-1]:  # the hand passes near every corner
        assert np.linalg.norm(hand[:, :2] - corner[:2], axis=1).min() < p.corner_radius_mm / 1000.0
    step = np.linalg.norm(np.diff(hand, axis=0), axis=1) * p.sample_rate_hz
    assert step.max() <= p.speed_max_mm_s / 1000.0 + 1e-6  # no jump at a corner
    length = 0.04 + 0.02 + 0.04
    duration = scan.sum() / p.sample_rate_hz
    assert length / 8e-3 <= duration <= length / 3e-3 + 2 * p.ramp_s


def test_a_path_drifts_across_its_local_direction():
    p = HandheldParams(excursion_rate_hz=0.0, height_sd_mm=0.0, drift_sd_mm=1.0, contact_offset_mm=0.0)
    traj = make_path_trajectory(SWEEP, CUR, p, 2)
    scan = traj.phase == SCAN
    hand = traj.pos_m[scan] - traj.tremor_m[scan]
    off = _distance_to_polyline(hand, SWEEP)
    assert 0.3e-3 < np.percentile(off, 90) < 4e-3  # drift of the order of its 1 mm sd, either side
    np.testing.assert_allclose(hand[:, 2], 0.10, atol=1e-9)  # drift is horizontal


def test_a_two_point_path_is_the_line():
    a = make_trajectory(START, END, CUR, HandheldParams(), 9)
    b = make_path_trajectory(np.stack([START, END]), CUR, HandheldParams(), 9)
    np.testing.assert_array_equal(a.pos_m, b.pos_m)


def test_rejects_degenerate_paths():
    with pytest.raises(ValueError, match="at least two"):
        make_path_trajectory(SWEEP[:1], CUR, HandheldParams(), 0)
    with pytest.raises(ValueError, match="shorter than 1 mm"):
        make_path_trajectory(np.stack([START, START + 1e-4, END]), CUR, HandheldParams(), 0)


def test_robot_state_reports_the_hand_held_phase():
    rig = make_rig()
    rig.svc._cmd_handheld({"path": [[0.57, 0.0, 0.12], [0.57, 0.004, 0.12], [0.573, 0.004, 0.12]], "seed": 1,
                           "params": {"lead_in_height_mm": 2.0, "lift_off_mm": 2.0}})
    duration = rig.svc.handheld.traj.duration_s
    rig.step(int((duration + 0.2) / rig.twin.control_period_s))
    phases = [s.handheld_phase for s in rig.log]
    seen = list(dict.fromkeys(phases))
    assert seen[:3] == [LEAD_IN, SCAN, LIFT] or seen[1:4] == [LEAD_IN, SCAN, LIFT]
    assert all(ph == "" for s, ph in zip(rig.log, phases, strict=True) if s.mode != RobotMode.HANDHELD)
    assert rig.state.handheld_phase == "" and rig.svc.handheld_result["reason"] == "done"
