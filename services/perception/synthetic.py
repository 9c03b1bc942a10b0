"""Synthetic look-alike frames (discs and rectangles) for unit tests and for exercising the
training loop without the digital twin. They have the same shapes and label types as the
twin's data sets: a grey probe entering from the top ending at the tip, a bright elliptical
light spot near the tip, and a wrist view whose bright ring grows with the contact height."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .dataset import SceneWriter, WristSet, save_wrist, write_meta


def scene_frame(rng: np.random.Generator, hw: tuple[int, int] = (480, 640)) -> dict:
    """One synthetic scene: ``rgb``, ``tip_px``, ``tip_box_px``, ``mask`` (light area)."""
    h, w = hw
    base = rng.uniform(60, 140, 3)
    noise = cv2.GaussianBlur(rng.normal(0, 12, (h, w)).astype(np.float32), (0, 0), 4)[..., None]
    img = np.clip(base[None, None, :] + noise, 0, 255).astype(np.float32)
    tip = np.array([rng.uniform(0.2 * w, 0.8 * w), rng.uniform(0.35 * h, 0.75 * h)])
    light_c = tip + rng.normal(0, 2.0, 2) + np.array([0.0, rng.uniform(0, 10)])
    axes = (int(rng.uniform(12, 22)), int(rng.uniform(8, 16)))
    mask = np.zeros((h, w), np.uint8)
    cv2.ellipse(mask, (int(light_c[0]), int(light_c[1])), axes, 0, 0, 360, 1, -1)
    glow = rng.uniform(200, 250, 3)
    img[mask > 0] = 0.3 * img[mask > 0] + 0.7 * glow
    half = rng.uniform(6, 9)
    x1, x2 = tip[0] - half, tip[0] + half
    probe_colour = rng.uniform(150, 200)
    cv2.rectangle(img, (int(round(x1)), 0), (int(round(x2)), int(round(tip[1]))), (probe_colour,) * 3, -1)
    img = np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)
    box = (round(x1), 0.0, round(x2), tip[1])
    return {
        "rgb": img,
        "tip_px": tuple(tip),
        "tip_box_px": box,
        "mask": mask.astype(bool) & ~_probe_mask(hw, box),
    }


def _probe_mask(hw: tuple[int, int], box: tuple[float, ...]) -> np.ndarray:
    m = np.zeros(hw, bool)
    m[: int(round(box[3])) + 1, int(box[0]) : int(box[2]) + 1] = True
    return m


def wrist_frame(rng: np.random.Generator, height_mm: float, hw: tuple[int, int] = (64, 64)) -> np.ndarray:
    """One synthetic wrist view: a bright disc whose radius grows with ``height_mm``."""
    h, w = hw
    img = np.full(hw, rng.uniform(5, 20), np.float32)
    radius = 6.0 + 0.5 * (height_mm + 10.0)
    yy, xx = np.mgrid[0:h, 0:w]
    r = np.hypot(xx - w / 2 + 0.5, yy - h / 2 + 0.5)
    img += 200.0 / (1.0 + np.exp((r - radius) * 2.0))
    return np.clip(img + rng.normal(0, 2, hw), 0, 255).astype(np.uint8)


def write_synthetic(
    root: str | Path, *, n_scene: int = 24, n_wrist: int = 64, seed: int = 0, hw: tuple[int, int] = (480, 640)
) -> None:
    """A tiny synthetic data set in the on-disk format of :mod:`.dataset` (all splits)."""
    rng = np.random.default_rng(seed)
    samples = {"train": "synthetic_a", "val": "synthetic_a", "test": "synthetic_b"}
    for split, sample in samples.items():
        writer = SceneWriter(root, split)
        for _ in range(n_scene):
            f = scene_frame(rng, hw)
            writer.add(
                f["rgb"],
                tip_px=f["tip_px"],
                tip_box_px=f["tip_box_px"],
                tip_visible=True,
                mask=f["mask"],
                sample=sample,
            )
        writer.close(hw)
        heights = rng.uniform(-10, 40, n_wrist)
        images = np.stack([wrist_frame(rng, float(hh)) for hh in heights])
        wl = np.linspace(468, 720, 64)
        spectra = np.stack([0.3 + 0.01 * hh + 0.05 * np.sin(wl / 30.0) for hh in heights]).astype(np.float32)
        save_wrist(root, split, WristSet(images, heights, np.array([sample] * n_wrist), spectra, wl))
    write_meta(root, {"generator": "synthetic", "seed": seed, "samples": samples})
