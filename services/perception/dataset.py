"""On-disk data sets of perception (written by ``drs dataset generate``, read by training and
evaluation). Everything lives under one root directory (default ``data/perception``)::

    meta.json                      seed, counts, samples per split, generator settings
    scene/<split>/000000.png ...   640×480 RGB scene frames
    scene/<split>/labels.npz       tip_px (N,2), tip_box_px (N,4: u1 v1 u2 v2), tip_visible (N,),
                                   light_px (N,2: centre of mass of the mask), light_area_px (N,),
                                   masks (bit-packed (N,H,W) bool), sample (N,) str,
                                   light_label ("whole": the whole illuminated area, the part
                                   the probe hides included; absent in older sets = "visible")
    wrist/<split>.npz              images (N,h,w) uint8, height_mm (N,), sample (N,) str,
                                   optional spectra (N,L) float32 and wavelength_nm (L,)

Splits: ``train``, ``val`` (random part of the training samples) and ``test`` (held-out samples).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from common.errors import ConfigError

SPLITS = ("train", "val", "test")
LIGHT_LABELS = ("whole", "visible")
"""What a light mask covers: the whole illuminated area (the part the probe hides from the
camera included) or only its visible part (data sets before 2026-12-18)."""


def mask_centre(mask: np.ndarray) -> tuple[tuple[float, float], float]:
    """Centre of mass (u, v) and area (px) of a boolean mask; (nan, nan) if empty."""
    vs, us = np.nonzero(mask)
    if us.size == 0:
        return (float("nan"), float("nan")), 0.0
    return (float(us.mean()), float(vs.mean())), float(us.size)


@dataclass
class SceneSet:
    """Scene frames of one split with their labels (images loaded lazily or all at once)."""

    root: Path
    tip_px: np.ndarray
    tip_box_px: np.ndarray
    tip_visible: np.ndarray
    light_px: np.ndarray
    light_area_px: np.ndarray
    masks: np.ndarray
    sample: np.ndarray
    files: list[Path] = field(default_factory=list)
    light_label: str = "whole"
    """What the light masks cover (:data:`LIGHT_LABELS`)."""

    def __len__(self) -> int:
        return len(self.files)

    def image(self, i: int) -> np.ndarray:
        """Frame ``i`` as (H, W, 3) uint8 RGB."""
        bgr = cv2.imread(str(self.files[i]), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ConfigError(f"cannot read {self.files[i]}")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def select(self, samples: list[str] | None) -> np.ndarray:
        """Indices of the frames of ``samples`` (all if None)."""
        if not samples:
            return np.arange(len(self))
        return np.flatnonzero(np.isin(self.sample, samples))


class SceneWriter:
    """Appends scene frames and labels to ``root/scene/<split>``; :meth:`close` writes labels.npz."""

    def __init__(self, root: str | Path, split: str, light_label: str = "whole") -> None:
        if light_label not in LIGHT_LABELS:
            raise ConfigError(f"light_label must be one of {LIGHT_LABELS}, not {light_label!r}")
        self.light_label = light_label
        self.dir = Path(root) / "scene" / split
        self.dir.mkdir(parents=True, exist_ok=True)
        self.rows: dict[str, list[Any]] = {
            k: [] for k in ("tip_px", "tip_box_px", "tip_visible", "light_px", "light_area_px", "sample")
        }
        self.masks: list[np.ndarray] = []

    def add(
        self,
        rgb: np.ndarray,
        *,
        tip_px: Any,
        tip_box_px: Any,
        tip_visible: bool,
        mask: np.ndarray,
        sample: str,
    ) -> None:
        """Store one frame (RGB uint8) with its tip point/box and light mask."""
        i = len(self.masks)
        cv2.imwrite(str(self.dir / f"{i:06d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        centre, area = mask_centre(mask)
        for k, v in (
            ("tip_px", tip_px),
            ("tip_box_px", tip_box_px),
            ("tip_visible", tip_visible),
            ("light_px", centre),
            ("light_area_px", area),
            ("sample", sample),
        ):
            self.rows[k].append(v)
        self.masks.append(np.packbits(mask.astype(bool), axis=-1))

    def close(self, shape_hw: tuple[int, int]) -> int:
        """Write labels.npz; returns the number of frames."""
        n = len(self.masks)
        # Any: mypy checks the values of a ** mapping against every keyword of savez_compressed,
        # its allow_pickle: bool included.
        arrays: dict[str, Any] = {
            k: np.asarray(v, dtype=np.float32 if k not in ("sample", "tip_visible") else None)
            for k, v in self.rows.items()
        }
        np.savez_compressed(
            self.dir / "labels.npz",
            masks=np.stack(self.masks) if n else np.zeros((0, shape_hw[0], (shape_hw[1] + 7) // 8), np.uint8),
            shape_hw=np.asarray(shape_hw),
            light_label=np.asarray(self.light_label),
            **arrays,
        )
        return n


def load_scene(root: str | Path, split: str) -> SceneSet:
    """Read ``root/scene/<split>`` (labels and file list; images on demand)."""
    d = Path(root) / "scene" / split
    path = d / "labels.npz"
    if not path.exists():
        raise ConfigError(f"{path} does not exist (run `drs dataset generate`)")
    z = np.load(path)
    h, w = (int(v) for v in z["shape_hw"])
    masks = np.unpackbits(z["masks"], axis=-1, count=w).astype(bool) if len(z["masks"]) else np.zeros((0, h, w), bool)
    files = sorted(d.glob("*.png"))
    if len(files) != len(masks):
        raise ConfigError(f"{d}: {len(files)} images but {len(masks)} labels")
    return SceneSet(
        d,
        z["tip_px"],
        z["tip_box_px"],
        z["tip_visible"].astype(bool),
        z["light_px"],
        z["light_area_px"],
        masks,
        z["sample"].astype(str),
        files,
        str(z["light_label"]) if "light_label" in z.files else "visible",
    )


@dataclass
class WristSet:
    """Wrist frames of one split with contact heights (and spectra for the spectral baseline)."""

    images: np.ndarray
    height_mm: np.ndarray
    sample: np.ndarray
    spectra: np.ndarray | None = None
    wavelength_nm: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.height_mm)

    def select(self, samples: list[str] | None) -> np.ndarray:
        """Indices of the frames of ``samples`` (all if None)."""
        if not samples:
            return np.arange(len(self))
        return np.flatnonzero(np.isin(self.sample, samples))


def save_wrist(root: str | Path, split: str, ws: WristSet) -> Path:
    """Write ``root/wrist/<split>.npz``."""
    path = Path(root) / "wrist" / f"{split}.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    extra: dict[str, Any] = {}  # Any: see SceneWriter.close (savez_compressed's allow_pickle: bool)
    if ws.spectra is not None and ws.wavelength_nm is not None:
        extra = {
            "spectra": ws.spectra.astype(np.float32),
            "wavelength_nm": ws.wavelength_nm.astype(np.float32),
        }
    np.savez_compressed(
        path,
        images=ws.images.astype(np.uint8),
        height_mm=ws.height_mm.astype(np.float32),
        sample=np.asarray(ws.sample),
        **extra,
    )
    return path


def load_wrist(root: str | Path, split: str) -> WristSet:
    """Read ``root/wrist/<split>.npz``."""
    path = Path(root) / "wrist" / f"{split}.npz"
    if not path.exists():
        raise ConfigError(f"{path} does not exist (run `drs dataset generate`)")
    z = np.load(path)
    spectra = z["spectra"] if "spectra" in z.files else None
    wl = z["wavelength_nm"] if "wavelength_nm" in z.files else None
    return WristSet(z["images"], z["height_mm"].astype(np.float64), z["sample"].astype(str), spectra, wl)


def concat_scene(sets: Sequence[SceneSet]) -> SceneSet:
    """One scene set of the frames of ``sets`` in order (labels concatenated, images still read
    from their own directories)."""
    if not sets:
        raise ConfigError("no scene sets to concatenate")
    shapes = {s.masks.shape[1:] for s in sets if len(s.masks)}
    if len(shapes) > 1:
        raise ConfigError(f"scene sets of different frame sizes {sorted(shapes)}")
    labels = {s.light_label for s in sets}
    if len(labels) > 1:
        raise ConfigError(f"scene sets with different light labels {sorted(labels)} "
                          f"({[str(s.root) for s in sets]}): regenerate the older ones")

    def cat(name: str) -> np.ndarray:
        return np.concatenate([getattr(s, name) for s in sets])

    return SceneSet(
        sets[0].root,
        tip_px=cat("tip_px"),
        tip_box_px=cat("tip_box_px"),
        tip_visible=cat("tip_visible"),
        light_px=cat("light_px"),
        light_area_px=cat("light_area_px"),
        masks=cat("masks"),
        sample=cat("sample"),
        files=[f for s in sets for f in s.files],
        light_label=sets[0].light_label,
    )


def concat_wrist(sets: Sequence[WristSet]) -> WristSet:
    """One wrist set of the frames of ``sets`` in order; spectra kept only if every set has them
    on the same wavelengths."""
    if not sets:
        raise ConfigError("no wrist sets to concatenate")
    wl = sets[0].wavelength_nm
    same_wl = all(s.spectra is not None and s.wavelength_nm is not None and wl is not None
                  and np.array_equal(s.wavelength_nm, wl) for s in sets)
    return WristSet(
        np.concatenate([s.images for s in sets]),
        np.concatenate([s.height_mm for s in sets]),
        np.concatenate([s.sample for s in sets]),
        np.concatenate([s.spectra for s in sets if s.spectra is not None]) if same_wl else None,
        wl if same_wl else None,
    )


def write_meta(root: str | Path, meta: dict[str, Any]) -> None:
    """Write ``root/meta.json``."""
    Path(root).mkdir(parents=True, exist_ok=True)
    (Path(root) / "meta.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")


def read_meta(root: str | Path) -> dict[str, Any]:
    """Read ``root/meta.json`` ({} if absent)."""
    p = Path(root) / "meta.json"
    return json.loads(p.read_text()) if p.exists() else {}
