"""Registry of ``drs bench <name>`` benchmarks: modules call :func:`add_bench` from their
``register`` so one ``bench`` subparser collects them all."""

from __future__ import annotations

import argparse
from collections.abc import Callable

_BENCH_PARSERS: dict[int, argparse._SubParsersAction] = {}


def bench_subparsers(sub: argparse._SubParsersAction) -> argparse._SubParsersAction:
    """The ``bench`` subparsers (created once per top-level parser)."""
    key = id(sub)
    if key not in _BENCH_PARSERS:
        bench = sub.add_parser("bench", help="benchmarks that print JSON")
        _BENCH_PARSERS[key] = bench.add_subparsers(dest="bench", required=True, metavar="BENCH")
    return _BENCH_PARSERS[key]


def add_bench(sub: argparse._SubParsersAction, name: str, help_text: str,
              func: Callable[[argparse.Namespace], int]) -> argparse.ArgumentParser:
    """Add ``drs bench <name> [--json FILE]``; returns its parser for extra options."""
    p = bench_subparsers(sub).add_parser(name, help=help_text)
    p.add_argument("--json", default=None, metavar="FILE", help="also write the result here")
    p.set_defaults(func=func)
    return p


def emit_json(result: dict, path: str | None) -> None:
    """Print a benchmark result as JSON on stdout, and write it to ``path`` if given."""
    import json
    import os
    import platform
    from pathlib import Path

    result = {"machine": {"node": platform.node(), "cpus": os.cpu_count(), "python": platform.python_version()},
              **result}
    text = json.dumps(result, indent=2, sort_keys=True)
    print(text)
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(text + "\n")
