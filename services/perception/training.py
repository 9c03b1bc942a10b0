"""Training of the perception networks from the twin's data sets (``drs train ...``).

One loop (:func:`fit`: Adam, cosine learning rate over the planned steps or the time budget,
whichever ends first, best validation checkpoint kept, tqdm progress) serves five tasks:

- ``tip``: coarse tip detector on whole frames resized to the spec's input (YOLO-style loss);
- ``tip_fine``: the same detector on full-resolution squares around the tip (jittered by the
  coarse stage's error), which sets the sub-pixel point;
- ``light``: UNet/ResNet-34 on full-resolution crops around the tip (BCE, as the seed);
- ``height``: ResNet-50 on wrist frames (Huber loss);
- ``spectral``: the 1-D ResNet baseline on spectra (Huber loss).

Augmentation: photometric (gain, colour balance, offset, noise) for all images; shifts and
horizontal flips for the scene tasks. Seeds fix everything (numpy and torch).
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from common.errors import ConfigError

from . import checkpoint
from .config import PROFILES, HeightSpec, LightSpec, SpectralSpec, TipSpec
from .dataset import SceneSet, WristSet, concat_scene, concat_wrist, load_scene, load_wrist
from .nets.tip import decode, detector_loss
from .pipeline import largest_blob, wrist_input
from .spectral import resample

log = logging.getLogger(__name__)

TASKS = ("tip", "tip_fine", "light", "height", "spectral")


@dataclass
class TrainConfig:
    """Settings of one training run (``drs train <task> --help`` lists them)."""

    data_dir: str = "data/perception"
    extra_data_dirs: tuple[str, ...] = ()
    """More data sets whose ``train`` splits are added to ``data_dir``'s (validation stays on
    ``data_dir``'s ``val``): e.g. frames generated with another seed or ``--albedo-range``."""
    out_dir: str = "models/perception"
    epochs: int = 40
    batch_size: int = 32
    lr: float = 2e-3
    weight_decay: float = 1e-4
    seed: int = 0
    device: str = "cpu"
    num_threads: int = 2
    max_minutes: float = 10.0
    profile: str = "slim"
    width_mult: float | None = None
    limit: int = 0
    tip_jitter_px: float = 16.0
    light_jitter_px: float = 8.0
    steps_per_epoch: int = 0
    command: str = ""
    overrides: dict[str, Any] = field(default_factory=dict)
    init_from: str = ""
    """Start from this checkpoint's weights (and spec) instead of a fresh network."""
    photometric: float = 1.0
    """Strength of the appearance augmentation of scene crops (see :func:`photometric`)."""
    hue_deg: float = 0.0
    """Scene tasks: colour augmentation, hue rotated by up to ± this (degrees) and saturation
    scaled by up to ±``hue_deg``/90 (see :func:`colour_jitter`); 0 = off."""
    dice_weight: float = 0.0
    """Light task: weight of the soft Dice loss added to the seed's BCE (0 = BCE alone); see
    :func:`soft_dice_loss`."""


# ---------------------------------------------------------------------------------- the loop


def fit(
    model: nn.Module,
    loss_fn: Callable[[nn.Module, Any], torch.Tensor],
    batches: Callable[[np.random.Generator], Iterator[Any]],
    validate: Callable[[nn.Module], tuple[float, dict]],
    cfg: TrainConfig,
    desc: str,
    steps_per_epoch: int,
) -> dict[str, Any]:
    """Train ``model`` (Adam, cosine schedule on progress = max(step / planned steps, elapsed /
    time budget)); keep the weights of the lowest validation score. Returns the history."""
    rng = np.random.default_rng(cfg.seed)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    total = max(1, cfg.epochs * steps_per_epoch)
    budget_s = cfg.max_minutes * 60.0
    t0 = time.monotonic()
    best, best_state, history, step = math.inf, copy.deepcopy(model.state_dict()), [], 0
    progress = 0.0
    for epoch in range(cfg.epochs):
        model.train()
        losses = []
        bar = tqdm(batches(rng), total=steps_per_epoch, desc=f"{desc} {epoch + 1}/{cfg.epochs}", leave=False)
        for batch in bar:
            progress = max(step / total, (time.monotonic() - t0) / budget_s)
            if progress >= 1.0:
                break
            for g in opt.param_groups:
                g["lr"] = cfg.lr * 0.5 * (1.0 + math.cos(math.pi * progress))
            loss = loss_fn(model, batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            step += 1
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}")
        if not losses:
            break
        model.eval()
        score, metrics = validate(model)
        entry = {
            "epoch": epoch + 1,
            "loss": float(np.mean(losses)),
            "val_score": score,
            **metrics,
            "elapsed_s": round(time.monotonic() - t0, 1),
        }
        history.append(entry)
        if score < best:
            best, best_state = score, copy.deepcopy(model.state_dict())
        tqdm.write(
            f"{desc} epoch {epoch + 1}: loss {entry['loss']:.4f} val {score:.4f} "
            + " ".join(f"{k} {v:.4g}" for k, v in metrics.items())
        )
        if progress >= 1.0:
            break
    model.load_state_dict(best_state)
    model.eval()
    return {
        "best_val_score": best,
        "epochs_run": len(history),
        "steps": step,
        "train_s": round(time.monotonic() - t0, 1),
        "history": history,
    }


