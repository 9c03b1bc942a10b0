"""Cartesian velocity interface: DLS resolution, orientation hold, limits, singularities."""

from __future__ import annotations

import numpy as np
import pytest

from services.robot_io import kinematics as kin
from services.robot_io.backends import KinematicArm, KinematicConfig
from services.robot_io.control import (
    CartesianController,
    ControlConfig,
    condition_number,
    jacobian_rate,
    singularity_scale,
)

PROBE_M = 0.12
LIMITS = kin.IIWA14_LIMITS


def controller(**overrides: float) -> CartesianController:
    return CartesianController(ControlConfig(**overrides), LIMITS)


def arm_at(q: np.ndarray) -> KinematicArm:
    arm = KinematicArm(KinematicConfig(probe_length_m=PROBE_M))
    arm.set_q(q)
    return arm


def planar_down_pose(shoulder_deg: float, elbow_deg: float) -> np.ndarray:
    """Joint angles in the x-z plane with the probe pointing straight down."""
    return np.deg2rad([0.0, shoulder_deg, 0.0, elbow_deg, 0.0, 180.0 - shoulder_deg + elbow_deg, 0.0])


def resolve_once(ctl: CartesianController, arm: KinematicArm, v: np.ndarray, dt: float = 1.0):
    pos, rot = arm.tip_pose()
    return ctl.resolve(v, arm.q(), arm.tip_jacobian(), rot, dt)


@pytest.mark.parametrize("q", [kin.HOME_Q_RAD, planar_down_pose(60, -60),
                               kin.HOME_Q_RAD + np.array([0.3, -0.1, 0.2, 0.15, -0.2, 0.1, 0.4])])
@pytest.mark.parametrize("v", [[0.005, 0, 0], [0, -0.01, 0], [0.003, 0.004, -0.002]])
def test_dls_resolves_twist_exactly_away_from_singularities(q, v):
    arm = arm_at(q)
    ctl = controller()
    ctl.reset(arm.tip_pose()[1])
    ctl.reference_rot = arm.tip_pose()[1]  # no orientation error: the task is the twist alone
    jac = arm.tip_jacobian()
    assert condition_number(jac) < 17
    res = resolve_once(ctl, arm, np.array(v))
    np.testing.assert_allclose(jac @ res.dq_rad_s, np.concatenate([v, np.zeros(3)]), atol=1e-12)
    # minimum-norm solution (what the undamped pseudo-inverse gives)
    np.testing.assert_allclose(res.dq_rad_s, np.linalg.pinv(jac) @ np.concatenate([v, np.zeros(3)]), atol=1e-10)
    assert res.singularity_scale == 1.0 and res.velocity_scale == 1.0


def test_jacobian_rate_matches_finite_differences():
    q = kin.HOME_Q_RAD + np.array([0.1, -0.2, 0.3, 0.1, -0.2, 0.1, 0.3])
    dq = np.random.default_rng(0).normal(size=7)
    h = 1e-6
    fd = (kin.tip_jacobian(q + h * dq, PROBE_M) - kin.tip_jacobian(q - h * dq, PROBE_M)) / (2 * h)
    np.testing.assert_allclose(jacobian_rate(kin.tip_jacobian(q, PROBE_M), dq), fd, atol=1e-8)


def run_motion(arm: KinematicArm, ctl: CartesianController, v: np.ndarray, seconds: float) -> list[float]:
    tilts = []
    for _ in range(int(seconds / arm.control_period_s)):
        res = resolve_once(ctl, arm, v, arm.control_period_s)
        arm.command_joint_velocity(res.dq_rad_s)
        arm.step()
        tilts.append(kin.tilt_from_down_rad(arm.tip_pose()[1]))
    return tilts


def test_orientation_held_straight_down_while_moving():
    arm = arm_at(kin.HOME_Q_RAD)
    ctl = controller()
    ctl.reset(arm.tip_pose()[1])
    yaw0 = ctl.reference_rot[:, 0].copy()
    p0 = arm.tip_pose()[0]
    tilts = run_motion(arm, ctl, np.array([0.02, -0.015, 0.01]), 2.0)
    assert max(np.rad2deg(tilts)) < 0.01
    np.testing.assert_allclose(arm.tip_pose()[1][:, 0], yaw0, atol=1e-4)  # yaw held too
    np.testing.assert_allclose(arm.tip_pose()[0] - p0, [0.04, -0.03, 0.02], atol=1e-4)


