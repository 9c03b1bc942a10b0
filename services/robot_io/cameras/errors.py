"""The one error of a camera that cannot be opened (re-exported from robot_io's backends)."""

from __future__ import annotations

from ..backends import BackendUnavailableError

__all__ = ["BackendUnavailableError"]