def _model(task: str, spec: Any, cfg: TrainConfig) -> nn.Module:
    """A fresh network for ``spec``, or the weights of ``cfg.init_from`` (same kind) to go on training."""
    model = checkpoint.build(task, spec)
    if cfg.init_from:
        loaded, _, _ = checkpoint.load(cfg.init_from)
        model.load_state_dict(loaded.state_dict())
        log.info("%s: starting from %s", task, cfg.init_from)
    return model.to(cfg.device)


# ---------------------------------------------------------------------------------- augmentation


def photometric(x: torch.Tensor, rng: np.random.Generator, strength: float = 1.0) -> torch.Tensor:
    """Random appearance changes on a float batch (N, C, H, W) in [0, 1], scaled by ``strength``
    (1: gain ±20 %, channel balance ±8 %, gamma ±10 %, offset ±0.04, noise σ ≤ 0.02; 2 covers a
    sample twice as dark as any seen in training)."""
    n, c = x.shape[:2]

    def u(lo: float, hi: float, shape: tuple[int, ...]) -> torch.Tensor:
        return torch.from_numpy(rng.uniform(lo, hi, shape).astype(np.float32)).to(x)

    gain = u(max(0.2, 1 - 0.2 * strength), 1 + 0.2 * strength, (n, 1, 1, 1))
    bal = u(1 - 0.08 * strength, 1 + 0.08 * strength, (n, c, 1, 1))
    gamma = u(1 - 0.1 * strength, 1 + 0.1 * strength, (n, 1, 1, 1))
    off = u(-0.04 * strength, 0.04 * strength, (n, 1, 1, 1))
    sigma = u(0, 0.02 * strength, (n, 1, 1, 1))
    noise = torch.from_numpy(rng.standard_normal(x.shape).astype(np.float32)).to(x)
    y = x.clamp(1e-6, 1.0) ** gamma
    return (y * gain * bal + off + sigma * noise).clamp_(0.0, 1.0)


def colour_jitter(x: torch.Tensor, rng: np.random.Generator, hue_deg: float) -> torch.Tensor:
    """Rotate the colours of an RGB batch (N, 3, H, W) in [0, 1] about the grey axis by a random
    angle in ±``hue_deg`` and scale their saturation (distance from grey) by a random factor in
    1 ± ``hue_deg``/90, per image. Grey stays grey and the mean level is kept, so the shapes the
    networks need (the probe, the spot's rim) are unchanged while the tissue's and the halo's
    tint move: a held-out tissue tints the halo differently (pink on lamb liver, cream on the
    training samples) and the tip detector had learnt the training tints."""
    n, c = x.shape[:2]
    if hue_deg <= 0 or c != 3:
        return x
    ang = np.deg2rad(rng.uniform(-hue_deg, hue_deg, n))
    sat = rng.uniform(max(0.0, 1 - hue_deg / 90), 1 + hue_deg / 90, n)
    k = np.full(3, 1 / np.sqrt(3))
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    grey = np.full((3, 3), 1 / 3)
    mats = []
    for a, sv in zip(ang, sat, strict=True):
        rot = np.eye(3) + np.sin(a) * kx + (1 - np.cos(a)) * kx @ kx  # Rodrigues about (1,1,1)
        mats.append(grey + sv * (rot - grey))  # rotation keeps the grey part; saturation scales the rest
    m = torch.from_numpy(np.stack(mats).astype(np.float32)).to(x)
    return torch.einsum("nij,njhw->nihw", m, x).clamp_(0.0, 1.0)


