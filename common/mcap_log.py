"""Crash-tolerant MCAP recordings that standard MCAP tools and Foxglove read.

:class:`McapLog` writes unchunked records and flushes after every message, so a process killed
with SIGKILL leaves a file whose every complete message is readable; :func:`read_messages`
reads such a cut-short file (no summary, no footer) up to its last complete record.
Messages are JSON with a JSON Schema per channel (``message_encoding="json"``).
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import math
import os
import struct
import typing
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from .errors import DrsError

log = logging.getLogger(__name__)

class McapLogError(DrsError):
    """A recording could not be created, written or read."""


def _json_type(tp: Any) -> dict[str, Any]:
    origin = typing.get_origin(tp)
    if tp is bool:
        return {"type": "boolean"}
    if tp is int:
        return {"type": "integer"}
    if tp is float:
        return {"type": ["number", "null"]}
    if tp is str:
        return {"type": "string"}
    if tp is bytes:
        return {"type": "string", "contentEncoding": "base64"}
    if tp is np.ndarray:
        return {"type": "array", "items": {"type": ["number", "null"]}}
    if origin is list:
        (item,) = typing.get_args(tp)
        return {"type": "array", "items": _json_type(item)}
    if origin is dict:
        return {"type": "object"}
    raise McapLogError(f"no JSON schema type for {tp!r}")


def json_schema_of(cls: type) -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of a message dataclass: its fields and their types
    (non-finite floats are written as null)."""
    hints = typing.get_type_hints(cls)
    fields = dataclasses.fields(cls)  # type: ignore[arg-type]
    required = [f.name for f in fields
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": getattr(cls, "SCHEMA", cls.__name__),
        "description": (cls.__doc__ or "").strip().split("\n\n")[0],
        "type": "object",
        "properties": {f.name: _json_type(hints[f.name]) for f in fields},
        "required": required,
    }


_SCHEMAS: dict[type, dict[str, Any]] = {}


def _schema_of(cls: type) -> dict[str, Any]:
    """:func:`json_schema_of`, computed once per class (the recorder writes hundreds of messages a
    second; building the schema from the type hints each time took a third of its CPU)."""
    if cls not in _SCHEMAS:
        _SCHEMAS[cls] = json_schema_of(cls)
    return _SCHEMAS[cls]


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, bytes):
        import base64

        return base64.b64encode(value).decode("ascii")
    return value


def _finite(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, list):
        return [_finite(v) for v in value]
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    return value


def dumps_json(body: dict[str, Any], *, strict: bool = False) -> bytes:
    """Compact standard JSON. JSON has no NaN or infinity: they become null, or with
    ``strict`` the body is refused (McapLogError)."""
    try:
        return json.dumps(body, separators=(",", ":"), allow_nan=False).encode()
    except ValueError as exc:
        if strict:
            raise McapLogError(f"message cannot be written as JSON: {exc}") from exc
        return json.dumps(_finite(body), separators=(",", ":"), allow_nan=False).encode()


def message_json(msg: Any) -> bytes:
    """A message dataclass as compact JSON bytes (the recording's payload)."""
    return dumps_json({f.name: _jsonable(getattr(msg, f.name)) for f in dataclasses.fields(msg)})


