"""The twin's scene: compiles cleanly, runs without physics warnings, is deterministic."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from common.errors import ConfigError, SimulationError, ValidationError
from services.robot_io.sim import MujocoTwin, TwinConfig, make_twin, mjcf
from services.robot_io.sim.twin import _compile

from .conftest import above


def test_scene_compiles_without_warnings_and_has_the_named_parts() -> None:
    warnings: list[str] = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(warnings.append)
    try:
        model = _compile(TwinConfig())
    finally:
        mujoco.set_mju_user_warning(previous)
    assert warnings == []
    for name in mjcf.JOINT_NAMES:
        assert model.joint(name).type == mujoco.mjtJoint.mjJNT_HINGE
    assert model.site("probe_tip").id >= 0
    assert {model.camera(i).name for i in range(model.ncam)} == {"scene", "wrist"}
    for sid in ("liver_phantom", "stomach_phantom", "rump_steak", "lamb_liver"):
        assert model.joint(f"{sid}_slide").type == mujoco.mjtJoint.mjJNT_SLIDE
        assert model.geom(f"{sid}_surface").type == mujoco.mjtGeom.mjGEOM_HFIELD


def test_only_the_tip_collides() -> None:
    model = _compile(TwinConfig())
    colliding = [model.geom(i).name for i in range(model.ngeom) if model.geom_contype[i]]
    assert colliding == ["tip_collider"]


def test_steps_with_contact_raise_no_warning(twin: MujocoTwin) -> None:
    twin.place_tip(above(twin, "rump_steak", -3.0))
    for _ in range(100):
        twin.step()
    assert all(w.number == 0 for w in twin.data.warning)
    assert twin.time_ns() == 100 * 5_000_000


def test_physics_warning_raises_simulation_error(twin: MujocoTwin) -> None:
    qadr = twin.model.jnt_qposadr[twin.model.joint("lamb_liver_slide").id]
    twin.data.qpos[qadr] = np.nan
    messages: list[str] = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(messages.append)  # instead of MuJoCo's MUJOCO_LOG.TXT in the cwd
    try:
        with pytest.raises(SimulationError, match="BADQPOS"):
            twin.step()
    finally:
        mujoco.set_mju_user_warning(previous)
    assert any("QPOS" in m for m in messages)


def _trajectory(seed: int) -> np.ndarray:
    with MujocoTwin(TwinConfig(seed=seed, render_threads=False)) as tw:
        tw.randomize(np.random.default_rng(seed))
        tw.place_tip(above(tw, "liver_phantom", 2.0))
        rows = []
        for k in range(120):
            jac = tw.tip_jacobian()
            v = np.array([0.004 * np.sin(k / 20), 0.003, -0.01, 0, 0, 0])
            tw.command_joint_velocity(np.linalg.pinv(jac) @ v)
            tw.step()
            rows.append(np.concatenate([tw.data.qpos, tw.data.qvel, [tw.external_force_n()]]))
        return np.array(rows)


def test_same_seed_same_commands_give_bitwise_identical_trajectories() -> None:
    a, b = _trajectory(3), _trajectory(3)
    assert np.array_equal(a, b)
    assert np.max(a[:, -1]) > 0.1  # the run did press into the tissue


def test_different_seeds_give_different_surfaces() -> None:
    cfg_a, cfg_b = TwinConfig(seed=1), TwinConfig(seed=2)
    hf_a, hf_b = _compile(cfg_a).hfield_data, _compile(cfg_b).hfield_data
    assert not np.allclose(hf_a, hf_b)


def test_config_is_checked() -> None:
    with pytest.raises(ConfigError):
        MujocoTwin(TwinConfig(physics_dt_s=0.003, control_period_s=0.006))


def test_make_twin_builds_from_a_mapping() -> None:
    with make_twin(seed=5, render_threads=False, scene_camera={"fovy_deg": 30.0}) as tw:
        assert tw.cfg.seed == 5
        assert tw.model.cam_fovy[tw.model.camera("scene").id] == pytest.approx(30.0)


def test_bad_commands_are_rejected(twin: MujocoTwin) -> None:
    with pytest.raises(ValidationError):
        twin.command_joint_velocity(np.full(7, np.nan))
    with pytest.raises(ValidationError):
        twin.command_joint_velocity(np.zeros(6))
    with pytest.raises(ValidationError):
        twin.set_sample("pork_belly")
    with pytest.raises(ValidationError):
        twin.place_tip(np.array([0.6, 0.0]))


def test_a_shifted_layout_moves_every_sample_to_the_next_place() -> None:
    from services.robot_io.sim.config import shifted_layout

    base = TwinConfig().samples
    names = list(base)
    for shift in (1, 2, 3):
        moved = shifted_layout(base, shift)
        assert list(moved) == names
        for i, name in enumerate(names):
            assert moved[name].offset_xy_m == base[names[(i + shift) % 4]].offset_xy_m
            assert moved[name].colour_rgb == base[name].colour_rgb  # only the place changes
    assert shifted_layout(base, 4) == base
    with MujocoTwin(TwinConfig(samples=shifted_layout(base, 1), render_threads=False)) as tw:
        lamb = tw.samples["lamb_liver"].centre_xy_m
        assert tw.sample_at(*lamb) == "lamb_liver"
        np.testing.assert_allclose(np.subtract(lamb, TwinConfig().platform_centre_m[:2]),
                                   base[names[0]].offset_xy_m, atol=1e-9)
