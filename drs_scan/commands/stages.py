"""``drs bench stages --json FILE``: the loop's cost stage by stage (:mod:`drs_scan.stages`):
render, publish, decode, each network, pre/post-processing, filters, servo tick, twist delivery."""

from __future__ import annotations

import argparse
import os
import sys

from ._bench_registry import add_bench, emit_json


def cmd_bench(args: argparse.Namespace) -> int:
    from ..stages import run_stages

    load_before = [round(x, 2) for x in os.getloadavg()]
    result = run_stages(frames=args.frames, seed=args.seed, models_dir=args.models, sample=args.sample)
    emit_json({"bench": "stages", "command": " ".join(["drs", *sys.argv[1:]]), **result,
               "load_average": {"before": load_before, "after": [round(x, 2) for x in os.getloadavg()]}}, args.json)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Register ``drs bench stages``."""
    p = add_bench(sub, "stages", "the loop's cost per stage, frame to twist, in one process (p50/p95 ms)", cmd_bench)
    p.add_argument("--frames", type=int, default=150, help="measured frame pairs (after 10 warm-up pairs)")
    p.add_argument("--seed", type=int, default=100, help="seed of the twin's randomisation")
    p.add_argument("--sample", default="liver_phantom")
    p.add_argument("--models", default="models/perception")
