"""Inference runtimes for the perception networks: the exported ONNX files run by ONNX Runtime
(the service's default) or OpenVINO, without torch; or the torch checkpoints themselves.

``drs perception export`` (:mod:`.export`, the training side) writes, beside each checkpoint
``<kind>.pt`` of ``models_dir``, ``<kind>.onnx`` (the network in eval mode, float32, its input
shape fixed by its spec) and ``<kind>.onnx.json`` (:class:`ExportInfo`: the spec, the input
shape, the SHA-256 of the checkpoint it was made from and of the ONNX file, the spectral
baseline's input normalisation). This module reads those files only: the spec comes from the
JSON, so nothing here imports torch unless ``runtime: torch`` is asked for.

A stale export (its checkpoint changed since) is refused with the command that rebuilds it
(:func:`check_fresh`): the service must not run weights other than the ones its checkpoint
names. ``tests/unit/perception/test_export.py`` fails on a stale shipped export.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.config import from_dict
from common.errors import ConfigError

from .config import HeightSpec, LightSpec, PerceptionConfig, SpectralSpec, TipSpec
from .pipeline import Net, Networks

log = logging.getLogger(__name__)

KINDS = ("tip", "tip_fine", "light", "height", "spectral")
"""Every exported network kind (``spectral`` is evaluated beside the service, not run by it)."""
SPEC_TYPES: dict[str, type] = {"tip": TipSpec, "tip_fine": TipSpec, "light": LightSpec, "height": HeightSpec,
                               "spectral": SpectralSpec}
EXPORT_COMMAND = "drs perception export"


def sha256_of(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def onnx_path(models_dir: str | Path, kind: str) -> Path:
    """Where the exported network of ``kind`` lives."""
    return Path(models_dir) / f"{kind}.onnx"


def info_path(models_dir: str | Path, kind: str) -> Path:
    """Where the export's metadata (:class:`ExportInfo`) lives."""
    return Path(models_dir) / f"{kind}.onnx.json"


@dataclass
class ExportInfo:
    """Metadata of one exported network (``<kind>.onnx.json``)."""

    kind: str
    spec: dict[str, Any]
    input_name: str
    input_shape: list[int | str]
    """Its dimensions (all fixed; a name would stand for a dynamic one)."""
    checkpoint: str
    """File name of the checkpoint it was exported from (beside it in the same directory)."""
    checkpoint_sha256: str
    onnx_sha256: str
    opset: int
    exporter: dict[str, str] = field(default_factory=dict)
    """torch and onnx versions, the command."""
    norm: dict[str, list[float]] = field(default_factory=dict)
    """Spectral baseline only: per-bin ``mean`` and ``std`` of its input (from the checkpoint)."""

    @classmethod
    def read(cls, models_dir: str | Path, kind: str) -> ExportInfo:
        """The metadata of ``kind`` (ConfigError naming the export command if absent or bad)."""
        p = info_path(models_dir, kind)
        if not p.exists() or not onnx_path(models_dir, kind).exists():
            raise ConfigError(f"{onnx_path(models_dir, kind)} or its {p.name} missing: run `{EXPORT_COMMAND}"
                              f" --models {models_dir}`")
        try:
            return from_dict(cls, json.loads(p.read_text()))
        except (json.JSONDecodeError, TypeError) as exc:
            raise ConfigError(f"{p}: not an export description: {exc}") from exc

    def write(self, models_dir: str | Path) -> None:
        info_path(models_dir, self.kind).write_text(json.dumps(self.__dict__, indent=1, sort_keys=True) + "\n")

    def typed_spec(self) -> Any:
        """The network's spec as its dataclass."""
        return from_dict(SPEC_TYPES[self.kind], self.spec)


def staleness(models_dir: str | Path, kind: str) -> str | None:
    """Why the export of ``kind`` does not match its checkpoint or its own file (None: it matches,
    or there is no checkpoint beside it to compare with)."""
    info = ExportInfo.read(models_dir, kind)
    ckpt = Path(models_dir) / info.checkpoint
    if ckpt.exists() and sha256_of(ckpt) != info.checkpoint_sha256:
        return f"{ckpt} changed since {onnx_path(models_dir, kind).name} was exported from it"
    if sha256_of(onnx_path(models_dir, kind)) != info.onnx_sha256:
        return f"{onnx_path(models_dir, kind)} is not the file its {info_path(models_dir, kind).name} describes"
    return None


def check_fresh(models_dir: str | Path, kinds: tuple[str, ...] | list[str]) -> None:
    """ConfigError naming the rebuild command if any export of ``kinds`` is stale (:func:`staleness`)."""
    stale = [why for k in kinds if (why := staleness(models_dir, k)) is not None]
    if stale:
        raise ConfigError("stale export: " + "; ".join(stale) + f" (rebuild: `{EXPORT_COMMAND} --models {models_dir}`)")


# ---------------------------------------------------------------------------------- ONNX Runtime


