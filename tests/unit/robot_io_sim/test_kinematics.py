"""Kinematics of the twin's iiwa: REFERENCE.md's DH model, Jacobian, velocity tracking, IK."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import SimulationError
from services.robot_io.sim import DOWN_ROT, MujocoTwin

from .conftest import above

# REFERENCE.md: DH (all a_i = 0) of the KUKA LBR iiwa 14 R820
DH_ALPHA = [-np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, np.pi / 2, 0.0]
DH_D = [0.36, 0.0, 0.42, 0.0, 0.40, 0.0, 0.126]


def dh_flange(q: np.ndarray) -> np.ndarray:
    t = np.eye(4)
    for theta, d, alpha in zip(q, DH_D, DH_ALPHA, strict=True):
        ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
        t = t @ np.array([[ct, -st * ca, st * sa, 0], [st, ct * ca, -ct * sa, 0], [0, sa, ca, d], [0, 0, 0, 1]])
    return t


def set_q(twin: MujocoTwin, q: np.ndarray) -> None:
    twin._teleport(np.asarray(q, dtype=float))  # noqa: SLF001 - test helper: arbitrary joint angles


def test_tip_matches_reference_dh_model(twin: MujocoTwin) -> None:
    rng = np.random.default_rng(0)
    for _ in range(10):
        q = rng.uniform(twin.limits.lower_rad, twin.limits.upper_rad) * 0.8
        set_q(twin, q)
        flange = dh_flange(q)
        pos, rot = twin.tip_pose()
        np.testing.assert_allclose(pos, flange[:3, 3] + flange[:3, 2] * twin.probe_length_m, atol=1e-9)
        np.testing.assert_allclose(rot, flange[:3, :3], atol=1e-9)


def test_home_points_straight_down_above_the_platform(twin: MujocoTwin) -> None:
    pos, rot = twin.tip_pose()
    px, py, pz = twin.cfg.platform_centre_m
    np.testing.assert_allclose(pos, [px, py, pz + twin.cfg.home_height_m], atol=1e-6)
    np.testing.assert_allclose(rot, DOWN_ROT, atol=1e-6)
    assert np.all(twin.q() > twin.limits.lower_rad) and np.all(twin.q() < twin.limits.upper_rad)
    # near the data sheet's common home pose, wrist pitched to point down
    assert np.max(np.abs(np.rad2deg(twin.home_q) - [0, 45, 0, -90, 0, 45, 0])) < 15


def test_limits_are_the_data_sheet_values(twin: MujocoTwin) -> None:
    np.testing.assert_allclose(np.rad2deg(twin.limits.upper_rad), [170, 120, 170, 120, 170, 120, 175])
    np.testing.assert_allclose(np.rad2deg(twin.limits.lower_rad), [-170, -120, -170, -120, -170, -120, -175])
    np.testing.assert_allclose(np.rad2deg(twin.limits.velocity_rad_s), [85, 85, 100, 75, 130, 135, 135])


def test_jacobian_matches_finite_differences(twin: MujocoTwin) -> None:
    q0 = twin.q() + np.array([0.1, -0.2, 0.3, 0.2, -0.1, 0.25, 0.4])
    set_q(twin, q0)
    jac = twin.tip_jacobian()
    p0, r0 = twin.tip_pose()
    eps = 1e-6
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = eps
        set_q(twin, q0 + dq)
        p1, r1 = twin.tip_pose()
        np.testing.assert_allclose((p1 - p0) / eps, jac[:3, j], atol=1e-5)
        skew = (r1 @ r0.T - np.eye(3)) / eps
        np.testing.assert_allclose([skew[2, 1], skew[0, 2], skew[1, 0]], jac[3:, j], atol=1e-5)


def test_joint_velocity_moves_the_tip_as_j_dq(twin: MujocoTwin) -> None:
    dq = np.array([0.05, -0.04, 0.03, 0.06, -0.05, 0.04, 0.1])
    jac = twin.tip_jacobian()
    p0 = twin.tip_pose()[0]
    twin.command_joint_velocity(dq)
    twin.step()
    dt = twin.control_period_s
    np.testing.assert_allclose(twin.dq(), dq)
    np.testing.assert_allclose(twin.q(), twin.home_q + dq * dt, atol=1e-12)
    np.testing.assert_allclose(twin.tip_pose()[0] - p0, jac[:3] @ dq * dt, atol=2e-7)
    np.testing.assert_allclose(twin.tip_velocity(), twin.tip_jacobian()[:3] @ dq)


def test_cartesian_command_is_tracked_over_a_second(twin: MujocoTwin) -> None:
    v = np.array([0.005, -0.003, 0.002])
    p0 = twin.tip_pose()[0]
    steps = int(round(1.0 / twin.control_period_s))
    for _ in range(steps):
        twin.command_joint_velocity(np.linalg.pinv(twin.tip_jacobian()) @ np.concatenate([v, np.zeros(3)]))
        twin.step()
    np.testing.assert_allclose(twin.tip_pose()[0] - p0, v * 1.0, atol=2e-6)
    np.testing.assert_allclose(twin.tip_pose()[1], DOWN_ROT, atol=1e-4)


def test_velocity_and_position_limits_are_enforced(twin: MujocoTwin) -> None:
    twin.command_joint_velocity(np.full(7, 10.0))
    twin.step()
    np.testing.assert_allclose(twin.dq(), twin.limits.velocity_rad_s)
    set_q(twin, twin.limits.upper_rad - 1e-4)
    twin.command_joint_velocity(np.full(7, 0.5))
    twin.step()
    np.testing.assert_allclose(twin.q(), twin.limits.upper_rad)
    np.testing.assert_allclose(twin.dq(), 0.0)


def test_place_tip_reaches_the_target_pointing_down(twin: MujocoTwin) -> None:
    target = above(twin, "stomach_phantom", 12.0, dx_m=0.01, dy_m=-0.015)
    twin.place_tip(target)
    pos, rot = twin.tip_pose()
    np.testing.assert_allclose(pos, target, atol=1e-6)
    np.testing.assert_allclose(rot, DOWN_ROT, atol=1e-5)
    np.testing.assert_allclose(twin.dq(), 0.0)
    assert twin.truth().contact_height_mm == pytest.approx(12.0, abs=1e-3)


def test_place_tip_with_a_tilted_probe(twin: MujocoTwin) -> None:
    tilt = np.deg2rad(10.0)
    about_x = np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
    rot = about_x @ DOWN_ROT
    target = above(twin, "rump_steak", 8.0)
    twin.place_tip(target, rot)
    pos, got = twin.tip_pose()
    np.testing.assert_allclose(pos, target, atol=1e-6)
    np.testing.assert_allclose(got, rot, atol=1e-5)
    spot = twin.light_spot()  # the light follows the tilted axis
    np.testing.assert_allclose(spot.centre_m, pos + rot[:, 2] * spot.height_mm / 1e3, atol=1e-9)
    assert spot.centre_m[2] == pytest.approx(twin.surface_z_m(*spot.centre_m[:2]), abs=1e-6)
    assert abs(spot.centre_m[1] - pos[1]) > 0.001  # ... away from the point below the tip


def test_set_sample_moves_above_its_centre(twin: MujocoTwin) -> None:
    for sid in twin.sample_ids:
        twin.set_sample(sid)
        pos = twin.tip_pose()[0]
        np.testing.assert_allclose(pos[:2], twin.samples[sid].centre_xy_m, atol=1e-6)
        assert twin.truth().sample_id == sid
        assert twin.truth().contact_height_mm == pytest.approx(twin.cfg.above_sample_height_m * 1e3, abs=1e-3)
        np.testing.assert_allclose(twin.surface_xy_m(), (0.0, 0.0), atol=1e-6)


def test_unreachable_target_raises(twin: MujocoTwin) -> None:
    with pytest.raises(SimulationError, match="IK"):
        twin.place_tip(np.array([1.5, 0.0, 0.1]))
