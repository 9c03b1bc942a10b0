"""The console's pure core: what the page shows (:class:`ConsoleState`), what it may send
(:func:`target_from_command`), who may send it (:class:`AccessPolicy`, :func:`origin_allowed`),
the e-stop release confirmation (:class:`ReleaseGate`), the e-stop timing
(:class:`EStopTimer`) and the log of every command (:class:`CommandLog`).

No bus, no web server, no threads of its own; the shell (:mod:`.service`, :mod:`.web`) feeds it.
Pixels are scene-image pixels ``(u, v)``; stamps are robot time (ns).
"""

from __future__ import annotations

import collections
import enum
import hmac
import json
import logging
import math
import secrets
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from common import codec
from common.errors import ConfigError, DecodeError, DrsError
from common.schemas import Features, RobotState, ServoStatus, Spectrum, Stage, Target

from .config import LOOPBACK_HOSTS, ConsoleConfig

log = logging.getLogger(__name__)

ACTIVE = (Stage.APPROACH, Stage.SCAN, Stage.RETRACT)


class CommandError(DrsError):
    """A command from the page was refused before it reached the bus (the message says why)."""


class CommandKind(enum.Enum):
    """What a page may ask for."""

    LINE = "line"  # send a target line (the same Target as ``drs line``)
    AREA = "area"  # send a region (the area target of ``drs area``, JSON short form)
    ABORT = "abort"  # abort the active line (servo retracts)
    ESTOP = "estop"  # engage the latched e-stop
    RELEASE_REQUEST = "release_request"  # first step of releasing the e-stop: get a nonce
    RELEASE_CONFIRM = "release_confirm"  # second step: confirm with that nonce


def command_kind(body: dict[str, Any]) -> CommandKind:
    """The kind of a page command (``{"type": ...}``); CommandError if unknown."""
    raw = body.get("type") if isinstance(body, dict) else None
    try:
        return CommandKind(raw)
    except ValueError:
        raise CommandError(f"unknown command type {raw!r}; known: {[k.value for k in CommandKind]}") from None


# --------------------------------------------------------------------------- access


class AccessPolicy:
    """The token rule: binding to a non-loopback address needs a token; with a token set,
    every request must carry it (compared in constant time)."""

    def __init__(self, host: str, token: str) -> None:
        if host not in LOOPBACK_HOSTS and not token:
            raise ConfigError(f"console: binding to {host!r} (not localhost) needs a token "
                              "(set token_file, or token)")
        self.token = token

    @property
    def required(self) -> bool:
        """True when requests must carry the token."""
        return bool(self.token)

    def allows(self, given: str | None) -> bool:
        """True if a request carrying ``given`` (None: none) may go on."""
        if not self.token:
            return True
        return given is not None and hmac.compare_digest(given.encode(), self.token.encode())


def origin_allowed(origin: str | None, host_header: str | None) -> bool:
    """A browser request's ``Origin`` must be the console's own page (``host:port`` equal to the
    ``Host`` it was sent to): another site open in the same browser must not drive the arm
    (cross-site WebSocket hijacking). No ``Origin`` (a non-browser client) is allowed."""
    if origin is None:
        return True
    if not host_header:
        return False
    return urlsplit(origin).netloc.lower() == host_header.lower()


# --------------------------------------------------------------------------- commands


def _pixel(name: str, value: Any) -> list[float]:
    if not isinstance(value, list | tuple) or len(value) != 2:
        raise CommandError(f"{name} must be [u, v] in scene pixels, got {value!r}")
    out = []
    for x in value:
        if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
            raise CommandError(f"{name} must be two finite numbers, got {value!r}")
        out.append(float(x))
    return out


def target_from_command(body: dict[str, Any], line_id: str) -> Target:
    """The :class:`Target` a page's line command asks for: ``start``/``end`` ``[u, v]`` (scene
    px), ``speed_mm_s``, ``tissue`` (the target's ``sample_id``; "" = the robot's sample) and an
    optional ``line_id`` (default ``line_id``). Only its form is checked here; servo checks its
    content (inside the image, length, speed limits) and refuses it on its status with the reason,
    as for ``drs line --no-check``."""
    fields = {"start_px": _pixel("start", body.get("start")), "end_px": _pixel("end", body.get("end")),
              "speed_mm_s": _number("speed_mm_s", body.get("speed_mm_s", 5.0)),
              "line_id": body.get("line_id") or line_id, "sample_id": body.get("tissue", "")}
    try:
        return codec.from_fields(Target, fields)
    except DecodeError as exc:
        raise CommandError(str(exc)) from exc


