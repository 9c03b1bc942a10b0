"""``drs area U1,V1 U2,V2 U3,V3 ...``: send servo a region to raster-scan in contact; ``drs bench
area``: area scans on the in-process twin rig (:func:`drs_scan.area_trials.area_benchmark`).

Publishes an :class:`~common.schemas.AreaTarget` on ``keys.target`` (the line targets' key) and
prints servo's plan (``keys.servo_plan``: rows, passes, spacing, area). With ``--wait`` it follows
``keys.servo_status`` until the area is done, aborted or rejected and prints the outcome as JSON
with the rows and the fraction of the raster done (exit 0 done, 1 aborted/rejected/timed out).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import uuid
from pathlib import Path
from typing import Any

from ._bench_registry import add_bench, emit_json
from .servo import _wait_wall, bus_config, wait_outcome


def vertex(text: str) -> list[float]:
    """``"U,V"`` → ``[u, v]`` (pixels)."""
    try:
        u, v = (float(x) for x in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"a vertex is U,V in pixels, got {text!r}") from exc
    return [u, v]


def cmd_area(args: argparse.Namespace) -> int:
    """Publish an area target; print its plan; optionally wait for its outcome."""
    from common.bus import ZenohBus
    from common.keys import Keys
    from common.schemas import AreaTarget
    from services.servo.area import AreaRejected, check_area
    from services.servo.config import AreaConfig, TargetLimits

    target = AreaTarget(args.vertices, args.spacing_mm, args.speed_mm_s, args.id or f"area-{uuid.uuid4().hex[:8]}",
                        args.tissue, args.rows)
    if not args.no_check:
        try:  # servo checks again (and plans); this only fails early
            check_area(target, TargetLimits(), AreaConfig())
        except AreaRejected as exc:
            print(json.dumps({"outcome": "rejected", "line_id": target.line_id, "refusal": exc.refusal.value,
                              "reason": str(exc)}))
            return 1
    cfg = bus_config(args)
    keys = Keys(cfg.key_prefix)
    with ZenohBus(cfg) as bus:
        status = bus.subscribe(keys.servo_status, capacity=4096)
        plans = bus.subscribe(keys.servo_plan, capacity=16)
        watch = bus.watch_liveliness(keys.alive("servo"))
        _wait_wall(watch.alive, args.discover_s)
        if not watch.alive():
            print(f"drs area: servo is not alive on the bus (waited {args.discover_s} s)", file=sys.stderr)
            return 1
        bus.publish(keys.target, target)
        print(json.dumps({"published": target.line_id, "vertices": len(target.polygon_px),
                          "spacing_mm": target.spacing_mm, "speed_mm_s": target.speed_mm_s}))
        plan = _plan_of(plans, target.line_id, min(args.timeout_s, 5.0))
        if plan is not None:
            print(json.dumps(plan))
        if not args.wait:
            return 0
        outcome = wait_outcome(status, target.line_id, args.timeout_s)
    print(json.dumps(outcome))
    return 0 if outcome["outcome"] == "done" else 1


def _plan_of(inbox: Any, line_id: str, timeout_s: float) -> dict[str, Any] | None:
    """The summary of servo's plan for ``line_id`` (None if none came: refused, or servo is older)."""
    from common import codec
    from common.schemas import AreaPlan

    decoder = codec.DecodeCounter()
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        rx = inbox.recv(timeout_s=min(left, 0.5))
        plan = decoder.decode(rx.key, rx.payload, AreaPlan) if rx is not None else None
        if plan is not None and plan.line_id == line_id:
            return {"plan": line_id, "rows": plan.rows, "passes": len(plan.passes_px),
                    "spacing_mm": round(plan.spacing_mm, 3), "area_mm2": round(plan.area_mm2, 1),
                    "path_mm": round(plan.path_mm, 1), "surface_z_m": round(plan.surface_z_m, 4),
                    "est_scan_s": round(plan.path_mm / plan.speed_mm_s, 1)}
    return None


def cmd_bench(args: argparse.Namespace) -> int:
    """Area scans on the in-process twin rig: throughput, coverage, contact (JSON)."""
    import logging

    from drs_scan.area_trials import AreaBenchConfig, area_benchmark

    logging.getLogger("services").setLevel(logging.WARNING)
    cfg = AreaBenchConfig(trials=args.trials, seed=args.seed, size_mm=(args.size_mm[0], args.size_mm[1]),
                          spacing_mm=args.spacing_mm, speed_mm_s=args.speed_mm_s)
    if args.samples:
        cfg.samples = list(args.samples)
    command = "drs " + " ".join(sys.argv[1:])

    def save(partial: dict[str, Any]) -> None:  # after every trial: a cut-short run keeps what it measured
        if args.json:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(json.dumps({**partial, "command": command}, indent=2, sort_keys=True) + "\n")

    out = area_benchmark(cfg, save)
    out["command"] = command
    emit_json(out, args.json)
    return 0 if out["done"] == out["trials"] else 1


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``area`` and ``bench area``."""
    from common.schemas import RowDirection

    p = sub.add_parser("area", help="send servo a region to raster-scan in contact (image pixels)")
    p.add_argument("vertices", nargs="+", type=vertex, metavar="U,V", help="the region's vertices (>= 3), pixels")
    p.add_argument("--spacing-mm", type=float, default=2.0, help="largest distance between raster rows on the tissue")
    p.add_argument("--speed-mm-s", type=float, default=5.0)
    p.add_argument("--tissue", "--sample", dest="tissue", default="", help="sample id (selects the mixer tuning)")
    p.add_argument("--rows", choices=[d.value for d in RowDirection], default=RowDirection.VIEW.value,
                   help="row direction: view (along the camera's sight line) or long (the region's longest extent)")
    p.add_argument("--id", default="", help="area id (default: a random one)")
    p.add_argument("--wait", action="store_true", help="wait for done/aborted and print the outcome")
    p.add_argument("--timeout-s", type=float, default=600.0, help="--wait limit (wall time)")
    p.add_argument("--discover-s", type=float, default=5.0, help="how long to look for servo on the bus")
    p.add_argument("--no-check", action="store_true", help="send even if it fails validation (testing)")
    p.set_defaults(func=cmd_area)

    b = add_bench(sub, "area", "area scans on the twin (oracle perception): cm²/min, coverage, contact", cmd_bench)
    b.add_argument("--trials", type=int, default=4, help="one region per trial, cycling through the samples")
    b.add_argument("--seed", type=int, default=2, help="regions' seed (1 was used for tuning)")
    b.add_argument("--samples", nargs="+", default=None, help="samples, cycled (default: all four)")
    b.add_argument("--size-mm", type=float, nargs=2, default=[20.0, 15.0], metavar=("X", "Y"))
    b.add_argument("--spacing-mm", type=float, default=2.0)
    b.add_argument("--speed-mm-s", type=float, default=5.0)
