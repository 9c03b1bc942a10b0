"""A codec plug-in for the ``zenoh`` command-line client (package ``zenoh-cli``), registered in
pyproject.toml under the entry points ``zenoh_cli.codecs.encoders``/``decoders`` as ``drs``::

    zenoh put --encoder drs -k drs/servo/target -v '{"start": [300, 240], "end": [380, 240], "speed_mm_s": 5}'
    zenoh put --encoder drs -k drs/servo/target -v '{"polygon": [[380, 220], [400, 220], [400, 235]], "spacing_mm": 2}'
    zenoh put --encoder drs -k drs/robot/estop -v '{"engage": true, "reason": "test"}'
    zenoh get --encoder drs --decoder drs -s drs/robot/cmd/status -v '{}'
    zenoh subscribe --decoder drs -k 'drs/**'

``encode(key, value)`` turns JSON text into the msgpack message that belongs on ``key`` (the
message type comes from the key, or from a ``"_schema"`` field); targets also take the short
form (``start``/``end``/``id``), and on the target key a ``polygon`` (or ``"_schema":
"drs.AreaTarget"``) makes an area target (short form ``polygon``/``id``/``tissue``). Command
keys (``.../cmd/<name>``) take the request's ``args`` as the JSON object (or a full
``{"command", "args"}``). ``decode(key, payload)`` prints any drs message as one JSON line,
with images and long arrays summarised; a payload that is not a drs message is shown as JSON
text if it is, else as its size and the reason.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from common import codec
from common.errors import DecodeError, EncodeError
from common.schemas import (
    MESSAGE_TYPES,
    AreaPlan,
    EStop,
    Features,
    Height,
    Image,
    Request,
    RobotState,
    ServoStatus,
    SimTruth,
    Spectrum,
    Target,
    Twist,
)

KEY_TYPES: dict[str, type] = {
    "robot/state": RobotState,
    "camera/scene": Image,
    "camera/wrist": Image,
    "perception/features": Features,
    "perception/height": Height,
    "servo/target": Target,
    "servo/status": ServoStatus,
    "servo/plan": AreaPlan,
    "robot/cmd/twist": Twist,
    "robot/estop": EStop,
    "spectro/spectrum": Spectrum,
    "sim/truth": SimTruth,
}
"""Message type by key suffix (the prefix, ``drs`` by default, is ignored)."""

COMMAND_PARENTS = ("robot/cmd/", "spectro/cmd/", "servo/cmd/")
MAX_ARRAY = 16


def _suffix_type(key: str) -> type | None:
    for suffix, cls in KEY_TYPES.items():
        if key == suffix or key.endswith("/" + suffix):
            return cls
    return None


def _command_name(key: str) -> str | None:
    for parent in COMMAND_PARENTS:
        i = key.find(parent)
        if i >= 0 and (i == 0 or key[i - 1] == "/"):
            name = key[i + len(parent):]
            if name and "/" not in name and name != "twist":
                return name
    return None


def encode(key: str, value: str) -> bytes:
    """JSON text → the drs msgpack message for ``key`` (raises EncodeError with the reason)."""
    key, text = str(key), value.strip()
    if _suffix_type(key) is Target:
        from services.servo.target import parse_any

        try:
            return codec.encode(parse_any(text))
        except DecodeError as exc:
            raise EncodeError(f"{key}: {exc}") from exc
    try:
        body = json.loads(text) if text else {}
    except json.JSONDecodeError as exc:
        raise EncodeError(f"{key}: value is not JSON: {exc}") from exc
    if not isinstance(body, dict):
        raise EncodeError(f"{key}: value must be a JSON object")
    command = _command_name(key)
    if command is not None and "_schema" not in body:
        if not ("command" in body and set(body) <= {"command", "args"}):
            body = {"command": command, "args": body}
        cls: type | None = Request
    else:
        cls = _suffix_type(key)
    schema = body.pop("_schema", None)
    body.pop("_v", None)
    if schema is not None:
        cls = next((c for c in MESSAGE_TYPES if schema == c.SCHEMA), None)  # type: ignore[attr-defined]
        if cls is None:
            raise EncodeError(f"unknown schema {schema!r}")
    if cls is None:
        raise EncodeError(f"{key}: no drs message type for this key (add \"_schema\")")
    try:
        return codec.encode(codec.from_fields(cls, body))
    except DecodeError as exc:
        raise EncodeError(f"{key}: {exc}") from exc


def _summarise(value: Any) -> Any:
    if isinstance(value, np.ndarray) and value.size > MAX_ARRAY:
        return {"shape": list(value.shape), "min": float(value.min()), "max": float(value.max()),
                "mean": float(value.mean())}
    if isinstance(value, list) and len(value) > MAX_ARRAY and all(isinstance(v, int | float) for v in value):
        return _summarise(np.asarray(value, float))
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def summary(msg: Any) -> dict[str, Any]:
    """A JSON-friendly dict of a message: bytes as their length, long arrays as statistics."""
    out = codec.to_jsonable(msg)
    for name in list(out):
        if name != "_schema":
            out[name] = _summarise(getattr(msg, name))
            if isinstance(out[name], bytes):
                out[name] = f"<{len(out[name])} bytes>"
    return out


def decode(key: Any, payload: bytes) -> str:
    """Any drs payload → one JSON line (never raises)."""
    raw = bytes(payload)
    try:
        return json.dumps(summary(codec.decode(raw)), separators=(",", ":"))
    except DecodeError as exc:
        error = str(exc)
    try:
        return json.dumps(json.loads(raw.decode("utf-8")), separators=(",", ":"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        return json.dumps({"_undecodable": f"<{len(raw)} bytes>", "key": str(key), "error": error})