AREA_SCHEMA = "drs.AreaTarget"
"""The wire name of an area target (issue 24: ``common.schemas.AreaTarget``). The console sends
and reads it as its JSON short form, so it needs no class of its own for it."""


@dataclass
class AreaCommand:
    """A region to raster-scan: ``polygon_px`` (>= 3 vertices, scene px, not closed),
    ``spacing_mm`` (between rows on the tissue), ``speed_mm_s``, ``line_id``, ``sample_id``."""

    polygon_px: list[list[float]]
    spacing_mm: float
    speed_mm_s: float
    line_id: str
    sample_id: str

    def payload(self) -> bytes:
        """The JSON short form servo reads on ``keys.target`` (what ``zenoh put`` would send)."""
        return json.dumps({"polygon": self.polygon_px, "spacing_mm": self.spacing_mm, "speed_mm_s": self.speed_mm_s,
                           "id": self.line_id, "tissue": self.sample_id}).encode()


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise CommandError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def area_from_command(body: dict[str, Any], line_id: str) -> AreaCommand:
    """The area a page's region command asks for: ``polygon`` ``[[u, v], ...]`` (>= 3 vertices),
    ``spacing_mm``, ``speed_mm_s``, ``tissue`` and an optional ``line_id``. Only its form is
    checked here; servo checks the region (self-crossing, outside the image, too small or large)
    and refuses it on its status with the reason."""
    poly = body.get("polygon")
    if not isinstance(poly, list) or len(poly) < 3:
        raise CommandError(f"polygon must be a list of >= 3 [u, v] vertices, got {poly!r}")
    tissue = body.get("tissue", "")
    ident = body.get("line_id") or line_id
    if not isinstance(tissue, str) or not isinstance(ident, str):
        raise CommandError("tissue and line_id must be strings")
    return AreaCommand([_pixel(f"polygon[{i}]", p) for i, p in enumerate(poly)],
                       _number("spacing_mm", body.get("spacing_mm", 2.0)),
                       _number("speed_mm_s", body.get("speed_mm_s", 5.0)), ident, tissue)


