"""``python -m services.servo`` / ``drs-servo``: the servo service process."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from common.service import service_main

from .config import ServoConfig
from .service import run


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``--config deploy/servo.yaml``, ``--set``, ``--connect``, ``--listen`` and run."""
    return service_main("servo", ServoConfig, run, argv)


if __name__ == "__main__":
    sys.exit(main())
