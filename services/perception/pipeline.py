"""From pixels to measurements: the networks and their pre/post-processing, without any bus.

Scene frame (640×480 RGB) → tip detector on the frame resized to the coarse input (box,
confidence, point) → fine tip stage on a full-resolution square around it (sub-pixel point) →
light UNet on a full-resolution crop around the tip → threshold, morphological opening,
largest connected component, centre of mass (light centre, area). Wrist frame (grey) →
ResNet-50 → contact height in mm. All pixel results are ``(u, v)`` in the full scene image.

:class:`Pipeline` implements :class:`Estimator`, the interface the service runs; tests give the
service a fake :class:`Estimator` instead. The pipeline is plain numpy: each network is a
:data:`Net`, a callable from a float32 (N, C, H, W) array to the network's raw output array,
given by the inference runtime the configuration selects (:mod:`.runtime`: ONNX Runtime by
default, OpenVINO, or the torch modules themselves), so this module never imports torch.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from common.errors import ConfigError

from .config import HeightSpec, LightSpec, PerceptionConfig, TipSpec
from .surface import SurfacePlane

log = logging.getLogger(__name__)

Net = Callable[[np.ndarray], np.ndarray]
"""One network as the pipeline runs it: float32 (N, C, H, W) input → its raw output array."""


@dataclass
class SceneResult:
    """What one scene frame shows. ``tip_px``/``light_px`` are None when not detected.

    ``light_mask`` is the post-processed mask (bool, crop-sized) whose top-left corner is at
    ``crop_xy`` in the frame; ``tip_box_px`` is (u1, v1, u2, v2).
    """

    tip_conf: float
    tip_px: tuple[float, float] | None
    tip_box_px: tuple[float, float, float, float] | None
    light_px: tuple[float, float] | None
    light_area_px: float
    light_mask: np.ndarray | None = None
    crop_xy: tuple[int, int] = (0, 0)

    def full_mask(self, height: int, width: int) -> np.ndarray:
        """The light mask pasted into a full frame of ``height``×``width`` (bool)."""
        out = np.zeros((height, width), bool)
        if self.light_mask is not None:
            x0, y0 = self.crop_xy
            h, w = self.light_mask.shape
            out[y0 : y0 + h, x0 : x0 + w] = self.light_mask[: height - y0, : width - x0]
        return out


class Estimator(Protocol):
    """What the service needs from the networks (pixels in, measurements out)."""

    def scene(self, rgb: np.ndarray, hint_light_px: tuple[float, float] | None = None,
              hint_tip_px: tuple[float, float] | None = None) -> SceneResult:
        """Detect the tip and the light centre in an (H, W, 3) uint8 RGB frame; the hints (frame
        px) are where the tracks expect the light and the tip, or None for a search of the frame."""

    def wrist(self, grey: np.ndarray) -> float:
        """Contact height (mm, 0 = standard contact, negative = pressed in) from a grey frame."""


def to_input(img: np.ndarray) -> np.ndarray:
    """uint8 (H, W) or (H, W, C) image → float32 (1, C, H, W) in [0, 1] (contiguous)."""
    arr = img[..., None] if img.ndim == 2 else img
    out = np.ascontiguousarray(arr.transpose(2, 0, 1)[None], dtype=np.float32)
    out *= np.float32(1.0 / 255.0)
    return out


def sigmoid(x: np.ndarray) -> np.ndarray:
    """Logistic function (float32, no overflow warning for large negative logits)."""
    x = np.asarray(x, np.float32)
    return np.exp(-np.logaddexp(np.float32(0.0), -x)).astype(np.float32)


@dataclass
class TipDetection:
    """Decoded detection in network-input pixels: confidence, tip point (x, y), box (x1, y1, x2, y2)."""

    conf: float
    point: tuple[float, float]
    box: tuple[float, float, float, float]


def decode_tip(out: np.ndarray, stride: int, radius: int = 1) -> TipDetection:
    """The best detection of a tip head output (1, 7, H, W) (:class:`~.nets.TipDetector`): the
    most confident cell, its point refined by the objectness-weighted mean of the points of the
    cells within ``radius`` whose objectness is at least half the best's; the box is the best
    cell's. Point offset ``sigmoid·2 − 0.5`` cells from the cell's corner, box edges ``exp`` of
    the log distances (clamped to ±8) in cells; results in input pixels. The numpy twin of
    :func:`~.nets.tip.decode` (the training side's, torch), tested against it."""
    o = np.asarray(out, np.float32)[0]
    h, w = o.shape[1:]
    k = int(np.argmax(o[0]))  # the sigmoid is monotonic: only the best cell's neighbourhood needs it
    cy, cx = divmod(k, w)
    ys = slice(max(0, cy - radius), min(h, cy + radius + 1))
    xs = slice(max(0, cx - radius), min(w, cx + radius + 1))
    gy, gx = np.mgrid[ys, xs].astype(np.float32)
    off = sigmoid(o[1:3, ys, xs]) * np.float32(2.0) - np.float32(0.5)
    px, py = (gx + off[0]) * stride, (gy + off[1]) * stride
    wts = sigmoid(o[0, ys, xs])
    best = float(sigmoid(o[0, cy, cx]))
    wts = wts * (wts >= 0.5 * best)
    total = max(float(wts.sum()), 1e-9)
    point = (float((px * wts).sum() / total), float((py * wts).sum() / total))
    bx = (cx + float(sigmoid(o[1, cy, cx])) * 2.0 - 0.5) * stride
    by = (cy + float(sigmoid(o[2, cy, cx])) * 2.0 - 0.5) * stride
    dist = np.exp(np.clip(o[3:7, cy, cx], -8.0, 8.0)) * stride
    box = (bx - float(dist[0]), by - float(dist[1]), bx + float(dist[2]), by + float(dist[3]))
    return TipDetection(best, point, box)


def crop_origin(centre_uv: tuple[float, float], size_hw: tuple[int, int], image_hw: tuple[int, int]) -> tuple[int, int]:
    """Top-left (x0, y0) of a ``size_hw`` crop centred at ``centre_uv``, shifted to lie inside
    an image of ``image_hw`` (crops larger than the image start at 0)."""
    h, w = size_hw
    ih, iw = image_hw
    x0 = int(round(centre_uv[0] - w / 2))
    y0 = int(round(centre_uv[1] - h / 2))
    return min(max(0, x0), max(0, iw - w)), min(max(0, y0), max(0, ih - h))


def take_crop(img: np.ndarray, origin: tuple[int, int], size_hw: tuple[int, int]) -> np.ndarray:
    """The ``size_hw`` crop at ``origin`` (zero-padded where it leaves the image)."""
    x0, y0 = origin
    h, w = size_hw
    crop = img[y0 : y0 + h, x0 : x0 + w]
    if crop.shape[0] == h and crop.shape[1] == w:
        return crop
    out = np.zeros((h, w) + img.shape[2:], img.dtype)
    out[: crop.shape[0], : crop.shape[1]] = crop
    return out


def largest_blob(
    prob: np.ndarray, threshold: float, open_px: int, min_area_px: float
) -> tuple[tuple[float, float] | None, float, np.ndarray]:
    """Post-process a probability map: threshold, morphological opening with an elliptical
    ``open_px`` kernel, keep the largest 8-connected component. Returns its centre of mass
    (x, y) in map pixels (None if smaller than ``min_area_px``), its area and its mask."""
    mask: np.ndarray = (prob >= threshold).astype(np.uint8)
    if open_px > 1:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (open_px, open_px))
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)
    n, labels, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        return None, 0.0, np.zeros(prob.shape, bool)
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    area = float(stats[best, cv2.CC_STAT_AREA])
    blob = labels == best
    if area < min_area_px:
        return None, area, blob
    cx, cy = centroids[best]
    return (float(cx), float(cy)), area, blob


