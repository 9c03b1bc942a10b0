"""Light post-processing (threshold, opening, largest component, centre of mass) and crops."""

from __future__ import annotations

import cv2
import numpy as np

from services.perception.pipeline import SceneResult, crop_origin, largest_blob, take_crop


def test_largest_blob_ignores_specks_and_smaller_blobs() -> None:
    prob = np.zeros((96, 96), np.float32)
    cv2.circle(prob, (40, 50), 12, 1.0, -1)
    cv2.circle(prob, (80, 10), 5, 0.9, -1)  # a smaller blob
    prob[5, 5] = prob[90, 90] = 1.0  # single-pixel specks
    centre, area, mask = largest_blob(prob, 0.5, 3, 12.0)
    assert centre is not None
    assert abs(centre[0] - 40) < 0.05 and abs(centre[1] - 50) < 0.05
    assert mask[50, 40] and not mask[10, 80] and not mask[5, 5]
    assert abs(area - np.pi * 12**2) < 0.1 * area


def test_blob_below_min_area_is_no_detection() -> None:
    prob = np.zeros((32, 32), np.float32)
    prob[10:13, 10:13] = 1.0
    centre, area, _ = largest_blob(prob, 0.5, 1, 12.0)
    assert centre is None and area == 9.0


def test_empty_map_is_no_detection() -> None:
    centre, area, mask = largest_blob(np.zeros((16, 16), np.float32), 0.5, 3, 1.0)
    assert centre is None and area == 0.0 and not mask.any()


def test_crop_origin_centres_and_stays_inside_the_frame() -> None:
    assert crop_origin((320.0, 240.0), (96, 96), (480, 640)) == (272, 192)
    assert crop_origin((5.0, 470.0), (96, 96), (480, 640)) == (0, 384)
    assert crop_origin((700.0, -20.0), (96, 96), (480, 640)) == (544, 0)


def test_take_crop_pads_where_the_frame_ends() -> None:
    img = np.arange(20 * 30, dtype=np.uint8).reshape(20, 30)
    crop = take_crop(img, (25, 15), (10, 10))
    assert crop.shape == (10, 10)
    assert crop[0, 0] == img[15, 25] and crop[9, 9] == 0


def test_full_mask_pastes_the_crop_at_its_origin() -> None:
    m = np.zeros((8, 8), bool)
    m[2:4, 3:5] = True
    res = SceneResult(0.9, (1.0, 1.0), None, (4.0, 3.0), 4.0, m, (10, 20))
    full = res.full_mask(48, 64)
    assert full.sum() == 4 and full[22, 13] and full[23, 14]
