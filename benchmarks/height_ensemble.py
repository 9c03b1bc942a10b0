"""The shipped height ensemble alone, as the perception service loads it (``height.onnx`` in ONNX
Runtime, 1 intra-op thread, batch 1): its members one after the other (1 inter-op thread,
sequential execution) and as parallel branches (2 inter-op threads, ``ORT_PARALLEL``).

``python benchmarks/height_ensemble.py [--rounds 3] [--iters 300] [--models models/perception]``
prints JSON: per round and setting the median and p95 (ms, wall), and the medians over rounds.
The two settings alternate round by round in one process (each its own session), so the ratio
within a round is what to read on a noisy machine.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--iters", type=int, default=300)
    p.add_argument("--models", default=str(ROOT / "models/perception"))
    args = p.parse_args()
    sys.path.insert(0, str(ROOT))
    from services.perception.config import PerceptionConfig
    from services.perception.runtime import ExportInfo, OrtNet, onnx_path

    info = ExportInfo.read(args.models, "height")
    x = np.random.default_rng(0).random([int(d) for d in info.input_shape]).astype(np.float32)
    nets = {f"interop_{i}": OrtNet(onnx_path(args.models, "height"),
                                   PerceptionConfig(models_dir=args.models, num_threads=1, num_interop_threads=i))
            for i in (1, 2)}
    rounds = []
    for _ in range(args.rounds):
        row = {}
        for name, net in nets.items():
            for _ in range(20):
                net(x)
            ms = []
            for _ in range(args.iters):
                t0 = time.perf_counter()
                net(x)
                ms.append((time.perf_counter() - t0) * 1e3)
            row[name] = {"ensemble_ms_p50": float(np.percentile(ms, 50)),
                         "ensemble_ms_p95": float(np.percentile(ms, 95))}
        rounds.append(row)
    summary = {f"{n}_{k}": statistics.median(r[n][k] for r in rounds) for n in nets
               for k in ("ensemble_ms_p50", "ensemble_ms_p95")}
    print(json.dumps({"bench": "height_ensemble", "command": " ".join(["python", *sys.argv]),
                      "members": info.spec.get("members"), "rounds": rounds, "median": summary}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
