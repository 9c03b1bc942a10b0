"""What every service's ``__main__`` shares: the command line, signals, and the bus set-up.

A service package provides a config dataclass, ``bootstrap(cfg, *, bus=...)`` and ``run(cfg)``.
Its ``__main__`` calls :func:`service_main`, which parses ``--config``, ``--set``,
``--connect``, ``--listen`` and ``--log-level``, reads the environment once, configures
logging, and calls ``run``.
"""

from __future__ import annotations

import argparse
import faulthandler
import logging
import signal
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

from .bus import BusConfig
from .config import load_config
from .env import read_environment
from .errors import DrsError
from .logs import setup_logging

T = TypeVar("T")
log = logging.getLogger(__name__)

DEPLOY_DIR = Path(__file__).resolve().parent.parent / "deploy"


def stop_event_on_signals() -> threading.Event:
    """An Event set on SIGINT or SIGTERM (call from the main thread)."""
    stop = threading.Event()

    def handler(signum: int, _frame: Any) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def parse_service_args(name: str, argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Parse the standard service command line."""
    p = argparse.ArgumentParser(prog=f"drs-{name}", description=f"drs-scan {name} service")
    p.add_argument("--config", default=str(DEPLOY_DIR / f"{name}.yaml"), help="YAML config file")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field (dotted path, YAML value); repeatable")
    p.add_argument("--connect", action="append", default=[], help="Zenoh endpoint to connect to")
    p.add_argument("--listen", action="append", default=[], help="Zenoh endpoint to listen on")
    p.add_argument("--zenoh-config", default=None, help="Zenoh JSON5 config file")
    p.add_argument("--log-level", default=None)
    return p.parse_args(argv)


def _dump_stacks_on_crash() -> None:
    try:
        faulthandler.enable()
    except (AttributeError, ValueError, OSError) as exc:  # stderr without a file descriptor (captured)
        log.warning("no Python stacks on a native crash: %s", exc)


def service_main(name: str, cfg_cls: type[T], run: Callable[[T, BusConfig], int],
                 argv: Sequence[str] | None = None) -> int:
    """Entry point shared by all services: returns the process exit code. A fatal signal in
    native code (SIGSEGV, SIGABRT, ...) dumps every thread's Python stack to stderr, which the
    supervisor writes to the service's log, so a crash names where it happened."""
    args = parse_service_args(name, argv)
    _dump_stacks_on_crash()
    env = read_environment()
    setup_logging(args.log_level or env.log_level, name)
    try:
        cfg = load_config(cfg_cls, args.config if Path(args.config).exists() else None, args.set)
    except DrsError as exc:
        log.error("bad configuration: %s", exc)
        return 2
    bus_cfg = BusConfig(
        connect=args.connect or env.zenoh_connect,
        listen=args.listen or env.zenoh_listen,
        config_file=args.zenoh_config or env.zenoh_config,
        key_prefix=env.key_prefix,
    )
    try:
        return run(cfg, bus_cfg)
    except DrsError as exc:
        log.error("%s stopped: %s", name, exc)
        return 1
