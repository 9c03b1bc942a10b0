"""Logging set-up. Only a process's ``main`` calls :func:`setup_logging`."""

from __future__ import annotations

import logging
import sys


def setup_logging(level: str = "INFO", service: str = "drs") -> None:
    """Configure the root logger: one line per record on stderr, with the service name."""
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format=f"%(asctime)s {service} %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
        force=True,
    )
