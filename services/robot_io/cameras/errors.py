"""The one error of a camera that cannot be opened (robot_io's BackendUnavailableError), and the
lazy import of a camera library that raises it."""

from __future__ import annotations

import importlib
from types import ModuleType

from ..backends import BackendUnavailableError

__all__ = ["BackendUnavailableError", "import_library"]


def import_library(module: str, what: str, fix: str) -> ModuleType:
    """Import ``module`` now, or raise BackendUnavailableError: ``<what> needs <module>: <fix>``."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise BackendUnavailableError(f"{what} needs {module}: {fix} ({exc})") from exc
