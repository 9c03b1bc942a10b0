"""Targets on ``keys.target``: parsing (msgpack or JSON, long or short form) and validation of
lines; area targets (:class:`~common.schemas.AreaTarget`) share the key and are told apart by
their schema name (:func:`parse_any`; their content checks are in :mod:`services.servo.area`).

Accepted payloads:
- a msgpack :class:`~common.schemas.Target` (as ``drs line`` and ``zenoh put --encoder drs`` send);
- JSON text, optionally with a trailing newline (``zenoh put --line`` leaves one), either the long
  form ``{"start_px": [u, v], "end_px": [u, v], "speed_mm_s": 5, "line_id": "a"}`` or the short
  form ``{"start": [u, v], "end": [u, v], "speed_mm_s": 5, "id": "a"}``.

Parsing errors raise :class:`DecodeError`; a well-formed target whose content is unacceptable
(outside the 640×480 image, zero length, NaN/inf, speed out of limits, bad id) raises
:class:`ValidationError`. The message of either is the reason servo reports on its status.
"""

from __future__ import annotations

import json
import math
from typing import Any

from common import codec
from common.errors import DecodeError, ValidationError
from common.schemas import AreaTarget, Target

from .config import IMAGE_HEIGHT_PX, IMAGE_WIDTH_PX, TargetLimits

SHORT_ALIASES = {"start": "start_px", "end": "end_px", "id": "line_id"}
AREA_ALIASES = {"polygon": "polygon_px", "id": "line_id", "tissue": "sample_id"}


def parse_any(payload: bytes | bytearray | memoryview | str) -> Target | AreaTarget:
    """Decode a line or an area target: msgpack by its schema name; JSON as an area when it
    says ``"_schema": "drs.AreaTarget"`` or has a ``polygon``/``polygon_px`` field (short form:
    ``polygon``, ``id``, ``tissue``), else as a line (:func:`parse_target`)."""
    raw = payload.encode("utf-8") if isinstance(payload, str) else bytes(payload)
    text = raw.strip()
    if not text:
        raise DecodeError("empty target payload")
    if not text.startswith(b"{"):
        msg = codec.decode(raw)
        if not isinstance(msg, Target | AreaTarget):
            raise DecodeError(f"expected {Target.SCHEMA} or {AreaTarget.SCHEMA}, got {type(msg).__name__}")
        return msg
    try:
        body = json.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DecodeError(f"invalid JSON: {exc}") from exc
    if not isinstance(body, dict):
        raise DecodeError("JSON target must be an object")
    if body.get("_schema") == AreaTarget.SCHEMA or "polygon" in body or "polygon_px" in body:
        return codec.from_fields(AreaTarget, _aliased(body, AreaTarget.SCHEMA, AREA_ALIASES))
    return codec.from_fields(Target, _long_form(body))


def parse_target(payload: bytes | bytearray | memoryview | str) -> Target:
    """Decode a line target payload (see module doc); DecodeError with a reason if it is
    malformed or not a line."""
    t = parse_any(payload)
    if not isinstance(t, Target):
        raise DecodeError(f"expected {Target.SCHEMA}, got {AreaTarget.SCHEMA}")
    return t


def _long_form(body: dict[str, Any]) -> dict[str, Any]:
    return _aliased(body, Target.SCHEMA, SHORT_ALIASES)


def _aliased(body: dict[str, Any], expected: str, aliases: dict[str, str]) -> dict[str, Any]:
    out = dict(body)
    schema = out.pop("_schema", expected)
    out.pop("_v", None)
    if schema != expected:
        raise DecodeError(f"expected {expected}, got {schema}")
    for short, long in aliases.items():
        if short in out:
            if long in out:
                raise DecodeError(f"both {short!r} and {long!r} given")
            out[long] = out.pop(short)
    return out


def _point(name: str, p: list[float]) -> tuple[float, float]:
    if len(p) != 2:
        raise ValidationError(f"{name} must be [u, v], got {len(p)} numbers")
    u, v = p
    if not (math.isfinite(u) and math.isfinite(v)):
        raise ValidationError(f"{name} is not finite: {p}")
    if not (0.0 <= u < IMAGE_WIDTH_PX and 0.0 <= v < IMAGE_HEIGHT_PX):
        raise ValidationError(f"{name} {p} is outside the {IMAGE_WIDTH_PX}x{IMAGE_HEIGHT_PX} image")
    return float(u), float(v)


def _ident(name: str, value: str, limits: TargetLimits) -> None:
    if len(value) > limits.max_id_len:
        raise ValidationError(f"{name} longer than {limits.max_id_len} characters")
    if not value.isprintable():
        raise ValidationError(f"{name} has non-printable characters")


def validate_target(t: Target, limits: TargetLimits) -> Target:
    """Check a decoded target's content; return it unchanged or raise ValidationError."""
    (u0, v0), (u1, v1) = _point("start", t.start_px), _point("end", t.end_px)
    length = math.hypot(u1 - u0, v1 - v0)
    if length < limits.min_length_px:
        raise ValidationError(f"line is {length:.1f} px long (minimum {limits.min_length_px} px)")
    if not math.isfinite(t.speed_mm_s):
        raise ValidationError(f"speed_mm_s is not finite: {t.speed_mm_s}")
    if not limits.min_speed_mm_s <= t.speed_mm_s <= limits.max_speed_mm_s:
        raise ValidationError(f"speed_mm_s {t.speed_mm_s} outside [{limits.min_speed_mm_s}, "
                              f"{limits.max_speed_mm_s}]")
    _ident("line_id", t.line_id, limits)
    _ident("sample_id", t.sample_id, limits)
    return t


def read_target(payload: bytes | str, limits: TargetLimits) -> Target:
    """:func:`parse_target` then :func:`validate_target`."""
    return validate_target(parse_target(payload), limits)