def augment(imgs: np.ndarray, rng: np.random.Generator, cfg: TrainConfig) -> torch.Tensor:
    """A training batch of scene crops (uint8, N×H×W×3) as float on ``cfg.device``, with the
    colour (:func:`colour_jitter`) and appearance (:func:`photometric`) augmentation."""
    x = colour_jitter(to_batch(imgs, cfg.device), rng, cfg.hue_deg)
    return photometric(x, rng, cfg.photometric)


def to_batch(imgs: np.ndarray, device: str) -> torch.Tensor:
    """uint8 (N, H, W[, C]) → float (N, C, H, W) in [0, 1]."""
    arr = imgs[..., None] if imgs.ndim == 3 else imgs
    return torch.from_numpy(np.ascontiguousarray(arr)).permute(0, 3, 1, 2).float().div_(255.0).to(device)


def _epoch_index(rng: np.random.Generator, n: int, batch: int, steps: int) -> Iterator[np.ndarray]:
    """``steps`` batches of random indices (reshuffled each pass over the data)."""
    order = rng.permutation(n)
    pos = 0
    for _ in range(steps):
        if pos + batch > n:
            order, pos = rng.permutation(n), 0
        yield order[pos : pos + min(batch, n)]
        pos += batch


def _steps(cfg: TrainConfig, n: int) -> int:
    return cfg.steps_per_epoch or max(1, math.ceil(n / cfg.batch_size))


# ---------------------------------------------------------------------------------- scene ROIs


def _load_images(scene: SceneSet, idx: np.ndarray, desc: str) -> list[np.ndarray]:
    return [scene.image(int(i)) for i in tqdm(idx, desc=f"loading {desc}", leave=False)]


@dataclass
class Rois:
    """Regions of interest cut from full frames: images (N, H, W, 3), masks (N, H, W), and in
    ROI pixels the tip point (N, 2), its box (N, 4) and the light centre (N, 2)."""

    images: np.ndarray
    masks: np.ndarray
    points: np.ndarray
    boxes: np.ndarray
    light: np.ndarray


def cut_rois(
    images: list[np.ndarray],
    scene: SceneSet,
    idx: np.ndarray,
    size_hw: tuple[int, int],
    offset: tuple[float, float] = (0.0, 0.0),
) -> Rois:
    """``size_hw`` ROIs centred at the tip + ``offset`` (u, v) (zero-padded at the frame edges)."""
    out_i, out_m, pts, boxes, light = [], [], [], [], []
    h, w = size_hw
    for img, i in zip(images, idx, strict=True):
        tip = scene.tip_px[i]
        x0, y0 = int(round(tip[0] + offset[0] - w / 2)), int(round(tip[1] + offset[1] - h / 2))
        out_i.append(_crop_any(img, x0, y0, size_hw))
        out_m.append(_crop_any(scene.masks[i], x0, y0, size_hw))
        pts.append(tip - (x0, y0))
        boxes.append(scene.tip_box_px[i] - (x0, y0, x0, y0))
        light.append(scene.light_px[i] - (x0, y0))
    return Rois(np.stack(out_i), np.stack(out_m), *(np.asarray(a, np.float32) for a in (pts, boxes, light)))


def _crop_any(img: np.ndarray, x0: int, y0: int, size_hw: tuple[int, int]) -> np.ndarray:
    hh, ww = size_hw
    out = np.zeros((hh, ww) + img.shape[2:], img.dtype)
    h, w = img.shape[:2]
    sx0, sy0, sx1, sy1 = max(0, x0), max(0, y0), min(w, x0 + ww), min(h, y0 + hh)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = img[sy0:sy1, sx0:sx1]
    return out


