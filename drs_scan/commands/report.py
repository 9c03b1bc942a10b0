"""``drs report RECORDING --out DIR``: the scan report of a session recording."""

from __future__ import annotations

import argparse

from ..report import write_report


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="write the scan report (figures and metrics) of a session recording")
    p.add_argument("recording", help="session MCAP file (from the recorder)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--h-star-mm", action="append", default=[], metavar="SAMPLE=MM",
                   help="settle height per sample for the height error (default 0)")
    p.set_defaults(func=cmd_report)


def cmd_report(args: argparse.Namespace) -> int:
    h_star = {k: float(v) for k, v in (item.split("=", 1) for item in args.h_star_mm)}
    path = write_report(args.recording, args.out, h_star)
    print(f"drs: report written to {path}")
    return 0
