"""Export the perception checkpoints to ONNX (``drs perception export``; the training side).

Each ``<kind>.pt`` of ``models_dir`` becomes ``<kind>.onnx`` beside it (the network in eval mode,
float32, exported with ``torch.onnx.export(dynamo=True)``, i.e. through ``torch.export``; the
input shape fixed by the spec as the pipeline feeds it, batch 1: no symbolic shapes to trace)
and ``<kind>.onnx.json`` (:class:`~.runtime.ExportInfo`, with the checkpoint's SHA-256 so that a
retrained checkpoint makes the export stale: :func:`~.runtime.check_fresh`). Each export is
checked against the torch module on a random input before it is written (max abs difference
≤ ``PARITY_ATOL``); ``tests/integration/test_export_parity.py`` checks the shipped files on
frames rendered by the twin.
"""

from __future__ import annotations

import dataclasses
import logging
import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common.errors import ConfigError

from . import checkpoint
from .pipeline import input_shape
from .runtime import KINDS, ExportInfo, onnx_path, sha256_of

log = logging.getLogger(__name__)

OPSET = 18
PARITY_ATOL = 1e-4
INPUT_NAME = "x"


def example_input(kind: str, spec: Any) -> torch.Tensor:
    """A random input of the shape the pipeline gives ``kind`` (the spectral baseline: one
    standardised spectrum)."""
    g = torch.Generator().manual_seed(0)
    if kind == "spectral":
        return torch.randn((1, 1, spec.n_bins), generator=g)
    return torch.rand(input_shape(kind, spec), generator=g)


def export_one(models_dir: str | Path, kind: str, command: str = "") -> ExportInfo:
    """Export ``<kind>.pt`` of ``models_dir`` to ``<kind>.onnx`` + ``<kind>.onnx.json``."""
    import onnx

    for name in ("onnxscript", "onnx_ir", "torch.onnx"):  # their pass-by-pass INFO lines
        logging.getLogger(name).setLevel(logging.WARNING)
    ckpt = checkpoint.path_for(models_dir, kind)
    net, spec, meta = checkpoint.load(ckpt)
    x = example_input(kind, spec)
    out = onnx_path(models_dir, kind)
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=UserWarning)  # the exporter's own progress chatter
        tmp_out = Path(tmp) / out.name
        program = torch.onnx.export(net, (x,), input_names=[INPUT_NAME], output_names=["y"], opset_version=OPSET,
                                    dynamo=True, external_data=False, optimize=True)
        if program is None:  # pragma: no cover - dynamo=True always returns the program
            raise ConfigError(f"{kind}: torch.onnx.export returned nothing")
        program.save(str(tmp_out), external_data=False)
        onnx.checker.check_model(str(tmp_out))
        _check_parity(tmp_out, net, x, kind)
        out.write_bytes(tmp_out.read_bytes())
    norm = {}
    if kind == "spectral":
        norm = {k: [float(v) for v in np.asarray(meta["norm"][k]).reshape(-1)] for k in ("mean", "std")}
    info = ExportInfo(
        kind=kind,
        spec=dataclasses.asdict(spec),
        input_name=INPUT_NAME,
        input_shape=[1, 1, spec.n_bins] if kind == "spectral" else list(input_shape(kind, spec)),
        checkpoint=ckpt.name,
        checkpoint_sha256=sha256_of(ckpt),
        onnx_sha256=sha256_of(out),
        opset=OPSET,
        exporter={"torch": torch.__version__, "onnx": onnx.__version__, "command": command},
        norm=norm,
    )
    info.write(models_dir)
    log.info("%s: %s (%.0f kB)", kind, out, out.stat().st_size / 1e3)
    return info


def _check_parity(path: Path, net: torch.nn.Module, x: torch.Tensor, kind: str) -> float:
    """Max |ONNX Runtime − torch| on ``x``; ConfigError over :data:`PARITY_ATOL`."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(None, {INPUT_NAME: x.numpy()})[0]
    with torch.inference_mode():
        want = net(x).numpy()
    err = float(np.max(np.abs(got - want)))
    if not err <= PARITY_ATOL:
        raise ConfigError(f"{kind}: the ONNX export differs from the torch module by {err:.3g} (> {PARITY_ATOL})")
    return err


def export_all(models_dir: str | Path, kinds: list[str] | None = None, command: str = "") -> list[ExportInfo]:
    """Export every checkpoint of ``kinds`` (default: each of :data:`~.runtime.KINDS` present)."""
    todo = kinds or [k for k in KINDS if checkpoint.path_for(models_dir, k).exists()]
    if not todo:
        raise ConfigError(f"no checkpoints to export in {models_dir}")
    return [export_one(models_dir, k, command) for k in todo]
