"""The one place where drs-scan reads environment variables.

Variables:
  DRS_KEY_PREFIX     key-expression prefix (default ``drs``)
  DRS_ZENOH_CONFIG   path to a Zenoh JSON5 configuration used when no endpoints are given
  DRS_ZENOH_CONNECT  comma-separated Zenoh endpoints to connect to (e.g. ``tcp/127.0.0.1:7447``)
  DRS_ZENOH_LISTEN   comma-separated Zenoh endpoints to listen on
  DRS_LOG_LEVEL      logging level name (default ``INFO``)
  DRS_RUN_DIR        directory for recordings, logs and reports (default ``./runs``)
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path


def _split(value: str | None) -> list[str]:
    return [v.strip() for v in (value or "").split(",") if v.strip()]


@dataclass(frozen=True)
class Environment:
    """Snapshot of the environment variables drs-scan understands."""

    key_prefix: str = "drs"
    zenoh_config: str | None = None
    zenoh_connect: list[str] = field(default_factory=list)
    zenoh_listen: list[str] = field(default_factory=list)
    log_level: str = "INFO"
    run_dir: Path = Path("runs")


def read_environment() -> Environment:
    """Read the drs-scan environment variables once (call from ``main`` only)."""
    return Environment(
        key_prefix=os.environ.get("DRS_KEY_PREFIX", "drs"),
        zenoh_config=os.environ.get("DRS_ZENOH_CONFIG") or None,
        zenoh_connect=_split(os.environ.get("DRS_ZENOH_CONNECT")),
        zenoh_listen=_split(os.environ.get("DRS_ZENOH_LISTEN")),
        log_level=os.environ.get("DRS_LOG_LEVEL", "INFO"),
        run_dir=Path(os.environ.get("DRS_RUN_DIR", "runs")),
    )
