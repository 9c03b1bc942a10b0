"""The shipped height ensemble alone, as the perception service loads it: one traced forward
pass (fused, frozen, 1 intra-op thread, batch 1) with its members run one after the other (1
inter-op thread) and as parallel tasks (2 inter-op threads); for scale one member alone, and
the ensemble as forked tasks whatever the pool (``forked``: with one pool thread, the hand-over's
cost).

``python benchmarks/height_ensemble.py [--rounds 3] [--iters 300] [--models models/perception]``
prints JSON: per round and setting the median and p95 (ms, wall), and the medians over rounds.
Each setting runs in a process of its own (torch sizes its inter-op pool once per process),
alternating, so the ratio of the two settings within a round is what to read on a noisy machine.
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def measure(models: str, iters: int, interop: int) -> dict[str, float]:
    """Time the traced ensemble and one traced member in this process (ms, wall)."""
    sys.path.insert(0, str(ROOT))
    import torch

    from services.perception import checkpoint
    from services.perception.pipeline import (
        fuse_for_inference,
        input_shape,
        load_networks,
        set_threads,
        trace_for_inference,
    )

    set_threads(1, interop)
    ensemble = load_networks(models).height  # as the service loads it (parallel members with interop > 1)
    net, spec, _ = checkpoint.load(checkpoint.path_for(models, "height"))
    shape = input_shape("height", spec)
    member = trace_for_inference(fuse_for_inference(copy.deepcopy(net.members[0])), shape)
    net.parallel = True  # forked tasks whatever the pool: what they cost with one pool thread
    forked = trace_for_inference(fuse_for_inference(net), shape)
    x = torch.rand(shape)

    def timed(f: torch.nn.Module) -> list[float]:
        out = []
        with torch.inference_mode():
            for _ in range(20):
                f(x)
            for _ in range(iters):
                t0 = time.perf_counter()
                f(x)
                out.append((time.perf_counter() - t0) * 1e3)
        return sorted(out)

    ens, one, fork = timed(ensemble), timed(member), timed(forked)
    return {"ensemble_ms_p50": statistics.median(ens), "ensemble_ms_p95": ens[int(0.95 * len(ens))],
            "member_ms_p50": statistics.median(one), "forked_ms_p50": statistics.median(fork),
            "members": len(net.members)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--iters", type=int, default=300)
    p.add_argument("--models", default=str(ROOT / "models/perception"))
    p.add_argument("--child-interop", type=int, default=0, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child_interop:
        print(json.dumps(measure(args.models, args.iters, args.child_interop)))
        return 0
    rounds = []
    for _ in range(args.rounds):
        row = {}
        for interop in (1, 2):
            out = subprocess.run([sys.executable, __file__, "--child-interop", str(interop), "--iters", str(args.iters),
                                  "--models", args.models], check=True, capture_output=True, text=True).stdout
            row[f"interop_{interop}"] = json.loads(out)
        rounds.append(row)
    summary = {f"interop_{i}_{k}": statistics.median(r[f"interop_{i}"][k] for r in rounds)
               for i in (1, 2) for k in ("ensemble_ms_p50", "member_ms_p50", "forked_ms_p50")}
    print(json.dumps({"bench": "height_ensemble", "command": " ".join(["python", *sys.argv]),
                      "rounds": rounds, "median": summary}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