def sub_crops(
    rois: Rois, sel: np.ndarray, crop: tuple[int, int], centres: np.ndarray, flip: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Crops of size ``crop`` (h, w) centred at ``centres`` (N, 2, ROI pixels; kept inside the
    ROI), flipped left-right where ``flip``; returns images, masks, points, boxes in crop pixels."""
    rh, rw = rois.images.shape[1:3]
    h, w = crop
    imgs, masks, pts, boxes = [], [], [], []
    for k, i in enumerate(sel):
        x0 = min(max(0, int(round(centres[k, 0] - w / 2))), rw - w)
        y0 = min(max(0, int(round(centres[k, 1] - h / 2))), rh - h)
        im = rois.images[i, y0 : y0 + h, x0 : x0 + w]
        m = rois.masks[i, y0 : y0 + h, x0 : x0 + w]
        p = rois.points[i] - (x0, y0)
        b = rois.boxes[i] - (x0, y0, x0, y0)
        if flip[k]:
            im, m = im[:, ::-1], m[:, ::-1]
            p = np.array([w - p[0], p[1]])
            b = np.array([w - b[2], b[1], w - b[0], b[3]])
        imgs.append(im)
        masks.append(m)
        pts.append(p)
        boxes.append(b)
    return np.stack(imgs), np.stack(masks), np.asarray(pts, np.float32), np.asarray(boxes, np.float32)


def _around(anchor: np.ndarray, jitter_px: float, rng: np.random.Generator) -> np.ndarray:
    """``anchor`` (N, 2) moved by uniform jitter in ±``jitter_px``."""
    return anchor + rng.uniform(-jitter_px, jitter_px, anchor.shape)


def _median_err(pred: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    e = np.linalg.norm(pred - truth, axis=1)
    return float(np.median(e)), float(np.percentile(e, 90))


def _tip_points(model: nn.Module, x: torch.Tensor, stride: int, batch: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Decoded points (N, 2) and confidences (N,) of a detector on a batch, in input pixels."""
    pts, conf = [], []
    with torch.inference_mode():
        for i in range(0, len(x), batch):
            for d in decode(model(x[i : i + batch]), stride):
                pts.append(d.point)
                conf.append(d.conf)
    return np.asarray(pts), np.asarray(conf)


# ---------------------------------------------------------------------------------- tasks


def _split_dirs(cfg: TrainConfig, split: str) -> tuple[str, ...]:
    """The data sets ``split`` is read from: ``data_dir``, and the extra ones for ``train``."""
    return (cfg.data_dir, *cfg.extra_data_dirs) if split == "train" else (cfg.data_dir,)


def _load_scene(cfg: TrainConfig, split: str) -> SceneSet:
    """``split``'s scene frames (see :func:`_split_dirs`)."""
    return concat_scene([load_scene(d, split) for d in _split_dirs(cfg, split)])


def _load_wrist(cfg: TrainConfig, split: str) -> WristSet:
    """``split``'s wrist frames (see :func:`_split_dirs`)."""
    return concat_wrist([load_wrist(d, split) for d in _split_dirs(cfg, split)])


def _scene_split(cfg: TrainConfig, split: str) -> tuple[SceneSet, np.ndarray]:
    scene = _load_scene(cfg, split)
    idx = np.flatnonzero(scene.tip_visible)
    if cfg.limit and split == "train":
        idx = idx[: cfg.limit]
    if idx.size == 0:
        raise ConfigError(f"{cfg.data_dir}: no {split} scene frames with a visible tip")
    return scene, idx


def train_tip(cfg: TrainConfig, spec: TipSpec) -> tuple[nn.Module, dict[str, Any]]:
    """Coarse detector on whole frames resized to ``spec.input_hw``."""
    h, w = spec.input_hw

    def prepare(split: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        scene, idx = _scene_split(cfg, split)
        imgs = _load_images(scene, idx, split)
        ih, iw = imgs[0].shape[:2]
        sx, sy = w / iw, h / ih
        small = np.stack([cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) for im in imgs])
        pts = scene.tip_px[idx] * (sx, sy)
        boxes = scene.tip_box_px[idx] * (sx, sy, sx, sy)
        return small, pts.astype(np.float32), boxes.astype(np.float32)

    xs, ps, bs = prepare("train")
    xv, pv, _ = prepare("val")
    full_scale = 640.0 / w
    model = _model("tip", spec, cfg)
    steps = _steps(cfg, len(xs))
    max_shift = 0.06 * w

    def batches(rng: np.random.Generator) -> Iterator[tuple]:
        for sel in _epoch_index(rng, len(xs), cfg.batch_size, steps):
            imgs, pts, boxes = xs[sel].copy(), ps[sel].copy(), bs[sel].copy()
            for k in range(len(sel)):
                dx, dy = (int(v) for v in rng.integers(-int(max_shift), int(max_shift) + 1, 2))
                imgs[k] = _shift(imgs[k], dx, dy)
                pts[k] += (dx, dy)
                boxes[k] += (dx, dy, dx, dy)
                if rng.random() < 0.5:
                    imgs[k] = imgs[k][:, ::-1]
                    pts[k, 0] = w - pts[k, 0]
                    boxes[k] = (w - boxes[k, 2], boxes[k, 1], w - boxes[k, 0], boxes[k, 3])
            present = ((pts[:, 0] >= 0) & (pts[:, 0] < w) & (pts[:, 1] >= 0) & (pts[:, 1] < h)).astype(np.float32)
            yield (
                augment(imgs, rng, cfg),
                torch.from_numpy(pts),
                torch.from_numpy(boxes),
                torch.from_numpy(present),
            )

    def loss_fn(m: nn.Module, b: tuple) -> torch.Tensor:
        return detector_loss(m(b[0]), b[1], b[2], b[3], spec.head_stride)[0]

    xv_t = to_batch(xv, cfg.device)

    def validate(m: nn.Module) -> tuple[float, dict]:
        pred, conf = _tip_points(m, xv_t, spec.head_stride)
        med, p90 = _median_err(pred * full_scale, pv * full_scale)
        return med, {"err_px_median": med, "err_px_p90": p90, "conf_min": float(conf.min())}

    return model, fit(model, loss_fn, batches, validate, cfg, "tip", steps)


def _shift(img: np.ndarray, dx: int, dy: int) -> np.ndarray:
    """Translate an image by (dx, dy) pixels, filling with edge pixels."""
    m = np.array([[1, 0, dx], [0, 1, dy]], np.float32)
    return cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), borderMode=cv2.BORDER_REPLICATE)


