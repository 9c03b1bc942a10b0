"""``python -m services.console`` / ``drs-console``: the console service process."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from common.service import service_main

from .config import ConsoleConfig
from .service import run


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``--config deploy/console.yaml``, ``--set``, ``--connect``, ``--listen`` and run."""
    return service_main("console", ConsoleConfig, run, argv)


if __name__ == "__main__":
    sys.exit(main())