def test_orientation_error_is_corrected_back_to_straight_down():
    q = kin.HOME_Q_RAD.copy()
    q[5] += np.deg2rad(4.0)  # wrist pitched: probe tilted 4 degrees
    arm = arm_at(q)
    ctl = controller()
    ctl.reset(arm.tip_pose()[1])
    assert np.rad2deg(kin.tilt_from_down_rad(arm.tip_pose()[1])) == pytest.approx(4.0, abs=1e-6)
    tilts = run_motion(arm, ctl, np.zeros(3), 1.5)
    assert np.rad2deg(tilts[-1]) < 0.01
    assert tilts[-1] < tilts[len(tilts) // 3] < tilts[0]


def test_joint_velocity_limits_scale_uniformly_and_keep_direction():
    arm = arm_at(kin.HOME_Q_RAD)
    ctl = controller(joint_accel_rad_s2=1e9)
    ctl.reset(arm.tip_pose()[1])
    ctl.reference_rot = arm.tip_pose()[1]
    v = np.array([0.6, -0.4, 0.3])  # far beyond what the joint velocity limits allow
    res = resolve_once(ctl, arm, v)
    vmax = LIMITS.velocity_rad_s * ctl.cfg.joint_velocity_fraction
    assert res.velocity_scale < 1.0
    assert np.all(np.abs(res.dq_rad_s) <= vmax + 1e-12)
    assert np.isclose(np.max(np.abs(res.dq_rad_s) / vmax), 1.0)  # the binding joint at its limit
    tip = arm.tip_jacobian() @ res.dq_rad_s
    np.testing.assert_allclose(tip[:3], v * res.velocity_scale, atol=1e-12)  # same direction
    np.testing.assert_allclose(tip[3:], 0.0, atol=1e-12)


def toward_singularity(arm: KinematicArm) -> np.ndarray:
    """Unit tip direction that straightens the elbow (joint 4 toward 0) at a planar pose."""
    e4 = np.zeros(7)
    e4[3] = 1.0
    v = arm.tip_jacobian()[:3] @ e4
    return v / np.linalg.norm(v)


def test_singularity_slow_down_only_toward_the_singularity():
    scales = []
    for elbow in (-30.0, -25.0):
        arm = arm_at(planar_down_pose(60, elbow))
        ctl = controller()
        ctl.reset(arm.tip_pose()[1])
        cond = condition_number(arm.tip_jacobian())
        assert 17 < cond < 30
        v = 0.01 * toward_singularity(arm)
        toward = resolve_once(ctl, arm, v)
        speed = np.linalg.norm(arm.tip_jacobian()[:3] @ toward.dq_rad_s)
        assert toward.singularity_scale == pytest.approx(singularity_scale(cond, 17, 30))
        assert speed == pytest.approx(0.01 * toward.singularity_scale, rel=1e-6)
        assert "singularity" in toward.faults
        ctl.reset(arm.tip_pose()[1])
        away = resolve_once(ctl, arm, -v)
        assert away.singularity_scale == 1.0
        assert np.linalg.norm(arm.tip_jacobian()[:3] @ away.dq_rad_s) == pytest.approx(0.01, rel=1e-6)
        scales.append(toward.singularity_scale)
    assert 1.0 > scales[0] > scales[1] > 0.0  # slower the closer to the singularity


def test_singularity_halt_beyond_stop_threshold():
    arm = arm_at(planar_down_pose(60, -20))
    assert condition_number(arm.tip_jacobian()) > 30
    ctl = controller()
    ctl.reset(arm.tip_pose()[1])
    res = resolve_once(ctl, arm, 0.01 * toward_singularity(arm))
    np.testing.assert_array_equal(res.dq_rad_s, 0.0)
    # integrating toward it never crosses the stop threshold
    arm = arm_at(planar_down_pose(60, -30))
    ctl.reset(arm.tip_pose()[1])
    v = 0.05 * toward_singularity(arm)
    conds = []
    for _ in range(1000):
        res = resolve_once(ctl, arm, v, arm.control_period_s)
        arm.command_joint_velocity(res.dq_rad_s)
        arm.step()
        conds.append(condition_number(arm.tip_jacobian()))
    assert max(conds) < 30.5
    assert conds[-1] > 25  # it did approach


def test_joint_limit_margin_blocks_motion_toward_the_limit():
    q = kin.HOME_Q_RAD.copy()
    q[0] = LIMITS.upper_rad[0] - 0.05  # inside the 0.1 rad margin
    arm = arm_at(q)
    ctl = controller()
    ctl.reset(arm.tip_pose()[1])
    ctl.reference_rot = arm.tip_pose()[1]
    jac = arm.tip_jacobian()
    v = 0.01 * jac[:3, 0] / np.linalg.norm(jac[:3, 0])  # what joint 1 turning toward its limit does
    res = resolve_once(ctl, arm, v)
    assert res.dq_rad_s[0] <= 0.0
    assert 0 in res.locked_joints and "joint_limit" in res.faults
    np.testing.assert_allclose(jac[:3] @ res.dq_rad_s, v, atol=1e-9)  # redundancy keeps the tip motion
    ctl.reset(arm.tip_pose()[1])
    ctl.reference_rot = arm.tip_pose()[1]
    back = resolve_once(ctl, arm, -v)  # away from the limit: free
    assert back.locked_joints == ()


def test_joint_limit_never_crossed_when_driving_into_it():
    q = kin.HOME_Q_RAD.copy()
    q[0] = LIMITS.upper_rad[0] - 0.2
    arm = arm_at(q)
    ctl = controller()
    ctl.reset(arm.tip_pose()[1])
    for _ in range(2000):
        jac = arm.tip_jacobian()
        v = 0.05 * jac[:3, 0] / np.linalg.norm(jac[:3, 0])
        res = resolve_once(ctl, arm, v, arm.control_period_s)
        arm.command_joint_velocity(res.dq_rad_s)
        arm.step()
    assert arm.q()[0] <= LIMITS.upper_rad[0] - 0.1 + 0.01


def test_acceleration_limit_ramps_starts_and_stops():
    arm = arm_at(kin.HOME_Q_RAD)
    ctl = controller(joint_accel_rad_s2=2.0)
    ctl.reset(arm.tip_pose()[1])
    dt = arm.control_period_s
    prev = np.zeros(7)
    limited = 0
    for _ in range(100):
        res = resolve_once(ctl, arm, np.array([0.05, 0.0, 0.0]), dt)
        assert np.max(np.abs(res.dq_rad_s - prev)) <= 2.0 * dt + 1e-12
        limited += res.accel_limited
        prev = res.dq_rad_s
    assert limited > 0
    steps = 0
    while np.any(prev):
        dq = ctl.stop(dt)
        assert np.max(np.abs(dq - prev)) <= 2.0 * dt + 1e-12
        prev = dq
        steps += 1
    assert steps > 1  # a ramp, not a jump
    assert not np.any(ctl.stop(dt, hard=True))
