"""``drs eval``: the seed paper's evaluation campaign on the digital twin."""

from __future__ import annotations

import argparse

from common.config import apply_overrides, from_dict


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="run the evaluation campaign and print the seed's tables beside ours")
    p.add_argument("--samples", nargs="+", default=None, help="samples (default: all four)")
    p.add_argument("--trials", type=int, default=None, help="trials per sample (default: the seed's 12/10/15/25)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--manual-passes", type=int, default=None, help="hand-held passes per sample (default 5)")
    p.add_argument("--ablation-trials", type=int, default=None, help="height compensation off (default 10)")
    p.add_argument("--jacobian-trials", type=int, default=None, help="per other estimator (default 10)")
    p.add_argument("--perception", choices=["real", "oracle"], default=None)
    p.add_argument("--line", default=None, metavar="U1,V1,U2,V2",
                   help="one fixed line (scene pixels) for every trial (default: random lines per trial)")
    p.add_argument("--json", default=None, metavar="FILE")
    p.add_argument("--report", default=None, metavar="DIR")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override an EvalConfig field")
    p.add_argument("--area", action="store_true",
                   help="area scans with randomised regions over the margin scene (docs/margin-map.md); "
                        "--trials, --seed, --json and --set (AreaEvalConfig fields) apply")
    p.add_argument("--area-mode", choices=["servo", "scripted"], default=None,
                   help="--area: servo's raster on a launched twin (default) or a scripted tip through the "
                        "sim spectrometer")
    p.set_defaults(func=cmd_eval)


def cmd_eval_area(args: argparse.Namespace) -> int:
    """``drs eval --area``: the area campaign, its tables and ``--json FILE``."""
    import json
    from pathlib import Path

    from ..area_eval import AreaEvalConfig, area_tables, run_area_campaign
    from ..evaluation import json_default

    data: dict = {}
    for name in ("trials", "seed"):
        if getattr(args, name) is not None:
            data[name] = getattr(args, name)
    if args.area_mode:
        data["mode"] = args.area_mode
    cfg = from_dict(AreaEvalConfig, apply_overrides(data, args.set))

    def write(result: dict) -> None:  # after every trial: a cut-short campaign keeps what it measured
        if args.json:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(json.dumps(result, indent=2, sort_keys=True, default=json_default) + "\n")

    result = run_area_campaign(cfg, progress=write)
    write(result)
    print(area_tables(result))
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    if args.area:
        return cmd_eval_area(args)
    from ..evaluation import (  # heavy: only when evaluating
        CampaignAborted,
        EvalConfig,
        run_campaign,
        tables,
        write_outputs,
    )

    data: dict = {}
    for name in ("samples", "trials", "seed", "manual_passes", "ablation_trials", "jacobian_trials", "perception"):
        value = getattr(args, name)
        if value is not None:
            data[name] = value
    if args.line:
        try:
            line = [float(v) for v in args.line.split(",")]
        except ValueError:
            line = []
        if len(line) != 4:
            raise SystemExit(f"drs eval: --line wants U1,V1,U2,V2 (four numbers), got {args.line!r}")
        data["trial"] = {"line_px": line}
    cfg = from_dict(EvalConfig, apply_overrides(data, args.set))
    try:
        result = run_campaign(cfg, progress=lambda partial: write_outputs(partial, args.json, args.report))
    except CampaignAborted as exc:
        print(tables(exc.result))  # what it measured (already written out), then the error
        raise
    print(write_outputs(result, args.json, args.report))
    return 0
