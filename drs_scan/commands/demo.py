"""``drs demo``: the main job on the digital twin (see :mod:`drs_scan.demo`)."""

from __future__ import annotations

import argparse

from common.config import apply_overrides, from_dict

from ..demo import DemoConfig, run_demo


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="launch the twin and services, scan a line, write a report")
    p.add_argument("--sample", default=None, help="liver_phantom, stomach_phantom, rump_steak or lamb_liver")
    p.add_argument("--line", default=None, metavar="U1,V1,U2,V2", help="target line in scene pixels")
    p.add_argument("--out", default=None, help="output directory (default runs/demo)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--scripted", action="store_true", help="twin only: scripted motion, frames, no servo")
    p.add_argument("--keep-up", action="store_true", help="leave the services running afterwards")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a DemoConfig field")
    p.set_defaults(func=cmd_demo)


def cmd_demo(args: argparse.Namespace) -> int:
    data: dict = {}
    if args.sample:
        data["sample"] = args.sample
    if args.line:
        data["line_px"] = [float(v) for v in args.line.split(",")]
    if args.out:
        data["out_dir"] = args.out
    if args.seed is not None:
        data["seed"] = args.seed
    data["scripted"] = bool(args.scripted)
    data["keep_up"] = bool(args.keep_up)
    cfg = from_dict(DemoConfig, apply_overrides(data, args.set))
    path = run_demo(cfg)
    print(f"drs: report written to {path}")
    return 0
