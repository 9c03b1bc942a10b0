"""The one codec of drs-scan: msgpack maps carrying a schema name and version.

Wire format: a msgpack map ``{"_schema": <name>, "_v": <version>, <field>: <value>, ...}``.
numpy arrays travel as msgpack extension type 1 holding ``[dtype, shape, raw bytes]``.

Decoding is strict: unknown schema, wrong version, missing or unknown fields and wrong field
types raise :class:`~common.errors.DecodeError`. Services wrap decoding in
:class:`DecodeCounter`, which logs and counts failures so a malformed message never crashes
a service. Semantic checks (finite numbers, ranges) belong to the consumer.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import threading
import typing
from collections import Counter
from functools import cache
from typing import Any, TypeVar, cast

import msgpack
import numpy as np

from .errors import DecodeError, EncodeError
from .schemas import MESSAGE_TYPES

log = logging.getLogger(__name__)

T = TypeVar("T")
_EXT_NDARRAY = 1
_REGISTRY: dict[str, type] = {cls.SCHEMA: cls for cls in MESSAGE_TYPES}  # type: ignore[attr-defined]
_MAX_ARRAY_BYTES = 64 * 1024 * 1024


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        if arr.dtype.kind not in "biuf":
            raise EncodeError(f"cannot encode array of dtype {arr.dtype}")
        return msgpack.ExtType(
            _EXT_NDARRAY, msgpack.packb([arr.dtype.str, list(arr.shape), arr.tobytes()])
        )
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, tuple):
        return list(obj)
    raise EncodeError(f"cannot encode value of type {type(obj).__name__}")


def _ext_hook(code: int, data: bytes) -> Any:
    if code != _EXT_NDARRAY:
        raise DecodeError(f"unknown msgpack extension type {code}")
    try:
        dtype, shape, raw = msgpack.unpackb(data)
        dt = np.dtype(dtype)
        if dt.kind not in "biuf":
            raise DecodeError(f"array dtype {dtype!r} not allowed")
        count = int(np.prod(shape)) if shape else 1
        if len(raw) != count * dt.itemsize or len(raw) > _MAX_ARRAY_BYTES:
            raise DecodeError("array payload does not match its shape")
        return np.frombuffer(raw, dt).reshape(shape)
    except DecodeError:
        raise
    except Exception as exc:  # malformed extension body
        raise DecodeError(f"malformed array: {exc}") from exc


def encode(msg: Any) -> bytes:
    """Encode a message dataclass instance to bytes."""
    cls = type(msg)
    if getattr(cls, "SCHEMA", None) not in _REGISTRY:
        raise EncodeError(f"{cls.__name__} is not a registered message type")
    body: dict[str, Any] = {"_schema": cls.SCHEMA, "_v": cls.VERSION}
    for f in dataclasses.fields(msg):
        body[f.name] = getattr(msg, f.name)
    try:
        return msgpack.packb(body, default=_default, use_bin_type=True)
    except EncodeError:
        raise
    except Exception as exc:
        raise EncodeError(f"cannot encode {cls.__name__}: {exc}") from exc


@cache
def _hints(cls: Any) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _check(name: str, tp: Any, value: Any) -> Any:
    """Check (and lightly coerce) one field value against its annotation."""
    origin = typing.get_origin(tp)
    if tp is float:
        if not _is_number(value):
            raise DecodeError(f"field {name!r}: expected a number, got {type(value).__name__}")
        return float(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise DecodeError(f"field {name!r}: expected a bool, got {type(value).__name__}")
        return value
    if tp is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise DecodeError(f"field {name!r}: expected an integer, got {type(value).__name__}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise DecodeError(f"field {name!r}: expected a string, got {type(value).__name__}")
        return value
    if tp is bytes:
        if not isinstance(value, bytes):
            raise DecodeError(f"field {name!r}: expected bytes, got {type(value).__name__}")
        return value
    if tp is np.ndarray:
        if isinstance(value, list) and all(_is_number(v) for v in value):
            return np.asarray(value, dtype=np.float64)
        if not isinstance(value, np.ndarray):
            raise DecodeError(f"field {name!r}: expected an array, got {type(value).__name__}")
        return value
    if origin is list:
        (item_tp,) = typing.get_args(tp)
        if not isinstance(value, list):
            raise DecodeError(f"field {name!r}: expected a list, got {type(value).__name__}")
        return [_check(f"{name}[{i}]", item_tp, v) for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
            raise DecodeError(f"field {name!r}: expected a map with string keys")
        return value
    raise DecodeError(f"field {name!r}: unsupported annotation {tp!r}")


def from_fields(cls: type[T], body: dict[str, Any]) -> T:
    """Build ``cls`` from a field map, checking names and types (used by msgpack and JSON)."""
    hints = _hints(cast(Any, cls))
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = set(body) - set(fields)
    if unknown:
        raise DecodeError(f"{cls.__name__}: unknown field(s) {sorted(unknown)}")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        if name not in body:
            no_default = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
            if no_default:
                raise DecodeError(f"{cls.__name__}: missing field {name!r}")
            continue
        kwargs[name] = _check(name, hints[name], body[name])
    return cls(**kwargs)


def _unpack(payload: bytes) -> dict[str, Any]:
    try:
        body = msgpack.unpackb(payload, ext_hook=_ext_hook, raw=False, strict_map_key=True)
    except DecodeError:
        raise
    except Exception as exc:
        raise DecodeError(f"not a msgpack message: {exc}") from exc
    if not isinstance(body, dict):
        raise DecodeError(f"expected a msgpack map, got {type(body).__name__}")
    return body


def decode(payload: bytes | bytearray | memoryview, expected: type[T] | None = None) -> Any:
    """Decode bytes into a message; with ``expected``, also require that type."""
    body = _unpack(bytes(payload))
    schema = body.pop("_schema", None)
    version = body.pop("_v", None)
    cls = _REGISTRY.get(schema) if isinstance(schema, str) else None
    if cls is None:
        raise DecodeError(f"unknown schema {schema!r}")
    if version != cls.VERSION:  # type: ignore[attr-defined]
        raise DecodeError(f"{schema}: version {version!r} not supported (want {cls.VERSION})")  # type: ignore[attr-defined]
    if expected is not None and cls is not expected:
        raise DecodeError(f"expected {expected.SCHEMA}, got {schema}")  # type: ignore[attr-defined]
    return from_fields(cls, body)


def decode_text_or_msgpack(payload: bytes | bytearray | memoryview, expected: type[T]) -> T:
    """Decode ``expected`` from msgpack, or from JSON text (as typed by a person with any Zenoh
    client; a trailing newline, as ``zenoh put --line`` leaves, is accepted). JSON needs no
    ``_schema``; if present it must match."""
    raw = bytes(payload)
    text = raw.strip()
    if text.startswith(b"{"):
        try:
            body = json.loads(text.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DecodeError(f"invalid JSON: {exc}") from exc
        if not isinstance(body, dict):
            raise DecodeError("JSON payload must be an object")
        schema = body.pop("_schema", expected.SCHEMA)  # type: ignore[attr-defined]
        body.pop("_v", None)
        if schema != expected.SCHEMA:  # type: ignore[attr-defined]
            raise DecodeError(f"expected {expected.SCHEMA}, got {schema}")  # type: ignore[attr-defined]
        return from_fields(expected, body)
    return decode(raw, expected)


def to_jsonable(msg: Any) -> dict[str, Any]:
    """A JSON-friendly dict of a message (bytes shown by length, arrays as lists)."""
    out: dict[str, Any] = {"_schema": type(msg).SCHEMA}
    for f in dataclasses.fields(msg):
        v = getattr(msg, f.name)
        if isinstance(v, bytes):
            v = f"<{len(v)} bytes>"
        elif isinstance(v, np.ndarray):
            v = v.tolist()
        out[f.name] = v
    return out


class DecodeCounter:
    """Decodes with logging and counting instead of raising: a malformed message never crashes
    the caller. ``counts`` maps key expression → number of rejected payloads.

    It also counts the messages that never arrived: ``missed`` maps key expression → the gaps in
    the sequence numbers (``seq``) of what was decoded on it, per publisher (a message's
    ``source`` field where it has one). Wherever a message was lost (a full ring in the bus, an
    inbox, the network), the next one's ``seq`` shows it. A ``seq`` that does not go up (a
    duplicate, or a publisher that restarted from 0), or jumps by more than ``MAX_SEQ_GAP``
    (no stream loses that much without its receiver noticing otherwise: a corrupt or foreign
    sequence), is not a gap and restarts the count; a negative ``seq`` is ignored."""

    MAX_SEQ_GAP = 1_000_000

    def __init__(self, logger: logging.Logger | None = None) -> None:
        self.counts: Counter[str] = Counter()
        self.missed: Counter[str] = Counter()
        self._last_seq: dict[tuple[str, str], int] = {}
        self._log = logger or log
        self._lock = threading.Lock()

    @property
    def total(self) -> int:
        """Total number of rejected payloads."""
        return sum(self.counts.values())

    def reject(self, key: str, reason: str) -> None:
        """Count and log one rejected payload (rate-limited: first 10 per key, then every 100th)."""
        with self._lock:
            self.counts[key] += 1
            n = self.counts[key]
        if n <= 10 or n % 100 == 0:
            self._log.warning("rejected payload #%d on %s: %s", n, key, reason)

    def decode(self, key: str, payload: bytes, expected: type[T], *, text_ok: bool = False) -> T | None:
        """Decode ``payload`` received on ``key`` as ``expected``; None (logged, counted) if bad.
        A decoded message with a ``seq`` updates ``missed``."""
        try:
            msg = decode_text_or_msgpack(payload, expected) if text_ok else decode(payload, expected)
        except DecodeError as exc:
            self.reject(key, str(exc))
            return None
        self.track(key, msg)
        return msg

    def track(self, key: str, msg: Any) -> None:
        """Update ``missed`` with a message received on ``key`` and decoded elsewhere (messages
        without an integer ``seq`` are ignored)."""
        seq = getattr(msg, "seq", None)
        if not isinstance(seq, int) or seq < 0:
            return
        stream = (key, str(getattr(msg, "source", "")))
        with self._lock:
            last = self._last_seq.get(stream)
            if last is not None and 0 < seq - last - 1 <= self.MAX_SEQ_GAP:
                self.missed[key] += seq - last - 1
            self._last_seq[stream] = seq
