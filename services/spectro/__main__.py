"""``python -m services.spectro`` / ``drs-spectro``: run the spectro service."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from common.service import service_main

from .config import SpectroConfig
from .service import run


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``--config deploy/spectro.yaml --set ...`` and run the service."""
    return service_main("spectro", SpectroConfig, run, argv)


if __name__ == "__main__":
    sys.exit(main())
