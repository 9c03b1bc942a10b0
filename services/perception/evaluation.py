"""Metrics of the perception networks on held-out data (``drs perception eval``).

Scene frames go through the same :class:`~.pipeline.Pipeline` as the service (coarse + fine
tip, light crop, post-processing), one frame at a time, with no filter and no hint:

- ``tip_err_px_*``: distance from the detected tip to the labelled tip (frames with a visible
  tip; a miss counts as ``miss`` and is left out of the error statistics);
- ``light_dice`` / ``light_jaccard``: mean over frames of the post-processed mask pasted into the
  full frame against the labelled mask;
- ``light_centre_err_px_*``: distance between the centre of mass of the detected light area and
  that of the labelled mask.

Wrist frames: ``height_mae_mm`` within ±5 mm of contact and ``height_mae_mm_full`` over the
whole range (−10…+40 mm); ``height_mae_mm_spectral`` (and ``_full``) for the 1-D ResNet on the
spectra recorded with the same frames.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from . import checkpoint
from .config import PerceptionConfig
from .dataset import SceneSet, load_scene, load_wrist, read_meta
from .pipeline import Pipeline
from .spectral import SpectralBaseline
from .training import dice_jaccard, height_metrics

log = logging.getLogger(__name__)


def _stats(prefix: str, err: np.ndarray) -> dict[str, float]:
    if err.size == 0:
        return {f"{prefix}_median": float("nan"), f"{prefix}_p90": float("nan"), f"{prefix}_mean": float("nan")}
    return {
        f"{prefix}_median": float(np.median(err)),
        f"{prefix}_p90": float(np.percentile(err, 90)),
        f"{prefix}_mean": float(np.mean(err)),
    }


@dataclass
class FrameErrors:
    """One scene frame through the pipeline against its labels: signed errors (detected − label,
    u and v px; None when nothing is labelled or nothing was detected), misses, mask overlap."""

    tip_delta_px: np.ndarray | None
    light_delta_px: np.ndarray | None
    tip_missed: bool
    light_missed: bool
    dice: float
    jaccard: float


def frame_errors(pipe: Pipeline, scene: SceneSet, i: int) -> FrameErrors:
    """Run frame ``i`` of ``scene`` through ``pipe`` (no filter, no hint) and compare it with its labels."""
    rgb = scene.image(i)
    res = pipe.scene(rgb)
    tip = light = None
    tip_missed = light_missed = False
    if scene.tip_visible[i]:
        tip_missed = res.tip_px is None
        tip = None if tip_missed else np.asarray(res.tip_px) - scene.tip_px[i]
    if scene.light_area_px[i] > 0:
        light_missed = res.light_px is None
        light = None if light_missed else np.asarray(res.light_px) - scene.light_px[i]
    d, j = dice_jaccard(res.full_mask(*rgb.shape[:2]), scene.masks[i])
    return FrameErrors(tip, light, tip_missed, light_missed, d, j)


def evaluate_scene(
    pipe: Pipeline, data_dir: str | Path, split: str, samples: list[str] | None, limit: int = 0
) -> dict[str, Any]:
    """Tip and light metrics over the scene frames of ``split`` (and ``samples``)."""
    scene = load_scene(data_dir, split)
    idx = scene.select(samples)
    if limit:
        idx = idx[:limit]
    frames = [frame_errors(pipe, scene, int(i)) for i in tqdm(idx, desc=f"eval scene {split}", leave=False)]
    tip_err = [float(np.hypot(*f.tip_delta_px)) for f in frames if f.tip_delta_px is not None]
    light_err = [float(np.hypot(*f.light_delta_px)) for f in frames if f.light_delta_px is not None]
    return {
        "scene_frames": int(len(idx)),
        "tip_misses": sum(f.tip_missed for f in frames),
        "light_misses": sum(f.light_missed for f in frames),
        **_stats("tip_err_px", np.asarray(tip_err)),
        **_stats("light_centre_err_px", np.asarray(light_err)),
        "light_dice": float(np.mean([f.dice for f in frames])) if frames else float("nan"),
        "light_jaccard": float(np.mean([f.jaccard for f in frames])) if frames else float("nan"),
    }


def evaluate_wrist(
    pipe: Pipeline,
    models_dir: str | Path,
    data_dir: str | Path,
    split: str,
    samples: list[str] | None,
    cfg: PerceptionConfig | None = None,
) -> dict[str, Any]:
    """Height metrics of the image regressor and of the spectral baseline (if trained; in
    ``cfg``'s runtime, default ONNX Runtime)."""
    ws = load_wrist(data_dir, split)
    idx = ws.select(samples)
    pred = np.asarray([pipe.wrist(ws.images[i]) for i in tqdm(idx, desc=f"eval wrist {split}", leave=False)])
    m = height_metrics(pred, ws.height_mm[idx])
    out: dict[str, Any] = {
        "wrist_frames": int(len(idx)),
        "height_mae_mm": m["mae_mm_near"],
        "height_mae_mm_full": m["mae_mm"],
        "height_err_mm_p90_near": _near_p90(pred, ws.height_mm[idx]),
        "height_mae_mm_by_band": _by_band(pred, ws.height_mm[idx]),
    }
    spath = checkpoint.path_for(models_dir, "spectral")
    if ws.spectra is not None and ws.wavelength_nm is not None and spath.exists():
        base = SpectralBaseline.load(models_dir, cfg)
        sp = base.predict_mm(ws.wavelength_nm, ws.spectra[idx])
        ms = height_metrics(sp, ws.height_mm[idx])
        out.update({"height_mae_mm_spectral": ms["mae_mm_near"], "height_mae_mm_spectral_full": ms["mae_mm"]})
    else:
        log.warning("spectral baseline not evaluated (no spectra in the data set or no %s)", spath)
    return out


HEIGHT_BANDS_MM = ((-10.0, -5.0), (-5.0, 0.0), (0.0, 5.0), (5.0, 20.0), (20.0, 40.0))
"""Bands of true contact height (mm) for :func:`_by_band`: pressed in, near contact, above."""


def _by_band(pred: np.ndarray, truth: np.ndarray) -> dict[str, float | None]:
    """Height MAE (mm) per band of true height (``[lo, hi)``), None for an empty band: shows
    where the wrist images carry the height (pressed in as well as above the surface)."""
    err = np.abs(np.asarray(pred, float) - np.asarray(truth, float))
    out: dict[str, float | None] = {}
    for lo, hi in HEIGHT_BANDS_MM:
        sel = (truth >= lo) & (truth < hi)
        out[f"{lo:g}..{hi:g}"] = float(err[sel].mean()) if sel.any() else None
    return out


def _near_p90(pred: np.ndarray, truth: np.ndarray, band_mm: float = 5.0) -> float:
    near = np.abs(truth) <= band_mm
    return float(np.percentile(np.abs(pred - truth)[near], 90)) if near.any() else float("nan")


def evaluate(
    pipe: Pipeline,
    *,
    models_dir: str | Path,
    data_dir: str | Path,
    split: str = "test",
    samples: list[str] | None = None,
    limit: int = 0,
    cfg: PerceptionConfig | None = None,
) -> dict[str, Any]:
    """All metrics on ``split`` of ``data_dir`` (default: the held-out test samples); ``cfg``:
    the runtime of the spectral baseline (``pipe`` carries the others')."""
    meta = read_meta(data_dir)
    result: dict[str, Any] = {"split": split, "samples": samples or meta.get("samples", {}).get(split, "all")}
    result.update(evaluate_scene(pipe, data_dir, split, samples, limit))
    result.update(evaluate_wrist(pipe, models_dir, data_dir, split, samples, cfg))
    return result


TARGETS = {
    "light_dice": (">=", 0.95),
    "light_jaccard": (">=", 0.90),
    "light_centre_err_px_median": ("<=", 1.5),
    "tip_err_px_median": ("<=", 1.5),
    "tip_err_px_p90": ("<=", 3.0),
    "height_mae_mm": ("<=", 0.06),
}
"""The acceptance targets of the perception issue (metric → (comparison, bound))."""


def check_targets(metrics: dict[str, Any]) -> dict[str, bool]:
    """Which targets of :data:`TARGETS` the metrics meet."""
    out = {}
    for k, (op, bound) in TARGETS.items():
        v = metrics.get(k)
        ok = v is not None and np.isfinite(v) and (v >= bound if op == ">=" else v <= bound)
        out[k] = bool(ok)
    return out