def train_tip_fine(cfg: TrainConfig, spec: TipSpec) -> tuple[nn.Module, dict[str, Any]]:
    """Fine detector on full-resolution ``spec.fine_crop_px`` squares around the jittered tip
    (the coarse stage's error is a few pixels; ``tip_jitter_px`` covers it with a margin)."""
    size = spec.fine_crop_px
    jit = cfg.tip_jitter_px
    roi = int(size + 2 * math.ceil(jit) + 2)

    def prepare(split: str) -> Rois:
        scene, idx = _scene_split(cfg, split)
        return cut_rois(_load_images(scene, idx, split), scene, idx, (roi, roi))

    tr, va = prepare("train"), prepare("val")
    vcent = _around(va.points, jit, np.random.default_rng(cfg.seed + 1))
    xv, _, pv, _ = sub_crops(va, np.arange(len(va.images)), (size, size), vcent, np.zeros(len(vcent), bool))
    xv_t = to_batch(xv, cfg.device)
    model = _model("tip_fine", spec, cfg)
    steps = _steps(cfg, len(tr.images))

    def batches(rng: np.random.Generator) -> Iterator[tuple]:
        for sel in _epoch_index(rng, len(tr.images), cfg.batch_size, steps):
            cent = _around(tr.points[sel], jit, rng)
            imgs, _, pts, boxes = sub_crops(tr, sel, (size, size), cent, rng.random(len(sel)) < 0.5)
            boxes = np.clip(boxes, 0, size)
            present = np.ones(len(sel), np.float32)
            yield (
                augment(imgs, rng, cfg),
                torch.from_numpy(pts),
                torch.from_numpy(boxes),
                torch.from_numpy(present),
            )

    def loss_fn(m: nn.Module, b: tuple) -> torch.Tensor:
        return detector_loss(m(b[0]), b[1], b[2], b[3], spec.head_stride)[0]

    def validate(m: nn.Module) -> tuple[float, dict]:
        pred, _ = _tip_points(m, xv_t, spec.head_stride)
        med, p90 = _median_err(pred, pv)
        return med + 0.25 * p90, {"err_px_median": med, "err_px_p90": p90}

    return model, fit(model, loss_fn, batches, validate, cfg, "tip_fine", steps)


