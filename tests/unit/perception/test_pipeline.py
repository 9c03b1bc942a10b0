"""The pipeline's geometry: coarse → fine tip, light crop placement, coordinates back in the
full frame, the light hint, the height scale; with stand-in networks of known output (plain
numpy callables, as every runtime's networks are to the pipeline)."""

from __future__ import annotations

import numpy as np
import pytest

from services.perception.config import HeightSpec, LightSpec, TipSpec
from services.perception.pipeline import Networks, Pipeline


def _logit(p: float) -> float:
    return float(np.log(p / (1.0 - p)))


def head_for(x: float, y: float, stride: int, h: int, w: int) -> np.ndarray:
    out = np.full((1, 7, h // stride, w // stride), -10.0, np.float32)
    cx, cy = int(x / stride), int(y / stride)
    out[0, 0, cy, cx] = 10.0
    out[0, 1, cy, cx] = _logit((x / stride - cx + 0.5) / 2)
    out[0, 2, cy, cx] = _logit((y / stride - cy + 0.5) / 2)
    out[0, 3:7, cy, cx] = 0.0
    return out


class FixedTip:
    """A 'detector' that always sees the tip at (x, y) of its input (None: sees nothing)."""

    def __init__(self, xy: tuple[float, float] | None, stride: int = 4) -> None:
        self.xy, self.stride = xy, stride
        self.inputs: list[tuple[int, int]] = []

    def __call__(self, img: np.ndarray) -> np.ndarray:
        assert img.dtype == np.float32 and img.ndim == 4
        h, w = img.shape[-2:]
        self.inputs.append((h, w))
        if self.xy is None:
            return np.full((1, 7, h // self.stride, w // self.stride), -10.0, np.float32)
        return head_for(*self.xy, self.stride, h, w)


class FixedDisc:
    """A 'segmenter' that sees a disc of radius 6 at (x, y) of its input crop."""

    def __init__(self, xy: tuple[float, float]) -> None:
        self.xy = xy

    def __call__(self, img: np.ndarray) -> np.ndarray:
        h, w = img.shape[-2:]
        yy, xx = np.mgrid[:h, :w]
        inside = (xx - self.xy[0]) ** 2 + (yy - self.xy[1]) ** 2 <= 36
        return np.where(inside, 10.0, -10.0)[None, None].astype(np.float32)


class Constant:
    def __init__(self, y: float) -> None:
        self.y = y

    def __call__(self, img: np.ndarray) -> np.ndarray:
        return np.full((img.shape[0],), self.y, np.float32)


def make(coarse_xy, fine_xy=(30.25, 20.5), disc_xy=(40.0, 70.0), refine=True) -> tuple[Pipeline, Networks]:
    tip_spec = TipSpec(input_hw=[120, 160], refine=refine, fine_crop_px=64)
    light_spec = LightSpec(crop_hw=[128, 96], crop_offset_px=[0.0, 40.0])
    nets = Networks(FixedTip(coarse_xy), tip_spec, FixedDisc(disc_xy), light_spec, Constant(0.25),
                    HeightSpec(scale_mm=10.0, offset_mm=-1.0), FixedTip(fine_xy) if refine else None)
    return Pipeline(nets), nets


def frame() -> np.ndarray:
    return np.zeros((480, 640, 3), np.uint8)


def test_coarse_point_is_scaled_to_the_full_frame_without_refinement() -> None:
    pipe, nets = make((50.5, 30.25), refine=False)
    res = pipe.scene(frame())
    assert res.tip_px == pytest.approx((202.0, 121.0), abs=1e-3)
    assert nets.tip.inputs == [(120, 160)]  # the detector saw the downscaled frame


def test_fine_stage_sets_the_point_in_its_full_resolution_crop() -> None:
    pipe, nets = make((50.0, 30.0), fine_xy=(33.25, 34.5))
    res = pipe.scene(frame())
    # coarse point (200, 120) → 64 px crop from (168, 88); fine point (33.25, 34.5) in it
    assert res.tip_px == pytest.approx((201.25, 122.5), abs=1e-3)
    assert nets.tip_fine.inputs == [(64, 64)]


def test_a_large_fine_correction_is_refined_once_more_around_the_new_point() -> None:
    pipe, nets = make((50.0, 30.0), fine_xy=(50.0, 32.0))
    res = pipe.scene(frame())
    # first pass: (168 + 50, 88 + 32) = (218, 120), 18 px away; second crop from (186, 88)
    assert res.tip_px == pytest.approx((236.0, 120.0), abs=1e-3)
    assert len(nets.tip_fine.inputs) == 2


def test_a_tip_hint_runs_the_fine_stage_alone_around_it() -> None:
    pipe, nets = make((50.0, 30.0), fine_xy=(33.25, 34.5))
    res = pipe.scene(frame(), hint_tip_px=(300.0, 200.0))
    # hint (300, 200) → 64 px crop from (268, 168); fine point (33.25, 34.5) in it
    assert res.tip_px == pytest.approx((301.25, 202.5), abs=1e-3)
    assert nets.tip.inputs == [] and nets.tip_fine.inputs == [(64, 64)]
    assert res.tip_conf > 0.5 and res.tip_box_px is not None


def test_a_hint_where_the_fine_stage_sees_no_tip_falls_back_to_the_full_detection() -> None:
    pipe, nets = make((50.0, 30.0), fine_xy=(33.25, 34.5))
    nets.tip_fine.xy = None  # nothing in the hinted square (nor, then, in the coarse one)
    res = pipe.scene(frame(), hint_tip_px=(300.0, 200.0))
    assert nets.tip.inputs == [(120, 160)]  # the coarse stage searched the frame
    assert res.tip_px == pytest.approx((200.0, 120.0), abs=1e-3)  # its point, unrefined
    assert len(nets.tip_fine.inputs) == 2  # once at the hint, once at the coarse point


def test_without_a_fine_stage_a_hint_changes_nothing() -> None:
    pipe, nets = make((50.5, 30.25), refine=False)
    assert pipe.scene(frame(), hint_tip_px=(300.0, 200.0)).tip_px == pytest.approx((202.0, 121.0), abs=1e-3)
    assert nets.tip.inputs == [(120, 160)]


def test_light_crop_sits_below_the_tip_and_the_centre_comes_back_in_frame_pixels() -> None:
    pipe, _ = make((50.0, 30.0), refine=False)
    res = pipe.scene(frame())
    # tip (200, 120) + offset (0, 40) = crop centre (200, 160): 96×128 crop from (152, 96)
    assert res.crop_xy == (152, 96)
    assert res.light_px == pytest.approx((192.0, 166.0), abs=1e-6)
    full = res.full_mask(480, 640)
    assert full[166, 192] and full.sum() == res.light_area_px


def test_light_hint_moves_the_crop_and_no_tip_no_hint_means_no_light() -> None:
    pipe, _ = make((50.0, 30.0), refine=False)
    res = pipe.scene(frame(), hint_light_px=(400.0, 300.0))
    assert res.crop_xy == (352, 236)
    blind, _ = make(None)
    res = blind.scene(frame())
    assert res.tip_px is None and res.light_px is None and res.tip_conf < 0.5
    res = blind.scene(frame(), hint_light_px=(400.0, 300.0))
    assert res.tip_px is None and res.light_px == pytest.approx((392.0, 306.0))


def test_height_uses_the_spec_scale_and_offset() -> None:
    pipe, _ = make((50.0, 30.0))
    assert pipe.wrist(np.zeros((120, 160), np.uint8)) == pytest.approx(0.25 * 10.0 - 1.0)