class McapLog:
    """Append-only MCAP file: one channel per topic, each message flushed to disk at once.

    ``fsync=True`` also forces each message to stable storage (slower; survives power loss,
    not just a killed process).
    """

    def __init__(self, path: str | Path, *, profile: str = "drs", library: str = "drs-scan", fsync: bool = False,
                 metadata: dict[str, str] | None = None, exclusive: bool = False) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._f: IO[bytes] = open(self.path, "xb" if exclusive else "wb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise McapLogError(f"cannot create recording {self.path}: {exc}") from exc
        self._w = Writer(self._f, use_chunking=False, compression=CompressionType.NONE)
        self._w.start(profile=profile, library=library)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._fsync = fsync
        self.count = 0
        if metadata:
            self.add_metadata("session", metadata)
        self._flush()

    def _flush(self) -> None:
        self._f.flush()
        if self._fsync:
            os.fsync(self._f.fileno())

    def channel(self, topic: str, schema_name: str, schema: dict[str, Any]) -> int:
        """The channel id of ``topic`` (declared with its JSON Schema on first use)."""
        if topic not in self._channels:
            if schema_name not in self._schemas:
                self._schemas[schema_name] = self._w.register_schema(
                    name=schema_name, encoding="jsonschema", data=json.dumps(schema).encode())
            self._channels[topic] = self._w.register_channel(
                topic=topic, message_encoding="json", schema_id=self._schemas[schema_name])
        return self._channels[topic]

    def write(self, topic: str, schema_name: str, schema: dict[str, Any], data: bytes, *,
              log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Write one JSON message and flush it (write before acknowledge)."""
        if self._f.closed:
            raise McapLogError(f"recording {self.path} is closed")
        cid = self.channel(topic, schema_name, schema)
        try:
            self._w.add_message(cid, log_time=max(log_time_ns, 0), data=data,
                                publish_time=max(log_time_ns if publish_time_ns is None else publish_time_ns, 0),
                                sequence=self.count)
            self._flush()
        except OSError as exc:
            raise McapLogError(f"cannot write to {self.path}: {exc}") from exc
        self.count += 1

    def write_message(self, topic: str, msg: Any, *, log_time_ns: int) -> None:
        """Write a drs message dataclass (its schema name and JSON Schema from its class)."""
        cls = type(msg)
        stamp = getattr(msg, "stamp_ns", None)
        self.write(topic, cls.SCHEMA, _schema_of(cls), message_json(msg), log_time_ns=log_time_ns,
                   publish_time_ns=stamp if isinstance(stamp, int) and stamp > 0 else None)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Write one MCAP metadata record ``name`` (string → string) and flush it."""
        if self._f.closed:
            raise McapLogError(f"recording {self.path} is closed")
        try:
            self._w.add_metadata(name, {str(k): str(v) for k, v in data.items()})
            self._flush()
        except OSError as exc:
            raise McapLogError(f"cannot write to {self.path}: {exc}") from exc

    def close(self) -> None:
        """Write the summary and footer (a file that never gets here is still readable)."""
        if self._f.closed:
            return
        try:
            self._w.finish()
            self._flush()
        finally:
            self._f.close()

    @property
    def closed(self) -> bool:
        """True once :meth:`close` ran."""
        return self._f.closed

    def __enter__(self) -> McapLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class RecordedMessage:
    """One message read back from a recording."""

    topic: str
    schema_name: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes

    def json(self) -> Any:
        """The payload parsed as JSON."""
        return json.loads(self.data)


_MAGIC = b"\x89MCAP0\r\n"


def complete_prefix(data: bytes) -> tuple[int, bool]:
    """Length of the prefix of ``data`` made of whole MCAP records, and whether the file ends
    properly (footer and closing magic). Raises McapLogError if it is not MCAP at all."""
    if not data.startswith(_MAGIC):
        raise McapLogError("not an MCAP file (bad magic)")
    pos = len(_MAGIC)
    while pos + 9 <= len(data):
        opcode = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        end = pos + 9 + length
        if end > len(data):
            break
        pos = end
        if opcode == Opcode.FOOTER:
            return (pos + len(_MAGIC), True) if data[pos:pos + len(_MAGIC)] == _MAGIC else (pos, False)
    return pos, False


def read_records(path: str | Path) -> tuple[list[Any], bool]:
    """Every complete record of an MCAP file and whether the file ended cleanly; a file cut
    short (killed writer) gives every record up to its last complete one."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise McapLogError(f"cannot read {p}: {exc}") from exc
    end, complete = complete_prefix(data)
    records: list[Any] = []
    try:
        records.extend(StreamReader(io.BytesIO(data[:end]), skip_magic=False).records)
    except EndOfFile:
        if complete:
            raise
    except (McapError, struct.error) as exc:
        raise McapLogError(f"corrupt MCAP record in {p}: {exc}") from exc
    return records, complete


def read_messages(path: str | Path, topics: set[str] | None = None) -> Iterator[RecordedMessage]:
    """Every complete message of an MCAP file, in file order (see :func:`read_records`)."""
    records, _ = read_records(path)
    return messages_of(records, topics)


def messages_of(records: list[Any], topics: set[str] | None = None) -> Iterator[RecordedMessage]:
    """The messages among ``records`` (from :func:`read_records`), in file order; only those
    on ``topics`` if given."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    for rec in records:
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            channels[rec.id] = rec
        elif isinstance(rec, Message):
            ch = channels.get(rec.channel_id)
            if ch is None or (topics is not None and ch.topic not in topics):
                continue
            sc = schemas.get(ch.schema_id)
            yield RecordedMessage(ch.topic, sc.name if sc else "", rec.log_time, rec.publish_time, rec.data)


def read_metadata(records: list[Any]) -> dict[str, dict[str, str]]:
    """The metadata records (name → mapping) among ``records``."""
    return {rec.name: dict(rec.metadata) for rec in records if isinstance(rec, Metadata)}
