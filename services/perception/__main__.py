"""``python -m services.perception`` / ``drs-perception``: run the perception service."""

from __future__ import annotations

import sys

from common.service import service_main

from .config import PerceptionConfig
from .service import run


def main() -> int:
    """Console entry point."""
    return service_main("perception", PerceptionConfig, run)


if __name__ == "__main__":
    sys.exit(main())