def parse_area(payload: bytes) -> AreaCommand | None:
    """An area target seen on ``keys.target`` (JSON short or long form, or msgpack with the
    schema name), else None (not an area)."""
    text = payload.strip()
    if text.startswith(b"{"):
        try:
            body = json.loads(text.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            return None
    else:
        try:
            import msgpack

            body = msgpack.unpackb(payload, raw=False, strict_map_key=False)
        except Exception:  # noqa: BLE001 - not msgpack: not an area either (the caller counts it)
            return None
    if not isinstance(body, dict) or not (body.get("_schema") == AREA_SCHEMA or "polygon" in body
                                          or "polygon_px" in body):
        return None
    try:
        return area_from_command({"polygon": body.get("polygon", body.get("polygon_px")),
                                  "spacing_mm": body.get("spacing_mm", 2.0), "speed_mm_s": body.get("speed_mm_s", 5.0),
                                  "line_id": body.get("id", body.get("line_id", "")),
                                  "tissue": body.get("tissue", body.get("sample_id", ""))}, "")
    except CommandError:
        return None


class ReleaseGate:
    """Releasing a latched e-stop takes two steps: a request, which returns a one-time nonce,
    and a confirmation carrying it within ``confirm_s`` (wall). The page asks the person in a
    dialog between the two, so one stray click or key cannot release the arm."""

    def __init__(self, confirm_s: float, clock: Callable[[], float]) -> None:
        self.confirm_s = confirm_s
        self.clock = clock
        self._pending: dict[str, float] = {}

    def request(self) -> str:
        """A fresh nonce to confirm with."""
        now = self.clock()
        self._pending = {n: t for n, t in self._pending.items() if now - t <= self.confirm_s}
        nonce = secrets.token_hex(8)
        self._pending[nonce] = now
        return nonce

    def confirm(self, nonce: Any) -> None:
        """Consume ``nonce``; CommandError if it is unknown, used or expired."""
        if not isinstance(nonce, str) or nonce not in self._pending:
            raise CommandError("release not confirmed: no pending release request with this nonce")
        asked = self._pending.pop(nonce)
        if self.clock() - asked > self.confirm_s:
            raise CommandError(f"release not confirmed within {self.confirm_s:.0f} s: ask again")


@dataclass
class EStopTimer:
    """Robot time from an e-stop command's arrival at the console to the first robot state
    reporting the e-stop latched with the tip still (speed below ``still_speed_mm_s``).

    The arrival is stamped with the newest robot state seen then (robot_io publishes at
    >= 100 Hz, so this is at most one state period early: the figure errs long, never short)."""

    still_speed_mm_s: float
    arrival_ns: int | None = None
    still_ns: int | None = None

    def engage(self, arrival_ns: int | None) -> None:
        """An e-stop command arrived at robot time ``arrival_ns`` (None: no robot state yet)."""
        if arrival_ns is not None and (self.arrival_ns is None or self.still_ns is not None):
            self.arrival_ns, self.still_ns = arrival_ns, None

    def observe(self, rs: RobotState) -> float | None:
        """Feed a robot state; returns the delay (ms of robot time) when this one ends it."""
        if self.arrival_ns is None or self.still_ns is not None or rs.stamp_ns < self.arrival_ns:
            return None
        speed_mm_s = 1000.0 * float(np.linalg.norm(rs.tip_vel_m_s))
        if rs.estop and speed_mm_s < self.still_speed_mm_s:
            self.still_ns = rs.stamp_ns
            return self.delay_ms
        return None

    @property
    def delay_ms(self) -> float | None:
        """The last measured delay (ms, robot time), or None."""
        if self.arrival_ns is None or self.still_ns is None:
            return None
        return (self.still_ns - self.arrival_ns) / 1e6


class CommandLog:
    """Every command a page sent, with its origin (client address) and outcome: logged, kept
    (the newest ``keep``) for the page, and handed to ``sink`` as one JSON line (a file)."""

    def __init__(self, sink: Callable[[str], None] | None = None, keep: int = 50) -> None:
        self.sink = sink
        self.entries: collections.deque[dict[str, Any]] = collections.deque(maxlen=keep)
        self._lock = threading.Lock()

    def record(self, origin: str, kind: str, ok: bool, detail: str, wall_s: float,
               robot_ns: int | None, args: dict[str, Any] | None = None) -> dict[str, Any]:
        """Log one command; returns the entry."""
        entry = {"wall_s": round(wall_s, 3), "robot_ns": robot_ns, "origin": origin, "command": kind,
                 "ok": ok, "detail": detail, "args": args or {}}
        (log.info if ok else log.warning)("command %s from %s: %s%s", kind, origin, "ok" if ok else "refused: ",
                                          detail)
        with self._lock:
            self.entries.append(entry)
            if self.sink is not None:
                self.sink(json.dumps(entry, default=str))
        return entry

    def recent(self) -> list[dict[str, Any]]:
        """The kept entries, newest last."""
        with self._lock:
            return list(self.entries)


# --------------------------------------------------------------------------- state


def _decimated(points: collections.deque, most: int) -> list[list[float]]:
    """At most about ``most`` of ``points`` (evenly taken, the newest always in), as lists."""
    items = list(points)
    step = max(1, math.ceil(len(items) / most))
    out = items[::step]
    if items and out[-1] is not items[-1]:
        out.append(items[-1])
    return [list(p) for p in out]


def rejection_reason(st: ServoStatus, line_id: str) -> str | None:
    """Why servo refused ``line_id``, if ``st`` says it did (its ``refusal`` and
    ``refused_line_id``; the reason shown is servo's text, with the refusal's name)."""
    if not st.refuses(line_id):
        return None
    prefix = f"target {line_id!r} rejected: "
    text = st.reason[len(prefix):] if st.reason.startswith(prefix) else st.reason
    return f"{text} ({st.refusal})"


@dataclass
class LineRecord:
    """A line the console saw sent (by a page or anyone else) and what became of it."""

    line_id: str
    start_px: list[float]
    end_px: list[float]
    speed_mm_s: float
    sample_id: str
    state: str = "sent"  # sent, refused, or a servo stage
    reason: str = ""
    progress: float = 0.0
    from_console: bool = False
    polygon_px: list[list[float]] | None = None  # an area target's region


@dataclass
class ConsoleState:
    """Everything the page shows, fed by the shell from the bus (thread-safe)."""

    cfg: ConsoleConfig
    robot: RobotState | None = None
    servo: ServoStatus | None = None
    features: Features | None = None
    spectrum: Spectrum | None = None
    alive: list[str] = field(default_factory=list)
    lines: collections.OrderedDict[str, LineRecord] = field(default_factory=collections.OrderedDict)
    planned: str = ""  # line id of the path drawn as planned
    track: collections.deque[tuple[float, float]] = field(default_factory=collections.deque)
    intensity: collections.deque[tuple[float, float]] = field(default_factory=collections.deque)
    spots: collections.deque[tuple[float, float, float]] = field(default_factory=collections.deque)
    """The map: (u, v, intensity) of each spectrum of the planned line or area, at the light
    centre (where the probe measures) of the newest valid features."""
    estop_timer: EStopTimer | None = None
    estop_delays_ms: list[float] = field(default_factory=list)
    notice: str = ""
    """servo's newest refusal of any target (its reason text): the page shows it for a
    line it sent that no refusal names (one whose id servo could not read)."""
    notices: int = 0

    def __post_init__(self) -> None:
        self._lock = threading.Lock()
        self._rejected = 0
        self.track = collections.deque(maxlen=self.cfg.track_max_points)
        self.intensity = collections.deque(maxlen=self.cfg.intensity_max_points)
        self.spots = collections.deque(maxlen=self.cfg.track_max_points)
        self.estop_timer = EStopTimer(self.cfg.still_speed_mm_s)

    # ------------------------------------------------------------------ feeds

    def robot_stamp_ns(self) -> int | None:
        """The newest robot time seen (None before the first robot state)."""
        rs = self.robot
        return rs.stamp_ns if rs is not None else None

    def on_robot_state(self, rs: RobotState) -> None:
        with self._lock:
            self.robot = rs  # one delivery thread, in order: a stamp going back is a restarted robot clock
            assert self.estop_timer is not None
            delay = self.estop_timer.observe(rs)
            if delay is not None:
                self.estop_delays_ms.append(delay)
                log.info("e-stop: arm still %.1f ms (robot time) after the command reached the console", delay)

    def on_estop_command(self) -> None:
        """An e-stop command arrived (start the timing at the newest robot time)."""
        with self._lock:
            assert self.estop_timer is not None
            self.estop_timer.engage(self.robot_stamp_ns())

    def on_target(self, t: Target | AreaCommand, from_console: bool = False) -> None:
        """A target seen on the bus (or just sent): the new planned path."""
        with self._lock:
            rec = self.lines.get(t.line_id)
            if rec is None:
                if isinstance(t, Target):
                    rec = LineRecord(t.line_id, list(t.start_px), list(t.end_px), t.speed_mm_s, t.sample_id)
                else:
                    rec = LineRecord(t.line_id, t.polygon_px[0], t.polygon_px[-1], t.speed_mm_s, t.sample_id,
                                     polygon_px=t.polygon_px)
                self.lines[t.line_id] = rec
                while len(self.lines) > 50:
                    self.lines.popitem(last=False)
            rec.from_console = rec.from_console or from_console
            if self.planned != t.line_id:
                self.planned = t.line_id
                self.track.clear()
                self.spots.clear()

    def on_servo_status(self, st: ServoStatus) -> None:
        with self._lock:
            self.servo = st
            if st.rejected != self._rejected and st.refusal:
                self.notice, self.notices = st.reason, self.notices + 1  # servo counts its refusals
            self._rejected = st.rejected
            for rec in self.lines.values():
                why = rejection_reason(st, rec.line_id)
                if why is not None and rec.state == "sent":
                    rec.state, rec.reason = "refused", why
            current = self.lines.get(st.line_id)
            if current is not None and current.state != "refused":
                current.state, current.reason, current.progress = st.stage, st.reason, st.progress

    def on_features(self, f: Features) -> None:
        with self._lock:
            self.features = f
            st = self.servo
            if (f.tip_valid and st is not None and st.stage in ACTIVE and st.line_id == self.planned
                    and not f.predicted):
                self.track.append((round(f.tip_px[0], 1), round(f.tip_px[1], 1)))

    def on_spectrum(self, s: Spectrum) -> None:
        with self._lock:
            self.spectrum = s
            if math.isfinite(s.intensity):
                self.intensity.append((round(s.stamp_ns / 1e9, 3), round(float(s.intensity), 5)))
                f = self.features
                if s.line_id and s.line_id == self.planned and f is not None and f.light_valid:
                    self.spots.append((round(f.light_px[0], 1), round(f.light_px[1], 1), round(float(s.intensity), 5)))

    def set_alive(self, services: list[str]) -> None:
        with self._lock:
            self.alive = sorted(services)

    # ------------------------------------------------------------------ views

    def overlay(self) -> dict[str, Any]:
        """The features drawn over a video frame (sent with each frame)."""
        f = self.features
        if f is None:
            return {}
        return {"tip": [round(x, 1) for x in f.tip_px], "tip_valid": f.tip_valid,
                "light": [round(x, 1) for x in f.light_px], "light_valid": f.light_valid, "stamp_ns": f.stamp_ns}

    def snapshot(self) -> dict[str, Any]:
        """The page's view of the system, as JSON-able data."""
        with self._lock:
            return {
                "robot": self._robot_view(),
                "servo": codec.to_jsonable(self.servo) if self.servo is not None else None,
                "alive": list(self.alive),
                "planned": self._line_view(self.lines.get(self.planned)),
                "lines": [self._line_view(r) for r in list(self.lines.values())[-10:]],
                "track": _decimated(self.track, 600),
                "spots": _decimated(self.spots, 1500),
                "spectrum": self._spectrum_view(),
                "intensity": [list(p) for p in self.intensity],
                "estop_delay_ms": self.estop_delays_ms[-1] if self.estop_delays_ms else None,
                "estop_delays_ms": list(self.estop_delays_ms[-20:]),
                "notice": {"text": self.notice, "n": self.notices},
            }

    def _robot_view(self) -> dict[str, Any] | None:
        rs = self.robot
        if rs is None:
            return None
        return {"stamp_ns": rs.stamp_ns, "mode": rs.mode, "estop": rs.estop, "faults": list(rs.faults),
                "tip_pos_m": [round(x, 5) for x in rs.tip_pos_m], "force_n": round(rs.ext_force_n, 3),
                "speed_mm_s": round(1000.0 * float(np.linalg.norm(rs.tip_vel_m_s)), 3), "sample_id": rs.sample_id}

    @staticmethod
    def _line_view(rec: LineRecord | None) -> dict[str, Any] | None:
        if rec is None:
            return None
        return {"line_id": rec.line_id, "start": rec.start_px, "end": rec.end_px, "speed_mm_s": rec.speed_mm_s,
                "tissue": rec.sample_id, "state": rec.state, "reason": rec.reason,
                "progress": round(rec.progress, 4), "from_console": rec.from_console, "polygon": rec.polygon_px}

    def _spectrum_view(self) -> dict[str, Any] | None:
        s = self.spectrum
        if s is None:
            return None
        wl, mu = np.asarray(s.wavelength_nm, float), np.asarray(s.mu_drs, float)
        step = max(1, math.ceil(len(wl) / self.cfg.spectrum_max_points))
        return {"stamp_ns": s.stamp_ns, "line_id": s.line_id, "stage": s.stage, "intensity": float(s.intensity),
                "wavelength_nm": [round(float(x), 2) for x in wl[::step]],
                "mu_drs": [round(float(x), 5) if math.isfinite(x) else None for x in mu[::step]],
                "saturated": s.saturated}
