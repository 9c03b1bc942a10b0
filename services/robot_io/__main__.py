"""``python -m services.robot_io`` / ``drs-robot-io``: start the robot_io service."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from common.service import service_main

from .config import RobotIoConfig
from .service import run


def main(argv: Sequence[str] | None = None) -> int:
    """Parse the standard service command line and run robot_io until SIGINT/SIGTERM."""
    return service_main("robot_io", RobotIoConfig, run, argv)


if __name__ == "__main__":
    sys.exit(main())
