"""Typed configuration of the console service (defaults mirrored in ``deploy/console.yaml``).

Units are in the field names; times are wall time unless a name says robot time.
"""

from __future__ import annotations

from dataclasses import dataclass, field

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
"""Bind addresses that need no token."""


@dataclass
class VideoConfig:
    """How camera frames go to the pages: JPEG over a WebSocket, at most ``*_max_fps`` (wall),
    each page holding at most ``max_in_flight`` frames it has not drawn yet (latest wins)."""

    scene_max_fps: float = 30.0
    wrist_max_fps: float = 10.0
    jpeg_quality: int = 80
    max_in_flight: int = 2


@dataclass
class ConsoleConfig:
    """Everything the console needs.

    ``host``/``port``: where the page is served. Binding to anything but a loopback address
    needs a token (``token`` or, better, ``token_file``: a file holding it, so it never shows
    in a process list); with a token every request must carry it. ``reports_dir``: where past
    sessions' reports are looked for (``report.md`` files, ``""`` = none). ``command_log``: a
    JSON-lines file every page command is appended to (``""`` = the service log only).
    """

    host: str = "127.0.0.1"
    port: int = 8470
    token: str = ""
    token_file: str = ""
    reports_dir: str = "runs"
    command_log: str = ""
    state_hz: float = 10.0
    """How often the state (stage, progress, liveliness, spectrum, paths) is pushed to a page."""
    track_max_points: int = 3000
    """Tip positions (px) kept for the travelled path of the current line."""
    intensity_max_points: int = 600
    """Spectrum intensities kept for the intensity-over-time plot."""
    spectrum_max_points: int = 160
    """A spectrum is decimated to at most this many points for the page."""
    release_confirm_s: float = 20.0
    """How long a request to release the e-stop waits for its confirmation (wall)."""
    still_speed_mm_s: float = 0.5
    """Tip speed under which the arm counts as still (the e-stop timing)."""
    video: VideoConfig = field(default_factory=VideoConfig)
    tissues: list[str] = field(default_factory=lambda: ["", "liver_phantom", "stomach_phantom", "rump_steak",
                                                          "lamb_liver"])
    """Choices of the page's tissue field (the target's ``sample_id``; "" = the robot's sample)."""
