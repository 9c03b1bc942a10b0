"""The on-disk data-set format: writer/loader round trip and labels."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import ConfigError
from services.perception.dataset import (
    SceneWriter,
    WristSet,
    concat_scene,
    concat_wrist,
    load_scene,
    load_wrist,
    mask_centre,
    save_wrist,
)


def test_mask_centre_is_the_centre_of_mass() -> None:
    m = np.zeros((10, 20), bool)
    m[2:4, 5:9] = True
    (u, v), area = mask_centre(m)
    assert (u, v, area) == (6.5, 2.5, 8.0)
    (u, v), area = mask_centre(np.zeros((4, 4), bool))
    assert np.isnan(u) and area == 0.0


def _write_scene(root, n: int, seed: int = 0, light_label: str = "whole") -> list[np.ndarray]:
    w = SceneWriter(root, "train", light_label=light_label)
    rng = np.random.default_rng(seed)
    masks = []
    for k in range(n):
        rgb = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
        m = rng.random((48, 64)) > 0.7
        masks.append(m)
        w.add(rgb, tip_px=(10.0 + k, 20.0), tip_box_px=(5.0, 0.0, 15.0, 20.0), tip_visible=k != 1, mask=m,
              sample=f"s{k}")
    assert w.close((48, 64)) == n
    return masks


def test_scene_round_trip(tmp_path) -> None:
    masks = _write_scene(tmp_path, 3)
    s = load_scene(tmp_path, "train")
    assert len(s) == 3 and s.image(2).shape == (48, 64, 3)
    assert np.array_equal(s.masks[1], masks[1])
    assert list(s.tip_visible) == [True, False, True]
    assert list(s.select(["s2"])) == [2]
    assert np.allclose(s.light_px[0], mask_centre(masks[0])[0])


def test_wrist_round_trip_with_spectra(tmp_path) -> None:
    ws = WristSet(np.zeros((4, 12, 16), np.uint8), np.array([-1.0, 0.0, 1.0, 2.0]), np.array(["a", "a", "b", "b"]),
                  np.ones((4, 5), np.float32), np.linspace(470, 710, 5))
    save_wrist(tmp_path, "val", ws)
    back = load_wrist(tmp_path, "val")
    assert back.images.shape == (4, 12, 16) and list(back.select(["b"])) == [2, 3]
    assert back.spectra is not None and back.spectra.shape == (4, 5)


def test_missing_split_is_a_clear_error(tmp_path) -> None:
    with pytest.raises(ConfigError, match="drs dataset generate"):
        load_scene(tmp_path, "test")
    with pytest.raises(ConfigError):
        load_wrist(tmp_path, "test")


def test_concatenated_scene_sets_keep_each_frame_with_its_labels(tmp_path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    _write_scene(a, 2, seed=1)
    masks_b = _write_scene(b, 3, seed=2)
    both = concat_scene([load_scene(a, "train"), load_scene(b, "train")])
    assert len(both) == 5 and len(both.masks) == 5 and both.tip_px.shape == (5, 2)
    assert np.array_equal(both.masks[3], masks_b[1])
    assert np.array_equal(both.image(4), load_scene(b, "train").image(2))
    assert list(both.tip_visible) == [True, False, True, False, True]


def test_concatenated_wrist_sets_drop_spectra_unless_all_have_them() -> None:
    def ws(n: int, spectra: bool) -> WristSet:
        return WristSet(np.zeros((n, 4, 4), np.uint8), np.arange(n, dtype=float), np.array(["a"] * n),
                        np.ones((n, 3), np.float32) if spectra else None, np.arange(3.0) if spectra else None)

    both = concat_wrist([ws(2, True), ws(3, True)])
    assert len(both) == 5 and both.spectra is not None and both.spectra.shape == (5, 3)
    assert list(both.height_mm) == [0, 1, 0, 1, 2]
    assert concat_wrist([ws(2, True), ws(3, False)]).spectra is None
    with pytest.raises(ConfigError):
        concat_wrist([])


def test_light_label_kind_round_trips_and_older_sets_read_as_visible(tmp_path) -> None:
    _write_scene(tmp_path / "w", 1)
    _write_scene(tmp_path / "v", 1, light_label="visible")
    assert load_scene(tmp_path / "w", "train").light_label == "whole"
    assert load_scene(tmp_path / "v", "train").light_label == "visible"
    old = tmp_path / "v" / "scene" / "train" / "labels.npz"  # a set written before the field
    z = dict(np.load(old))
    del z["light_label"]
    np.savez_compressed(old, **z)
    assert load_scene(tmp_path / "v", "train").light_label == "visible"
    with pytest.raises(ConfigError, match="light_label"):
        SceneWriter(tmp_path / "x", "train", light_label="amodal")


def test_scene_sets_with_different_light_labels_are_not_mixed(tmp_path) -> None:
    _write_scene(tmp_path / "w", 1)
    _write_scene(tmp_path / "v", 1, light_label="visible")
    with pytest.raises(ConfigError, match="different light labels"):
        concat_scene([load_scene(tmp_path / "w", "train"), load_scene(tmp_path / "v", "train")])
