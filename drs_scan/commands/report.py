"""``drs report RECORDING --out DIR``: the scan report of a session recording (a file, or a
recordings directory: its newest ``session-*.mcap``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from common.errors import DrsError

from ..report import write_report


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="write the scan report (figures and metrics) of a session recording")
    p.add_argument("recording", help="session MCAP file (from the recorder), or a directory: its newest session")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--h-star-mm", action="append", default=[], metavar="SAMPLE=MM",
                   help="settle height per sample for the height error (default 0)")
    p.set_defaults(func=cmd_report)


def newest_session(path: str | Path) -> Path:
    """``path`` itself if it is a file, else the newest ``session-*.mcap`` in that directory
    (the recorder names them by their start time, so the last by name)."""
    path = Path(path)
    if not path.is_dir():
        return path
    sessions = sorted(path.glob("session-*.mcap"))
    if not sessions:
        raise DrsError(f"no session recording (session-*.mcap) in {path}")
    return sessions[-1]


def cmd_report(args: argparse.Namespace) -> int:
    h_star = {k: float(v) for k, v in (item.split("=", 1) for item in args.h_star_mm)}
    recording = newest_session(args.recording)
    path = write_report(recording, args.out, h_star)
    print(f"drs: report of {recording} written to {path}")
    return 0
