"""The inference runtimes ``drs bench perception`` compares, each as a :class:`~services.perception.pipeline.Networks`.

- ``onnxruntime``, ``openvino``: the exported ``<kind>.onnx`` files as the service loads them
  (:func:`services.perception.runtime.load_networks`; no torch);
- ``torchscript``: the path the service ran before the export (session 4 to 13): each checkpoint's
  module with its batch norms folded (torch.fx), traced and frozen with TorchScript for its
  input shape and warmed up. TorchScript is deprecated; it stays here only as the benchmark's
  reference, never in the service;
- ``aoti``: ``torch.export`` + AOTInductor: each module compiled ahead of time to a shared
  library (C++ compiler needed), packaged in ``<cache>/<kind>-<checkpoint sha>.pt2`` and
  loaded with ``torch._inductor.aoti_load_package``; the compile time is measured and reported
  (a package in the cache is reused: its compile time is then the one recorded beside it);
- ``torch``: the fused modules run eagerly.
"""

from __future__ import annotations

import json
import logging
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from services.perception.config import PerceptionConfig
from services.perception.pipeline import Networks, input_shape

log = logging.getLogger(__name__)

CANDIDATES = ("onnxruntime", "openvino", "aoti", "torchscript", "torch")


def trace_for_inference(net: Any, shape: tuple[int, ...], warmup: int = 3) -> Any:
    """``net`` traced with TorchScript on an input of ``shape``, frozen and warmed up (the
    pre-export service path, ``pipeline.trace_for_inference`` up to session 13)."""
    import torch

    x = torch.zeros(shape)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        traced = torch.jit.freeze(torch.jit.trace(net.eval(), x))
    with torch.inference_mode():
        for _ in range(warmup):
            traced(x)
    return traced


def aoti_package(module: Any, kind: str, spec: Any, ckpt_sha: str, cache: Path) -> tuple[Any, float, bool]:
    """(the AOTInductor-compiled module, compile seconds, compiled now) of ``module``, cached in
    ``cache`` by checkpoint hash."""
    import torch

    cache.mkdir(parents=True, exist_ok=True)
    pkg = cache / f"{kind}-{ckpt_sha[:12]}.pt2"
    rec = pkg.with_suffix(".json")
    fresh = not pkg.exists()
    if fresh:
        t0 = time.monotonic()
        with torch.no_grad():
            ep = torch.export.export(module, (torch.zeros(input_shape(kind, spec)),))
        torch._inductor.aoti_compile_and_package(ep, package_path=str(pkg))
        compile_s = time.monotonic() - t0
        rec.write_text(json.dumps({"compile_s": compile_s, "torch": torch.__version__}))
    else:
        compile_s = float(json.loads(rec.read_text())["compile_s"]) if rec.exists() else float("nan")
    return torch._inductor.aoti_load_package(str(pkg)), compile_s, fresh


def build(name: str, cfg: PerceptionConfig, *, aoti_cache: Path = Path("runs/aoti")) -> tuple[Networks, dict[str, Any]]:
    """The networks of runtime ``name`` for ``cfg`` (its models_dir and threads) and what
    building them cost (``load_s``; ``compile_s`` for aoti)."""
    t0 = time.monotonic()
    info: dict[str, Any] = {}
    if name in ("onnxruntime", "openvino"):
        from services.perception.runtime import load_networks

        nets = load_networks(PerceptionConfig(**{**cfg.__dict__, "runtime": name}))
    else:
        from services.perception.runtime import sha256_of
        from services.perception.torch_nets import TorchNet, load_modules, networks_of, set_threads

        set_threads(cfg.num_threads, cfg.num_interop_threads)
        modules = load_modules(cfg.models_dir, fuse=True)
        if name == "torchscript":
            nets = networks_of(modules, lambda k, m: TorchNet(trace_for_inference(
                m, input_shape(k, modules[k][1]))), runtime=name)  # type: ignore[arg-type]
        elif name == "aoti":
            compile_s: dict[str, float] = {}

            def wrap(kind: str, module: Any) -> TorchNet:
                sha = sha256_of(Path(cfg.models_dir) / f"{kind}.pt")
                compiled, secs, fresh = aoti_package(module, kind, modules[kind][1], sha, aoti_cache)
                compile_s[kind] = round(secs, 1)
                info.setdefault("compiled_now", []).append(kind) if fresh else None
                return TorchNet(compiled)

            nets = networks_of(modules, wrap, runtime=name)
            info["compile_s"] = compile_s
            info["compile_s_total"] = round(sum(compile_s.values()), 1)
        elif name == "torch":
            nets = networks_of(modules, runtime=name)
        else:
            raise ValueError(f"unknown runtime {name!r} (one of {CANDIDATES})")
    info["load_s"] = round(time.monotonic() - t0, 2)
    return nets, info


class Timed:
    """A Net that records the wall time of each call (ms) in ``times``."""

    def __init__(self, net: Any, times: list[float]) -> None:
        self.net, self.times = net, times

    def __call__(self, x: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        y = self.net(x)
        self.times.append((time.perf_counter() - t0) * 1000.0)
        return y


def timed(nets: Networks) -> tuple[Networks, dict[str, list[float]]]:
    """``nets`` with every network wrapped in :class:`Timed`; the per-network call times (ms)."""
    times: dict[str, list[float]] = {"tip": [], "tip_fine": [], "light": [], "height": []}
    out = Networks(Timed(nets.tip, times["tip"]), nets.tip_spec, Timed(nets.light, times["light"]), nets.light_spec,
                   Timed(nets.height, times["height"]), nets.height_spec,
                   Timed(nets.tip_fine, times["tip_fine"]) if nets.tip_fine is not None else None, runtime=nets.runtime)
    return out, times
