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
    p.set_defaults(func=cmd_eval)


def cmd_eval(args: argparse.Namespace) -> int:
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
