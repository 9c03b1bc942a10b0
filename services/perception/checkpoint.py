"""Build, save and load the perception networks.

A checkpoint is a ``torch.save`` of a plain dict ``{"kind", "spec", "state_dict", "meta"}``
(loaded with ``weights_only=True``: no pickled code). ``spec`` is the dataclass spec of
:mod:`.config` as a mapping, so a checkpoint rebuilds its own network whatever the defaults.
Files in ``models_dir``: ``tip.pt`` (coarse), ``tip_fine.pt``, ``light.pt``, ``height.pt``,
``spectral.pt``. ``height.pt`` may hold a deep ensemble (``spec.members`` > 1, :func:`ensemble`).
"""

from __future__ import annotations

import dataclasses
import logging
import pickle
from pathlib import Path
from typing import Any

import torch
from torch import nn

from common.config import from_dict
from common.errors import ConfigError

from .config import HeightSpec, LightSpec, SpectralSpec, TipSpec
from .nets import MeanEnsemble, TipDetector, UNetResNet34, resnet1d_spectral, resnet50_height

log = logging.getLogger(__name__)

SPEC_TYPES: dict[str, type] = {
    "tip": TipSpec,
    "tip_fine": TipSpec,
    "light": LightSpec,
    "height": HeightSpec,
    "spectral": SpectralSpec,
}


def build(kind: str, spec: Any) -> nn.Module:
    """A freshly initialised network of ``kind`` for ``spec``."""
    if kind in ("tip", "tip_fine"):
        return TipDetector(width_mult=spec.width_mult, depth_mult=spec.depth_mult, head_stride=spec.head_stride)
    if kind == "light":
        return UNetResNet34(width_mult=spec.width_mult, input_norm=spec.input_norm)
    if kind == "height":
        if spec.members > 1:
            return MeanEnsemble([resnet50_height(spec.width_mult) for _ in range(spec.members)])
        return resnet50_height(spec.width_mult)
    if kind == "spectral":
        return resnet1d_spectral(spec.width_mult)
    raise ConfigError(f"unknown network kind {kind!r} (one of {sorted(SPEC_TYPES)})")


def path_for(models_dir: str | Path, kind: str) -> Path:
    """Where the checkpoint of ``kind`` lives in ``models_dir``."""
    return Path(models_dir) / f"{kind}.pt"


def save(
    path: str | Path, kind: str, spec: Any, model: nn.Module, meta: dict[str, Any] | None = None, *, half: bool = True
) -> None:
    """Write a checkpoint on CPU; ``half`` stores floating-point tensors as float16 (half the
    size; :func:`load` casts them back into the float32 network)."""
    state = {
        k: (v.detach().cpu().half() if half and v.is_floating_point() else v.detach().cpu())
        for k, v in model.state_dict().items()
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    torch.save({"kind": kind, "spec": dataclasses.asdict(spec), "state_dict": state, "meta": meta or {}}, path)


def load(path: str | Path, device: str = "cpu") -> tuple[nn.Module, Any, dict[str, Any]]:
    """Load a checkpoint: (network in eval mode on ``device``, its spec, its meta)."""
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"model checkpoint {p} does not exist (train it with `drs train`)")
    try:
        ckpt = torch.load(p, map_location=device, weights_only=True)
    except (RuntimeError, OSError, ValueError, pickle.UnpicklingError) as exc:
        raise ConfigError(f"{p}: not a readable checkpoint: {exc}") from exc
    kind = ckpt.get("kind")
    if kind not in SPEC_TYPES:
        raise ConfigError(f"{p}: unknown network kind {kind!r}")
    spec: TipSpec | LightSpec | HeightSpec | SpectralSpec = from_dict(SPEC_TYPES[kind], ckpt["spec"])
    model = build(kind, spec)
    try:
        model.load_state_dict(ckpt["state_dict"])
    except RuntimeError as exc:
        raise ConfigError(f"{p}: weights do not fit the {kind} network of its spec: {exc}") from exc
    model.to(device).eval()
    return model, spec, dict(ckpt.get("meta", {}))


def ensemble(paths: list[str | Path], out: str | Path) -> tuple[nn.Module, HeightSpec]:
    """Write to ``out`` one height checkpoint whose network is the mean of the single height
    networks in ``paths`` (:class:`~.nets.MeanEnsemble`; same spec apart from ``members``). Its
    meta lists each member's source file and meta (training command, history). Returns the
    ensemble and its spec."""
    if len(paths) < 2:
        raise ConfigError(f"an ensemble needs two or more member checkpoints, got {len(paths)}")
    nets, specs, metas = zip(*(load(p) for p in paths), strict=True)
    for p, spec in zip(paths, specs, strict=True):
        if not isinstance(spec, HeightSpec):
            raise ConfigError(f"{p} is not a height checkpoint")
        if spec.members != 1:
            raise ConfigError(f"{p} is already an ensemble ({spec.members} members): give its single members")
        if spec != specs[0]:
            raise ConfigError(f"{p}: spec {spec} differs from {paths[0]}'s {specs[0]}: members must share one spec")
    spec = dataclasses.replace(specs[0], members=len(paths))
    model = MeanEnsemble([n.cpu() for n in nets])
    meta = {"members": [{"source": str(p), "meta": m} for p, m in zip(paths, metas, strict=True)]}
    save(out, "height", spec, model, meta)
    log.info("%s: ensemble of %d height networks", out, len(paths))
    return model.eval(), spec
