"""The on-disk data-set format: writer/loader round trip and labels."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import ConfigError
from services.perception.dataset import SceneWriter, WristSet, load_scene, load_wrist, mask_centre, save_wrist


def test_mask_centre_is_the_centre_of_mass() -> None:
    m = np.zeros((10, 20), bool)
    m[2:4, 5:9] = True
    (u, v), area = mask_centre(m)
    assert (u, v, area) == (6.5, 2.5, 8.0)
    (u, v), area = mask_centre(np.zeros((4, 4), bool))
    assert np.isnan(u) and area == 0.0


def test_scene_round_trip(tmp_path) -> None:
    w = SceneWriter(tmp_path, "train")
    rng = np.random.default_rng(0)
    masks = []
    for k in range(3):
        rgb = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
        m = rng.random((48, 64)) > 0.7
        masks.append(m)
        w.add(rgb, tip_px=(10.0 + k, 20.0), tip_box_px=(5.0, 0.0, 15.0, 20.0), tip_visible=k != 1, mask=m,
              sample=f"s{k}")
    assert w.close((48, 64)) == 3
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
