"""Tissue compliance: pressing the probe in indents each sample by F/k; contact truth."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from services.robot_io.sim import MujocoTwin

from .conftest import above


def move_tip(twin: MujocoTwin, velocity_m_s: np.ndarray, duration_s: float) -> None:
    """Drive the tip at a Cartesian velocity (orientation held) through joint velocities."""
    for _ in range(int(round(duration_s / twin.control_period_s))):
        twin.command_joint_velocity(np.linalg.pinv(twin.tip_jacobian()) @ np.concatenate([velocity_m_s, np.zeros(3)]))
        twin.step()


def hold(twin: MujocoTwin, duration_s: float) -> None:
    twin.command_joint_velocity(np.zeros(7))
    for _ in range(int(round(duration_s / twin.control_period_s))):
        twin.step()


@pytest.mark.parametrize("sample_id", ["liver_phantom", "stomach_phantom", "rump_steak", "lamb_liver"])
def test_pressing_in_indents_by_force_over_stiffness(twin: MujocoTwin, sample_id: str) -> None:
    twin.place_tip(above(twin, sample_id, 2.0, dx_m=0.006, dy_m=-0.004))
    assert twin.contact_force_n() == 0.0
    move_tip(twin, np.array([0.0, 0.0, -0.010]), 0.8)  # 8 mm down: 6 mm past the contact plane
    hold(twin, 0.6)
    truth = twin.truth()
    indentation = twin.indentation_m(sample_id)
    force_up = twin.external_force_n()
    assert truth.in_contact and truth.sample_id == sample_id
    assert truth.contact_height_mm == pytest.approx(-6.0, abs=0.01)
    assert indentation == pytest.approx(force_up / twin.stiffness_n_m(sample_id), rel=0.01)
    # the block moves with the tip (soft-contact penetration and surface slope: < 0.1 mm)
    assert indentation * 1e3 == pytest.approx(-truth.contact_height_mm, abs=0.1)
    assert truth.contact_force_n >= force_up * 0.98


def test_stiffness_order_follows_the_reference(twin: MujocoTwin) -> None:
    k = {sid: twin.stiffness_n_m(sid) for sid in twin.sample_ids}
    assert k["lamb_liver"] < k["rump_steak"] < k["stomach_phantom"] < k["liver_phantom"]


def test_lifting_off_releases_the_tissue(twin: MujocoTwin) -> None:
    twin.place_tip(above(twin, "rump_steak", -4.0))
    assert twin.external_force_n() > 0.5
    move_tip(twin, np.array([0.0, 0.0, 0.02]), 0.5)
    hold(twin, 0.3)
    assert twin.contact_force_n() == 0.0
    assert not twin.truth().in_contact
    assert abs(twin.indentation_m("rump_steak")) < 1e-5


def test_place_tip_below_the_surface_settles_in_contact(twin: MujocoTwin) -> None:
    twin.place_tip(above(twin, "lamb_liver", -5.0))
    force = twin.external_force_n()
    assert force == pytest.approx(twin.indentation_m("lamb_liver") * twin.stiffness_n_m("lamb_liver"), rel=0.02)
    assert twin.truth().contact_height_mm == pytest.approx(-5.0, abs=1e-3)
    hold(twin, 0.2)  # already at rest: nothing moves
    assert twin.external_force_n() == pytest.approx(force, rel=0.01)


def test_surface_is_uneven_and_matches_mujocos_collision_geometry(twin: MujocoTwin) -> None:
    rest = mujoco.MjData(twin.model)  # tissue at rest
    mujoco.mj_kinematics(twin.model, rest)
    groups = np.array([0, 1, 0, 0, 0, 0], dtype=np.uint8)
    rng = np.random.default_rng(4)
    for g in twin.samples.values():
        # generic points (MuJoCo's own ray cast misses the height field exactly on its grid lines)
        pts = np.array(g.centre_xy_m) + rng.uniform(-0.033, 0.033, (40, 2))
        z_ray = [1.0 - mujoco.mj_ray(twin.model, rest, np.array([x, y, 1.0]), np.array([0.0, 0.0, -1.0]),
                                     groups, 1, -1, np.array([-1], dtype=np.int32)) for x, y in pts]
        z_twin = [twin.surface_z_m(x, y) for x, y in pts]
        np.testing.assert_allclose(z_twin, z_ray, atol=1e-9)
        assert 0.002 < np.ptp(z_twin) <= g.relief_m + 1e-9  # bumps of a few mm
        # on a grid line (the sample centre lies on one) the surface is continuous
        x0, y0 = g.centre_xy_m
        assert twin.surface_z_m(x0, y0 + 0.01) == pytest.approx(twin.surface_z_m(x0 + 1e-7, y0 + 0.01), abs=1e-7)


def test_sample_lookup_and_local_coordinates(twin: MujocoTwin) -> None:
    g = twin.samples["stomach_phantom"]
    twin.place_tip(above(twin, "stomach_phantom", 5.0, dx_m=0.012, dy_m=-0.02))
    np.testing.assert_allclose(twin.surface_xy_m(), (0.012, -0.02), atol=1e-6)
    assert twin.sample_at(*g.centre_xy_m) == "stomach_phantom"
    px, py, _ = twin.cfg.platform_centre_m
    assert twin.sample_at(px, py) == ""  # the gap between the samples