def light_offset(scene: SceneSet, idx: np.ndarray, quantile: float = 1.0) -> tuple[float, float]:
    """Offset (u, v) from the tip to the middle of the region the light areas cover (between
    the ``quantile`` and 100 − ``quantile`` percentiles of the mask extents): where to centre
    the light crop when only the tip is known."""
    lo, hi = [], []
    for i in idx:
        vs, us = np.nonzero(scene.masks[i])
        if us.size:
            lo.append((us.min() - scene.tip_px[i, 0], vs.min() - scene.tip_px[i, 1]))
            hi.append((us.max() - scene.tip_px[i, 0], vs.max() - scene.tip_px[i, 1]))
    if not lo:
        return 0.0, 0.0
    a = np.percentile(np.asarray(lo), quantile, axis=0)
    b = np.percentile(np.asarray(hi), 100 - quantile, axis=0)
    return float(np.round((a[0] + b[0]) / 2)), float(np.round((a[1] + b[1]) / 2))


def dice_jaccard(pred: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Dice and Jaccard of two boolean masks (1, 1 when both are empty)."""
    inter = float(np.logical_and(pred, truth).sum())
    total = float(pred.sum() + truth.sum())
    union = total - inter
    if total == 0:
        return 1.0, 1.0
    return 2 * inter / total, inter / union


def train_light(cfg: TrainConfig, spec: LightSpec) -> tuple[nn.Module, dict[str, Any]]:
    """UNet on full-resolution ``spec.crop_hw`` crops (BCE loss). Half the crops are placed as
    the pipeline does with only the tip known (tip + ``crop_offset_px``, jittered by the tip's
    error), half centred on the light (as when the light track gives the crop centre)."""
    h, w = spec.crop_hw
    jit = cfg.light_jitter_px
    scene_tr, idx_tr = _scene_split(cfg, "train")
    spec.crop_offset_px = list(light_offset(scene_tr, idx_tr))
    log.info("light crop offset from the tip: %s px", spec.crop_offset_px)
    off = (spec.crop_offset_px[0], spec.crop_offset_px[1])
    roi = (int(2 * h), int(2 * w))
    tr = cut_rois(_load_images(scene_tr, idx_tr, "train"), scene_tr, idx_tr, roi, off)
    scene_va, idx_va = _scene_split(cfg, "val")
    va = cut_rois(_load_images(scene_va, idx_va, "val"), scene_va, idx_va, roi, off)
    anchor = np.array([roi[1] / 2, roi[0] / 2], np.float32)

    def centres(rois: Rois, sel: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        tip_anchored = np.broadcast_to(anchor, (len(sel), 2))
        light = np.where(np.isfinite(rois.light[sel]), rois.light[sel], tip_anchored)
        pick = (rng.random(len(sel)) < 0.5)[:, None]
        return _around(np.where(pick, tip_anchored, light), jit, rng)

    vsel = np.arange(len(va.images))
    xv, mv, _, _ = sub_crops(
        va, vsel, (h, w), centres(va, vsel, np.random.default_rng(cfg.seed + 1)), np.zeros(len(vsel), bool)
    )
    xv_t = to_batch(xv, cfg.device)
    model = _model("light", spec, cfg)
    steps = _steps(cfg, len(tr.images))

    def batches(rng: np.random.Generator) -> Iterator[tuple]:
        for sel in _epoch_index(rng, len(tr.images), cfg.batch_size, steps):
            imgs, masks, _, _ = sub_crops(tr, sel, (h, w), centres(tr, sel, rng), rng.random(len(sel)) < 0.5)
            yield (
                augment(imgs, rng, cfg),
                torch.from_numpy(masks.astype(np.float32)),
            )

    def loss_fn(m: nn.Module, b: tuple) -> torch.Tensor:
        logits, target = m(b[0])[:, 0], b[1].to(cfg.device)
        loss = F.binary_cross_entropy_with_logits(logits, target)
        if cfg.dice_weight > 0:
            loss = loss + cfg.dice_weight * soft_dice_loss(logits, target)
        return loss

    def validate(m: nn.Module) -> tuple[float, dict]:
        dices, jacs = [], []
        with torch.inference_mode():
            prob = torch.cat([torch.sigmoid(m(xv_t[i : i + 64])) for i in range(0, len(xv_t), 64)])[:, 0]
        for p, t in zip(prob.cpu().numpy(), mv, strict=True):
            _, _, blob = largest_blob(p, 0.5, 3, 0.0)
            d, j = dice_jaccard(blob, t)
            dices.append(d)
            jacs.append(j)
        return 1.0 - float(np.mean(dices)), {"dice": float(np.mean(dices)), "jaccard": float(np.mean(jacs))}

    return model, fit(model, loss_fn, batches, validate, cfg, "light", steps)


def soft_dice_loss(logits: torch.Tensor, target: torch.Tensor, eps: float = 1.0) -> torch.Tensor:
    """Mean over the batch of ``1 - soft Dice`` between ``sigmoid(logits)`` and the target masks
    (N, H, W). Per crop, so a small spot weighs as much as a large one: with BCE alone a
    one-pixel rim of a 200 px spot is a negligible share of the crop's pixels, yet costs ~0.1
    of its Dice (the held-out spots were under-segmented by about that rim). ``eps`` keeps an
    empty crop (no light) finite: its loss falls to 0 as the prediction empties."""
    p = torch.sigmoid(logits).flatten(1)
    t = target.flatten(1)
    inter = (p * t).sum(1)
    return (1.0 - (2.0 * inter + eps) / (p.sum(1) + t.sum(1) + eps)).mean()


def _wrist_inputs(ws: WristSet, idx: np.ndarray, spec: HeightSpec) -> np.ndarray:
    return np.stack([wrist_input(ws.images[i], spec) for i in idx])


def height_metrics(pred_mm: np.ndarray, truth_mm: np.ndarray, band_mm: float = 5.0) -> dict[str, float]:
    """MAE over all frames and over the frames within ``band_mm`` of the contact plane."""
    err = np.abs(pred_mm - truth_mm)
    near = np.abs(truth_mm) <= band_mm
    return {"mae_mm": float(err.mean()), "mae_mm_near": float(err[near].mean()) if near.any() else float("nan")}


def _regress(
    cfg: TrainConfig,
    model: nn.Module,
    x_tr: torch.Tensor,
    y_tr: np.ndarray,
    x_va: torch.Tensor,
    y_va_mm: np.ndarray,
    scale: float,
    offset: float,
    desc: str,
    image: bool,
) -> dict[str, Any]:
    """Shared Huber-loss regression loop (height and spectral)."""
    t_tr = torch.from_numpy(((y_tr - offset) / scale).astype(np.float32))
    weights = torch.from_numpy(np.where(np.abs(y_tr) <= 5.0, 3.0, 1.0).astype(np.float32))
    steps = _steps(cfg, len(x_tr))

    def batches(rng: np.random.Generator) -> Iterator[tuple]:
        for sel in _epoch_index(rng, len(x_tr), cfg.batch_size, steps):
            x = x_tr[sel]
            if image:  # sensor noise only: brightness carries height information, keep it
                sigma = torch.from_numpy(rng.uniform(0, 1.0 / 255, (len(sel), 1, 1, 1)).astype(np.float32))
                x = (x + sigma.to(x) * torch.randn_like(x)).clamp_(0.0, 1.0)
            yield x, t_tr[sel].to(cfg.device), weights[sel].to(cfg.device)

    def loss_fn(m: nn.Module, b: tuple) -> torch.Tensor:
        loss = F.huber_loss(m(b[0]), b[1], reduction="none", delta=0.1)
        return (loss * b[2]).sum() / b[2].sum()

    def validate(m: nn.Module) -> tuple[float, dict]:
        with torch.inference_mode():
            y = torch.cat([m(x_va[i : i + 256]) for i in range(0, len(x_va), 256)]).cpu().numpy()
        metrics = height_metrics(y * scale + offset, y_va_mm)
        return metrics["mae_mm_near"] + 0.1 * metrics["mae_mm"], metrics

    return fit(model, loss_fn, batches, validate, cfg, desc, steps)


def train_height(cfg: TrainConfig, spec: HeightSpec) -> tuple[nn.Module, dict[str, Any]]:
    """ResNet-50 on wrist frames resized to ``spec.input_hw`` (Huber loss, near-contact frames weighted ×3)."""
    tr, va = _load_wrist(cfg, "train"), _load_wrist(cfg, "val")
    idx = np.arange(len(tr)) if not cfg.limit else np.arange(min(cfg.limit, len(tr)))
    x_tr = to_batch(_wrist_inputs(tr, idx, spec), cfg.device)
    x_va = to_batch(_wrist_inputs(va, np.arange(len(va)), spec), cfg.device)
    model = _model("height", spec, cfg)
    hist = _regress(
        cfg, model, x_tr, tr.height_mm[idx], x_va, va.height_mm, spec.scale_mm, spec.offset_mm, "height", True
    )
    return model, hist


def train_spectral(cfg: TrainConfig, spec: SpectralSpec) -> tuple[nn.Module, dict[str, Any]]:
    """1-D ResNet on standardised, resampled spectra (Huber loss)."""
    tr, va = _load_wrist(cfg, "train"), _load_wrist(cfg, "val")
    if tr.spectra is None or va.spectra is None or tr.wavelength_nm is None or va.wavelength_nm is None:
        raise ConfigError(f"{cfg.data_dir}: the wrist data set has no spectra (regenerate it with spectra)")
    s_tr = resample(tr.wavelength_nm, tr.spectra, spec)
    mean, std = s_tr.mean(axis=0), s_tr.std(axis=0) + 1e-6
    x_tr = torch.from_numpy((s_tr - mean) / std).unsqueeze(1).to(cfg.device)
    x_va = torch.from_numpy((resample(va.wavelength_nm, va.spectra, spec) - mean) / std).unsqueeze(1).to(cfg.device)
    model = _model("spectral", spec, cfg)
    hist = _regress(
        cfg, model, x_tr, tr.height_mm, x_va, va.height_mm, spec.scale_mm, spec.offset_mm, "spectral", False
    )
    hist["norm"] = {"mean": mean.tolist(), "std": std.tolist()}
    return model, hist


TRAINERS: dict[str, Callable[[TrainConfig, Any], tuple[nn.Module, dict[str, Any]]]] = {
    "tip": train_tip,
    "tip_fine": train_tip_fine,
    "light": train_light,
    "height": train_height,
    "spectral": train_spectral,
}


def default_spec(task: str, cfg: TrainConfig) -> Any:
    """The spec of ``task`` for ``cfg.profile`` with ``cfg.width_mult`` and ``cfg.overrides`` applied."""
    if cfg.profile not in PROFILES:
        raise ConfigError(f"unknown profile {cfg.profile!r} (one of {sorted(PROFILES)})")
    specs = PROFILES[cfg.profile]()
    spec = copy.deepcopy(getattr(specs, "tip" if task == "tip_fine" else task))
    if cfg.width_mult is not None:
        spec.width_mult = cfg.width_mult
    for k, v in cfg.overrides.items():
        if not hasattr(spec, k):
            raise ConfigError(f"{task} spec has no field {k!r}")
        setattr(spec, k, v)
    return spec


def train(task: str, cfg: TrainConfig) -> dict[str, Any]:
    """Train ``task``, write ``<out_dir>/<task>.pt`` and return its training report."""
    if task not in TRAINERS:
        raise ConfigError(f"unknown training task {task!r} (one of {TASKS})")
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(max(1, cfg.num_threads))
    spec = default_spec(task, cfg)
    if cfg.init_from:
        _, spec, _ = checkpoint.load(cfg.init_from)
        if not isinstance(spec, checkpoint.SPEC_TYPES[task]):
            raise ConfigError(f"{cfg.init_from} is not a {task} checkpoint")
    model, report = TRAINERS[task](cfg, spec)
    norm = report.pop("norm", None)
    meta = {
        "command": cfg.command,
        "seed": cfg.seed,
        "data_dir": cfg.data_dir,
        "extra_data_dirs": list(cfg.extra_data_dirs),
        "profile": cfg.profile,
        "best_val_score": report["best_val_score"],
        "final": report["history"][-1] if report["history"] else {},
    }
    if norm is not None:
        meta["norm"] = norm
    path = checkpoint.path_for(cfg.out_dir, task)
    checkpoint.save(path, task, spec, model, meta)
    report.update(
        {
            "task": task,
            "command": cfg.command,
            "init_from": cfg.init_from,
            "path": str(path),
            "spec": vars(spec),
            "params": sum(p.numel() for p in model.parameters()),
            "size_bytes": Path(path).stat().st_size,
        }
    )
    return report
