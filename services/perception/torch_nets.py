"""The torch side of inference: the checkpoints' modules as :data:`~.pipeline.Net` callables.

For training-side tools (``drs perception eval --runtime torch``, the export's parity checks,
the runtime benchmark's references) and ``runtime: torch``; the service's default runtime runs
the exported files instead (:mod:`.runtime`) and never imports this module.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
from torch import nn

from . import checkpoint
from .config import TipSpec
from .nets import MeanEnsemble
from .pipeline import Networks

log = logging.getLogger(__name__)


class TorchNet:
    """A torch module as a :data:`~.pipeline.Net`: numpy float32 in, numpy out (inference mode,
    on ``device``)."""

    def __init__(self, module: nn.Module, device: str | torch.device = "cpu") -> None:
        self.module = module.eval() if isinstance(module, nn.Module) else module  # or any tensor callable
        self.device = torch.device(device)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            y = self.module(torch.from_numpy(np.ascontiguousarray(x, np.float32)).to(self.device))
            return y.float().cpu().numpy()


def fuse_for_inference(net: nn.Module) -> nn.Module:
    """The network with every batch norm folded into the convolution before it (torch.fx), for
    inference only: the same outputs to float rounding, ~15 % less CPU time for the slim nets
    eagerly. An ensemble is fused member by member. A network fx cannot trace is returned
    unchanged."""
    from torch.fx.experimental.optimization import fuse

    if isinstance(net, MeanEnsemble):
        return MeanEnsemble([fuse_for_inference(m) for m in net.members]).eval()
    try:
        return fuse(net.eval())
    except Exception as exc:  # fx tracing limits are not an error of the network: run it unfused
        log.warning("%s not fused for inference (%s: %s)", type(net).__name__, type(exc).__name__, exc)
        return net


def set_threads(num_threads: int, num_interop_threads: int | None = None) -> None:
    """Size torch's CPU thread pools: ``num_threads`` intra-op threads and ``num_interop_threads``
    inter-op threads (default: as many as intra-op; settable only before the first parallel op)."""
    torch.set_num_threads(max(1, num_threads))
    try:
        torch.set_num_interop_threads(max(1, num_threads if num_interop_threads is None else num_interop_threads))
    except RuntimeError as exc:  # only settable before the first parallel op
        log.debug("inter-op threads already fixed: %s", exc)


def load_modules(models_dir: str | Path, device: str = "cpu", *,
                 fuse: bool = True) -> dict[str, tuple[nn.Module, object]]:
    """``{kind: (module in eval mode, spec)}`` for ``tip``, ``light``, ``height`` and (when the
    tip's spec asks and it exists) ``tip_fine``; ``fuse``: batch norms folded (:func:`fuse_for_inference`)."""
    out: dict[str, tuple[nn.Module, object]] = {}
    for kind in ("tip", "light", "height", "tip_fine"):
        path = checkpoint.path_for(models_dir, kind)
        if kind == "tip_fine":
            tip_spec = out["tip"][1]
            if not (isinstance(tip_spec, TipSpec) and tip_spec.refine):
                continue
            if not path.exists():
                log.warning("%s missing: tip from the coarse stage only", path)
                continue
        net, spec, _ = checkpoint.load(path, device)
        out[kind] = (fuse_for_inference(net) if fuse else net, spec)
    return out


def networks_of(modules: dict[str, tuple[nn.Module, object]], wrap: object = None, runtime: str = "torch",
                device: str = "cpu") -> Networks:
    """:class:`~.pipeline.Networks` of ``modules`` (:func:`load_modules`), each module wrapped
    by ``wrap(kind, module)`` into a Net (default :class:`TorchNet`)."""
    def net(kind: str) -> TorchNet:
        module = modules[kind][0]
        return wrap(kind, module) if callable(wrap) else TorchNet(module, device)  # type: ignore[return-value]

    from .runtime import with_fine_crop

    spec = {k: v[1] for k, v in modules.items()}
    if "tip_fine" in spec:
        spec["tip"] = with_fine_crop(spec["tip"], spec["tip_fine"])  # type: ignore[arg-type]
    return Networks(net("tip"), spec["tip"], net("light"), spec["light"], net("height"), spec["height"],  # type: ignore[arg-type]
                    net("tip_fine") if "tip_fine" in modules else None, runtime=runtime)


def load_networks(models_dir: str | Path, device: str = "cpu", *, num_threads: int = 1,
                  num_interop_threads: int = 1, fuse: bool = True) -> Networks:
    """The checkpoints of ``models_dir`` run eagerly by torch on ``device`` (``runtime: torch``)."""
    from common.errors import ConfigError

    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device {device!r} requested but CUDA is not available")
    set_threads(num_threads, num_interop_threads)
    return networks_of(load_modules(models_dir, device, fuse=fuse), device=device)