@dataclass
class Networks:
    """The loaded networks (:data:`Net` callables of one runtime) with their specs (``tip_fine``
    optional); ``runtime`` names what runs them (for logs and benchmarks)."""

    tip: Net
    tip_spec: TipSpec
    light: Net
    light_spec: LightSpec
    height: Net
    height_spec: HeightSpec
    tip_fine: Net | None = None
    runtime: str = ""


def input_shape(kind: str, spec: TipSpec | LightSpec | HeightSpec) -> tuple[int, ...]:
    """The (1, C, H, W) input the pipeline gives network ``kind`` (fixed by its spec)."""
    if kind == "tip" and isinstance(spec, TipSpec):
        return (1, 3, *spec.input_hw)
    if kind == "tip_fine" and isinstance(spec, TipSpec):
        return (1, 3, spec.fine_crop_px, spec.fine_crop_px)
    if kind == "light" and isinstance(spec, LightSpec):
        return (1, 3, *spec.crop_hw)
    if kind == "height" and isinstance(spec, HeightSpec):
        return (1, 1, *spec.input_hw)
    raise ConfigError(f"no input shape for network kind {kind!r} with a {type(spec).__name__}")


class Pipeline:
    """The :class:`Estimator`: runs the networks of :class:`Networks` on one frame at a time."""

    def __init__(
        self,
        nets: Networks,
        *,
        tip_conf_threshold: float = 0.5,
        light_threshold: float = 0.5,
        light_open_px: int = 3,
        light_min_area_px: float = 12.0,
        surface: SurfacePlane | None = None,
    ) -> None:
        self.nets = nets
        self.surface = surface
        """With a plane, the light centre is the image of the mask's centroid on it (:mod:`.surface`)."""
        self.tip_conf_threshold = tip_conf_threshold
        self.light_threshold = light_threshold
        t = min(max(light_threshold, 1e-7), 1 - 1e-7)
        self._light_logit = float(np.log(t / (1.0 - t)))
        self.light_open_px = light_open_px
        self.light_min_area_px = light_min_area_px

    @classmethod
    def from_config(cls, cfg: PerceptionConfig) -> Pipeline:
        """Load the networks of ``cfg.models_dir`` with the runtime ``cfg.runtime`` selects
        (:func:`.runtime.load_networks`)."""
        from .runtime import load_networks

        return cls.with_networks(load_networks(cfg), cfg)

    @classmethod
    def with_networks(cls, nets: Networks, cfg: PerceptionConfig) -> Pipeline:
        """A pipeline of ``nets`` with ``cfg``'s thresholds and light-centre setting."""
        return cls(
            nets,
            tip_conf_threshold=cfg.tip_conf_threshold,
            light_threshold=cfg.light_threshold,
            light_open_px=cfg.light_open_px,
            light_min_area_px=cfg.light_min_area_px,
            surface=surface_of(cfg),
        )

    def detect_tip(self, rgb: np.ndarray) -> tuple[float, tuple[float, float], tuple[float, float, float, float]]:
        """Coarse + fine tip detection: (confidence, point (u, v), box) in frame pixels."""
        spec = self.nets.tip_spec
        ih, iw = rgb.shape[:2]
        h, w = spec.input_hw
        small = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
        det = decode_tip(self.nets.tip(to_input(small)), spec.head_stride)
        sx, sy = iw / w, ih / h
        point = (det.point[0] * sx, det.point[1] * sy)
        box = (det.box[0] * sx, det.box[1] * sy, det.box[2] * sx, det.box[3] * sy)
        if self.nets.tip_fine is not None and det.conf >= self.tip_conf_threshold:
            point = self._refine_tip(rgb, point, spec)[1]
        return det.conf, point, box

    def track_tip(
        self, rgb: np.ndarray, hint_px: tuple[float, float]
    ) -> tuple[float, tuple[float, float], tuple[float, float, float, float]] | None:
        """The fine stage alone, on the square around ``hint_px`` (where the tip track expects the
        tip): (confidence, point, box) in frame pixels as :meth:`detect_tip` gives them, or None
        when there is no fine stage or it does not find the tip there (the caller then searches
        the whole frame). Skips the coarse stage, a third of a scene frame's CPU time."""
        if self.nets.tip_fine is None:
            return None
        found = self._refine_tip(rgb, hint_px, self.nets.tip_spec)
        return found if found[0] >= self.tip_conf_threshold else None

    def _refine_tip(
        self, rgb: np.ndarray, point: tuple[float, float], spec: TipSpec
    ) -> tuple[float, tuple[float, float], tuple[float, float, float, float]]:
        """Fine stage on a full-resolution square around ``point``; if it moved the point by more
        than an eighth of the square, once more around the new point (the coarse stage's
        outliers then still end up near the crop centre, where the fine stage was trained).
        Returns the fine stage's first confidence, the point and the crop's box; when that
        confidence is below the threshold, the point is ``point`` unchanged."""
        size = (spec.fine_crop_px, spec.fine_crop_px)
        assert self.nets.tip_fine is not None
        first_conf = 0.0
        box = (point[0], point[1], point[0], point[1])
        for k in range(2):
            x0, y0 = crop_origin(point, size, rgb.shape[:2])
            fine = decode_tip(self.nets.tip_fine(to_input(take_crop(rgb, (x0, y0), size))), spec.head_stride)
            if k == 0:
                first_conf = fine.conf
            if fine.conf < self.tip_conf_threshold:
                break
            new = (fine.point[0] + x0, fine.point[1] + y0)
            box = (fine.box[0] + x0, fine.box[1] + y0, fine.box[2] + x0, fine.box[3] + y0)
            moved = float(np.hypot(new[0] - point[0], new[1] - point[1]))
            point = new
            if moved <= spec.fine_crop_px / 8:
                break
        return float(first_conf), point, box

    def segment_light(
        self, rgb: np.ndarray, crop_centre_uv: tuple[float, float]
    ) -> tuple[tuple[float, float] | None, float, np.ndarray, tuple[int, int]]:
        """Light UNet on the crop centred at ``crop_centre_uv``: (light centre (u, v) or None,
        area px, crop mask, crop origin)."""
        size = (self.nets.light_spec.crop_hw[0], self.nets.light_spec.crop_hw[1])
        x0, y0 = crop_origin(crop_centre_uv, size, rgb.shape[:2])
        logits = np.asarray(self.nets.light(to_input(take_crop(rgb, (x0, y0), size))))[0, 0]
        # probability >= threshold is logit >= logit(threshold): no sigmoid over the whole map
        centre, area, mask = largest_blob(logits, self._light_logit, self.light_open_px, self.light_min_area_px)
        if centre is not None:
            centre = (self.surface.centroid_px(mask, (x0, y0)) if self.surface is not None
                      else (centre[0] + x0, centre[1] + y0))
        return centre, area, mask, (x0, y0)

    def light_crop_centre(
        self, tip_px: tuple[float, float] | None, hint_light_px: tuple[float, float] | None
    ) -> tuple[float, float] | None:
        """Where to put the light crop: on the light track's estimate if there is one, else at
        the tip plus the spec's offset; None when neither is known."""
        if hint_light_px is not None:
            return hint_light_px
        if tip_px is None:
            return None
        off = self.nets.light_spec.crop_offset_px
        return tip_px[0] + off[0], tip_px[1] + off[1]

    def scene(self, rgb: np.ndarray, hint_light_px: tuple[float, float] | None = None,
              hint_tip_px: tuple[float, float] | None = None) -> SceneResult:
        """Tip and light centre of one RGB frame. ``hint_light_px``: the light track's current
        estimate, used to centre the light crop; ``hint_tip_px``: where the tip was last
        measured, to run the fine tip stage there alone (:meth:`track_tip`; the full coarse +
        fine detection when it misses or without a hint)."""
        tracked = self.track_tip(rgb, hint_tip_px) if hint_tip_px is not None else None
        conf, point, box = tracked if tracked is not None else self.detect_tip(rgb)
        found = conf >= self.tip_conf_threshold
        result = SceneResult(conf, point if found else None, box if found else None, None, 0.0)
        centre = self.light_crop_centre(result.tip_px, hint_light_px)
        if centre is None:
            return result
        light, area, mask, origin = self.segment_light(rgb, centre)
        result.light_px, result.light_area_px, result.light_mask, result.crop_xy = light, area, mask, origin
        return result

    def wrist(self, grey: np.ndarray) -> float:
        """Contact height in mm from one grey wrist frame."""
        spec = self.nets.height_spec
        y = float(np.asarray(self.nets.height(to_input(wrist_input(grey, spec)))).reshape(-1)[0])
        return y * spec.scale_mm + spec.offset_mm


def surface_of(cfg: PerceptionConfig) -> SurfacePlane | None:
    """The plane of ``cfg.light_centre == "surface"``, else None (``"image"``)."""
    if cfg.light_centre == "image":
        return None
    if cfg.light_centre != "surface":
        raise ConfigError(f"light_centre must be 'image' or 'surface', got {cfg.light_centre!r}")
    return SurfacePlane.load(cfg.scene_camera_path, cfg.surface_z_m)


def wrist_input(grey: np.ndarray, spec: HeightSpec) -> np.ndarray:
    """The height network's input: the spec's crop of a grey (or RGB) wrist frame, resized to
    ``input_hw`` (uint8, H×W)."""
    if grey.ndim == 3:
        grey = cv2.cvtColor(grey, cv2.COLOR_RGB2GRAY)
    if spec.crop_yxhw:
        y0, x0, h, w = spec.crop_yxhw
        grey = take_crop(grey, (x0, y0), (h, w))
    if list(grey.shape[:2]) != list(spec.input_hw):
        grey = cv2.resize(grey, (spec.input_hw[1], spec.input_hw[0]), interpolation=cv2.INTER_AREA)
    return grey
