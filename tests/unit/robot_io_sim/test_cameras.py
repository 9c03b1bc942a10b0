"""Cameras and perception labels: truth pixels, light spot, tip box, wrist images vs height."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import SimulationError
from services.robot_io.sim import MujocoTwin

from .conftest import above


def test_frames_have_the_configured_shapes_and_types(twin: MujocoTwin) -> None:
    scene, wrist = twin.cameras["scene"], twin.cameras["wrist"]
    rgb, grey = scene.grab(), wrist.grab()
    assert rgb.shape == (scene.height, scene.width, 3) == (480, 640, 3) and rgb.dtype == np.uint8
    assert grey.shape == (wrist.height, wrist.width) == (120, 160) and grey.dtype == np.uint8


def test_async_frame_shows_the_state_at_submission(twin: MujocoTwin) -> None:
    twin.place_tip(above(twin, "rump_steak", 20.0))
    future = twin.cameras["wrist"].submit()
    stamp = twin.time_ns()
    for _ in range(10):  # physics runs on while the frame renders
        twin.step()
    frame = future.result(timeout=30)
    assert frame.stamp_ns == stamp
    twin.place_tip(above(twin, "rump_steak", 20.0))
    assert np.array_equal(frame.image, twin.cameras["wrist"].grab())


def test_projection_centre_and_behind_camera(twin: MujocoTwin) -> None:
    m, d = twin.model, twin.data
    cam = m.camera("scene").id
    pos, rot = d.cam_xpos[cam], d.cam_xmat[cam].reshape(3, 3)
    ahead, behind = pos - rot[:, 2] * 0.5, pos + rot[:, 2] * 0.5
    px = twin.project_scene_px(np.vstack([ahead, behind]))
    np.testing.assert_allclose(px[0], [319.5, 239.5], atol=1e-9)
    assert np.all(np.isnan(px[1]))


@pytest.mark.parametrize("sample_id", ["liver_phantom", "lamb_liver"])
def test_truth_pixels_match_what_is_rendered(twin: MujocoTwin, sample_id: str) -> None:
    twin.place_tip(above(twin, sample_id, 5.0, dx_m=0.01, dy_m=-0.01))
    truth = twin.truth()
    labels = twin.scene_labels()
    assert labels.tip_box_px is not None
    u0, v0, u1, v1 = labels.tip_box_px
    tip_u, tip_v = truth.tip_px
    assert u0 < tip_u < u1 and abs(tip_u - (u0 + u1) / 2) < 1.5
    assert 0.0 <= v1 - tip_v <= 6.0  # the tube's end face, seen from above, lies just below the axis point
    vs, us = np.nonzero(labels.light_mask)
    np.testing.assert_allclose([us.mean(), vs.mean()], truth.light_px, atol=2.0)
    np.testing.assert_allclose(twin.project_scene_px(np.array(truth.light_pos_m))[0], truth.light_px)


def test_light_spot_is_visible_in_the_scene_near_the_tip(twin: MujocoTwin) -> None:
    twin.place_tip(above(twin, "rump_steak", 40.0))  # probe and spot well away from the liver phantom
    dark = twin.cameras["scene"].grab().astype(float).sum(axis=2)
    for height_mm in (20.0, 0.0, -5.0):
        twin.place_tip(above(twin, "liver_phantom", height_mm))
        truth = twin.truth()
        image = twin.cameras["scene"].grab().astype(float).sum(axis=2)
        mask = twin.scene_light_mask()
        vs, us = np.nonzero(mask)
        assert mask.sum() > 50
        # the spot surrounds the point where the probe axis meets the surface (the tube may hide
        # its middle), near the tip
        assert us.min() < truth.light_px[0] < us.max() and vs.min() < truth.light_px[1] < vs.max()
        assert np.hypot(us.mean() - truth.light_px[0], vs.mean() - truth.light_px[1]) < 4.0
        # ... which is the tip itself at the contact plane and ~1 px per mm of height away from it
        assert np.hypot(*(np.array(truth.light_px) - truth.tip_px)) < 2.0 * abs(height_mm) + 1.0
        assert image[mask].mean() > dark[mask].mean() + 60  # brighter than the same tissue unlit


def test_light_mask_is_occluded_by_the_probe(twin: MujocoTwin) -> None:
    twin.place_tip(above(twin, "rump_steak", 15.0))
    mask = twin.scene_light_mask()
    box = twin.tip_box_px()
    assert box is not None
    u0, v0, u1, v1 = (int(round(b + 0.5)) for b in box)
    assert not mask[v0:v1, u0:u1].any() or mask[v0:v1, u0:u1].mean() < 0.2


@pytest.mark.parametrize("height_mm", [0.0, -0.5, 3.0])
def test_whole_light_mask_is_centred_where_the_light_meets_the_tissue(twin: MujocoTwin, height_mm: float) -> None:
    # the stomach phantom is the bumpiest sample: its decal floats highest above the surface
    for sample_id in ("stomach_phantom", "rump_steak"):
        twin.place_tip(above(twin, sample_id, height_mm, dx_m=0.008, dy_m=-0.006))
        truth = twin.truth()
        labels = twin.scene_labels(whole_spot=True)
        whole = labels.whole_light_mask()
        assert not (labels.light_mask & ~whole).any()  # the visible part is in it
        assert whole.sum() > 1.2 * labels.light_mask.sum()  # the probe hides some
        vs, us = np.nonzero(whole)
        # perspective makes the near (lower) half of the projected spot larger: a few tenths of a px
        np.testing.assert_allclose([us.mean(), vs.mean()], truth.light_px, atol=0.6)
        vs, us = np.nonzero(labels.light_mask)
        assert vs.mean() - truth.light_px[1] > 0.8  # the visible crescent lies below the probe


def test_whole_light_mask_is_only_there_when_asked_for(twin: MujocoTwin) -> None:
    twin.place_tip(above(twin, "rump_steak", 5.0))
    with pytest.raises(SimulationError, match="whole_spot"):
        twin.scene_labels().whole_light_mask()


def test_scene_decal_lies_on_the_scene_cameras_line_of_sight(twin: MujocoTwin) -> None:
    twin.place_tip(above(twin, "stomach_phantom", 0.0, dx_m=0.008, dy_m=-0.006))
    spot, snap = twin.light_spot(), twin.scene_snapshot()
    origin = snap.mocap_pos[twin._decal_mocap]
    height = float(np.mean(snap.decal_pos[np.isin(snap.decal_geom_ids, snap.lit_geom_ids), 2]))
    disc_centre = origin + spot.normal * height
    eye = twin.data.cam_xpos[twin.model.camera("scene").id]
    ray = spot.centre_m - eye
    off_ray = np.linalg.norm(np.cross(disc_centre - eye, ray)) / np.linalg.norm(ray)
    assert height > 2e-4 and off_ray < 1e-9  # the decal floats, but on the sight line
    assert abs(float((origin - spot.centre_m) @ spot.normal)) < 1e-9  # it slid within its plane
    np.testing.assert_allclose(twin.snapshot().mocap_pos[twin._decal_mocap], spot.centre_m)  # wrist: as before


def test_tip_box_hidden_when_pressed_deep(twin: MujocoTwin) -> None:
    twin.place_tip(above(twin, "lamb_liver", -12.0))
    assert twin.tip_box_px() is None  # the last 10 mm of the tube are inside the tissue


def _wrist_sweep(twin: MujocoTwin, sample_id: str, heights_mm: np.ndarray) -> np.ndarray:
    frames = []
    for h in heights_mm:
        twin.place_tip(above(twin, sample_id, float(h), dx_m=-0.005, dy_m=0.004))
        frames.append(twin.cameras["wrist"].grab().astype(float))
    return np.array(frames)


@pytest.mark.parametrize("sample_id", ["rump_steak", "liver_phantom"])
def test_wrist_images_change_visibly_and_monotonically_with_height(twin: MujocoTwin, sample_id: str) -> None:
    heights = np.arange(-10.0, 40.01, 2.5)
    frames = _wrist_sweep(twin, sample_id, heights)
    n = len(frames)
    diff = np.array([[np.abs(frames[i] - frames[j]).mean() for j in range(n)] for i in range(n)])
    off_diagonal = diff[~np.eye(n, dtype=bool)]
    assert off_diagonal.min() > 0.5  # every pair of heights 2.5 mm or more apart is distinguishable (DN)
    # neighbouring heights are more alike than distant ones
    assert all(diff[i, i + 1] < diff[i, min(i + 8, n - 1)] for i in range(n - 8))
    # the lit region's mean image row moves steadily (the spot slides along the probe axis)
    rows = []
    for frame in frames:
        vs, _ = np.nonzero(frame > np.median(frame) + 25)
        rows.append(vs.mean())
    ranks = np.argsort(np.argsort(rows))
    spearman = np.corrcoef(ranks, np.arange(n))[0, 1]
    assert spearman > 0.98


def test_wrist_spot_grows_and_dims_out_of_contact(twin: MujocoTwin) -> None:
    frames = _wrist_sweep(twin, "lamb_liver", np.array([5.0, 20.0, 40.0]))
    peaks = [f.max() for f in frames]
    lit = [(f > np.median(f) + 15).sum() for f in frames]
    assert peaks[0] > peaks[1] > peaks[2]
    assert lit[0] < lit[2]


def test_randomize_changes_the_scene_and_reset_restores_it(twin: MujocoTwin) -> None:
    point = np.array([[0.6, 0.0, 0.07]])
    px0, img0 = twin.project_scene_px(point), twin.cameras["scene"].grab()
    twin.randomize(np.random.default_rng(7))
    px1, img1 = twin.project_scene_px(point), twin.cameras["scene"].grab()
    shift = np.linalg.norm(px1 - px0)
    assert 0.05 < shift < 15.0  # a few mm / tenths of a degree of camera jitter
    assert np.abs(img1.astype(float) - img0).mean() > 1.0
    twin.reset()
    np.testing.assert_allclose(twin.project_scene_px(point), px0)
    assert np.array_equal(twin.cameras["scene"].grab(), img0)


def test_randomize_with_an_albedo_range_darkens_the_samples(twin: MujocoTwin) -> None:
    mats = [twin._sample_mat[s] for s in twin.sample_ids]
    base = twin.model.mat_rgba[mats, :3].copy()
    twin.randomize(np.random.default_rng(3))
    tint_only = twin.model.mat_rgba[mats, :3] / base
    twin.randomize(np.random.default_rng(3), albedo_range=(0.4, 0.5))
    dark = twin.model.mat_rgba[mats, :3] / base
    twin.reset()
    assert np.all((tint_only >= 0.9 - 1e-6) & (tint_only <= 1.1 + 1e-6))  # tint alone: +-10 %
    assert np.all((dark >= 0.4 * 0.9 - 1e-6) & (dark <= 0.5 * 1.1 + 1e-6))  # and one factor in [0.4, 0.5]
    np.testing.assert_allclose(twin.model.mat_rgba[mats, :3], base)


def test_randomize_with_a_glow_range_recolours_the_spot_and_reset_restores_it(twin: MujocoTwin) -> None:
    twin.place_tip(above(twin, "rump_steak", 5.0))
    base = twin.light_spot().layout
    assert base is not None
    twin.randomize(np.random.default_rng(4), glow_range=(0.5, 0.6))
    dim = twin.light_spot().layout
    assert dim is not None
    opaque = base.rgba[:, 3] == 1.0  # discs of the glow colour itself (saturated ones aside)
    assert np.all(dim.rgba[:, 0] == base.rgba[:, 0])  # red kept
    assert np.all(dim.rgba[opaque, 1] < base.rgba[opaque, 1] + 1e-9)
    assert np.any(dim.rgba[:, 1:3] < 0.8 * base.rgba[:, 1:3])
    twin.reset()
    twin.place_tip(above(twin, "rump_steak", 5.0))
    again = twin.light_spot().layout
    assert again is not None
    np.testing.assert_allclose(again.rgba, base.rgba)


def test_the_two_cameras_never_render_at_once(twin: MujocoTwin, monkeypatch: pytest.MonkeyPatch) -> None:
    """Both workers render in threads of their own, but one ``mjr_render`` at a time in the
    process (robot_io died of SIGSEGV with the two cameras inside it at once; docs/twin.md)."""
    import threading

    import mujoco

    active, most = [0], [0]
    guard = threading.Lock()
    real = mujoco.Renderer.render

    def counting_render(self, *args, **kwargs):
        with guard:
            active[0] += 1
            most[0] = max(most[0], active[0])
        try:
            threading.Event().wait(0.002)  # widen the window in which an overlap would show
            return real(self, *args, **kwargs)
        finally:
            with guard:
                active[0] -= 1

    monkeypatch.setattr(mujoco.Renderer, "render", counting_render)
    for _ in range(20):
        futures = [twin.cameras["scene"].submit(), twin.cameras["wrist"].submit()]
        for f in futures:
            f.result(timeout=30)
    assert most[0] == 1
