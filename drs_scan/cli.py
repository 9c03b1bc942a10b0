"""The ``drs`` command: the user's entry point. Subcommands live in :mod:`drs_scan.commands`."""

from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import sys
from collections.abc import Sequence

from common.env import read_environment
from common.errors import DrsError
from common.logs import setup_logging

from . import commands
from .commands._groups import order_help

log = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    """The full ``drs`` parser with every subcommand module registered."""
    parser = argparse.ArgumentParser(
        prog="drs", description="drs-scan: robotic DRS scanning",
        epilog="Operating commands come first; `drs sim --help` lists the twin and testing tools, "
               "`drs bench --help` the benchmarks.")
    parser.add_argument("--log-level", default=None, help="logging level (default from DRS_LOG_LEVEL)")
    parser.add_argument("--connect", action="append", default=[],
                        help="Zenoh endpoint to connect to (default: DRS_ZENOH_CONNECT or the local launch)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda i: i.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{commands.__name__}.{info.name}")
        module.register(sub)
    order_help(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Parse and dispatch; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    env = read_environment()
    setup_logging(args.log_level or env.log_level, "drs")
    args.env = env
    try:
        return int(args.func(args) or 0)
    except DrsError as exc:
        log.error("%s", exc)
        print(f"drs: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