def ort_session(path: str | Path, cfg: PerceptionConfig) -> Any:
    """An ONNX Runtime session of ``path`` with ``cfg``'s threads and execution providers."""
    try:
        import onnxruntime as ort
    except ImportError as exc:  # pragma: no cover - a dependency of the project
        raise ConfigError("runtime onnxruntime needs the onnxruntime package (pip install onnxruntime, or "
                          "onnxruntime-gpu on a GPU host)") from exc
    available = ort.get_available_providers()
    missing = [p for p in cfg.providers if p not in available]
    if missing:
        raise ConfigError(f"execution provider(s) {missing} not in this onnxruntime build (available: {available});"
                          " CUDA/TensorRT need onnxruntime-gpu installed in place of onnxruntime and a GPU")
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.intra_op_num_threads = max(1, cfg.num_threads)
    so.inter_op_num_threads = max(1, cfg.num_interop_threads)
    so.execution_mode = (ort.ExecutionMode.ORT_PARALLEL if cfg.num_interop_threads > 1
                         else ort.ExecutionMode.ORT_SEQUENTIAL)
    # pool threads sleep when idle instead of spinning: the 2 cores are shared with the twin
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    so.log_severity_level = 3
    providers = [(p, dict(cfg.provider_options.get(p, {}))) for p in cfg.providers]
    return ort.InferenceSession(str(path), sess_options=so, providers=providers)


class OrtNet:
    """One exported network run by ONNX Runtime: a :data:`~.pipeline.Net`."""

    def __init__(self, path: str | Path, cfg: PerceptionConfig) -> None:
        self.session = ort_session(path, cfg)
        self.input_name = self.session.get_inputs()[0].name
        self.providers = self.session.get_providers()

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.session.run(None, {self.input_name: np.ascontiguousarray(x, np.float32)})[0]


# ---------------------------------------------------------------------------------- OpenVINO


class OpenVinoNet:
    """One exported network compiled by OpenVINO for latency (``cfg.num_threads`` inference
    threads): a :data:`~.pipeline.Net`. Device: ``CPU`` unless ``cfg.device`` names another."""

    def __init__(self, path: str | Path, cfg: PerceptionConfig) -> None:
        try:
            import openvino as ov
        except ImportError as exc:
            raise ConfigError("runtime openvino needs the openvino package (pip install openvino)") from exc
        device = "CPU" if cfg.device == "cpu" else cfg.device
        core = ov.Core()
        # f32 throughout: the CPU plugin would otherwise pick bf16 where the CPU has it
        config = {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_NUM_THREADS": max(1, cfg.num_threads),
                  "NUM_STREAMS": 1, "INFERENCE_PRECISION_HINT": "f32"}
        self.compiled = core.compile_model(core.read_model(str(path)), device, config)
        self.request = self.compiled.create_infer_request()

    def __call__(self, x: np.ndarray) -> np.ndarray:
        self.request.infer([np.ascontiguousarray(x, np.float32)])
        return np.asarray(self.request.get_output_tensor(0).data).copy()


# ---------------------------------------------------------------------------------- loading


def exported_net(models_dir: str | Path, kind: str, cfg: PerceptionConfig) -> tuple[Net, Any]:
    """(the exported network of ``kind`` in ``cfg.runtime``, its spec)."""
    info = ExportInfo.read(models_dir, kind)
    path = onnx_path(models_dir, kind)
    net: Net = OrtNet(path, cfg) if cfg.runtime == "onnxruntime" else OpenVinoNet(path, cfg)
    return net, info.typed_spec()


def with_fine_crop(tip_spec: TipSpec, fine_spec: TipSpec) -> TipSpec:
    """The coarse spec with the fine stage's own crop size: the fine network's input is the square
    it was trained (and exported) on, whatever the coarse checkpoint's spec says."""
    return dataclasses.replace(tip_spec, fine_crop_px=fine_spec.fine_crop_px)


def load_networks(cfg: PerceptionConfig) -> Networks:
    """The service's networks from ``cfg.models_dir`` in ``cfg.runtime``: the exported files for
    ``onnxruntime`` / ``openvino`` (refused when stale, :func:`check_fresh`), the checkpoints for
    ``torch`` (:func:`.torch_nets.load_networks`, imported only then). ``tip_fine`` is loaded
    when the tip's spec asks for it and it exists (else a warning: coarse stage only)."""
    if cfg.runtime == "torch":
        from .torch_nets import load_networks as load_torch

        return load_torch(cfg.models_dir, cfg.device, num_threads=cfg.num_threads,
                          num_interop_threads=cfg.num_interop_threads)
    models = cfg.models_dir
    tip, tip_spec = exported_net(models, "tip", cfg)
    light, light_spec = exported_net(models, "light", cfg)
    height, height_spec = exported_net(models, "height", cfg)
    kinds = ["tip", "light", "height"]
    fine = None
    if tip_spec.refine:
        if info_path(models, "tip_fine").exists():
            fine, fine_spec = exported_net(models, "tip_fine", cfg)
            kinds.append("tip_fine")
            tip_spec = with_fine_crop(tip_spec, fine_spec)
        else:
            log.warning("%s missing: tip from the coarse stage only", onnx_path(models, "tip_fine"))
    check_fresh(models, kinds)
    name = cfg.runtime if cfg.runtime != "onnxruntime" else f"onnxruntime {'+'.join(cfg.providers)}"
    return Networks(tip, tip_spec, light, light_spec, height, height_spec, fine, runtime=name)
