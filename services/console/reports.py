"""Past sessions' reports for the page: every ``report.md`` under the reports directory, and
the files beside them, served read-only (nothing outside that directory)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from common.errors import DrsError

SERVED_SUFFIXES = {".md": "text/plain; charset=utf-8", ".png": "image/png", ".svg": "image/svg+xml",
                   ".json": "application/json", ".csv": "text/plain; charset=utf-8",
                   ".html": "text/html; charset=utf-8", ".txt": "text/plain; charset=utf-8"}
MAX_DEPTH = 5


class ReportNotFound(DrsError):
    """No such report file (or one outside the reports directory)."""


def list_reports(root: Path, limit: int = 50) -> list[dict[str, Any]]:
    """The newest ``limit`` reports under ``root``: path (relative), title (its first heading),
    modification time (s since the epoch)."""
    if not root.is_dir():
        return []
    found: list[dict[str, Any]] = []
    for path in root.rglob("report.md"):
        rel = path.relative_to(root)
        if len(rel.parts) > MAX_DEPTH or not path.is_file():
            continue
        title = ""
        with path.open(encoding="utf-8", errors="replace") as fh:
            for line in fh:
                if line.startswith("#"):
                    title = line.lstrip("#").strip()
                    break
        found.append({"path": rel.as_posix(), "title": title or rel.parent.as_posix(),
                      "mtime": path.stat().st_mtime})
    found.sort(key=lambda r: r["mtime"], reverse=True)
    return found[:limit]


def report_file(root: Path, rel: str) -> tuple[Path, str]:
    """The file ``rel`` under ``root`` and its media type; ReportNotFound if it is not a served
    file inside ``root``."""
    base = root.resolve()
    path = (base / rel).resolve()
    if base not in path.parents or not path.is_file():
        raise ReportNotFound(f"no report file {rel!r}")
    media = SERVED_SUFFIXES.get(path.suffix.lower())
    if media is None:
        raise ReportNotFound(f"{rel!r} is not a report file")
    return path, media
