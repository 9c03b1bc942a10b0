"""Crash-tolerant MCAP recordings that standard MCAP tools and Foxglove read.

:class:`McapLog` writes unchunked records and flushes after every message, so a process killed
with SIGKILL leaves a file whose every complete message is readable; :func:`read_messages`
reads such a cut-short file (no summary, no footer) up to its last complete record.
Messages are JSON with a JSON Schema per channel (``message_encoding="json"``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import struct
import typing
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

log = logging.getLogger(__name__)

_JSON_TYPES = {int: "integer", float: "number", str: "string", bool: "boolean"}


def json_schema_of(cls: type) -> dict[str, Any]:
    """A JSON Schema for a message dataclass (arrays and lists as arrays, bytes as base64)."""
    props: dict[str, Any] = {}
    for name, tp in typing.get_type_hints(cls).items():
        if name in ("SCHEMA", "VERSION"):
            continue
        origin = typing.get_origin(tp)
        if tp in _JSON_TYPES:
            props[name] = {"type": _JSON_TYPES[tp]}
        elif tp is bytes:
            props[name] = {"type": "string", "contentEncoding": "base64"}
        elif tp is np.ndarray or origin is list:
            props[name] = {"type": "array"}
        elif origin is dict:
            props[name] = {"type": "object"}
        else:
            props[name] = {}
    return {"type": "object", "title": getattr(cls, "SCHEMA", cls.__name__), "properties": props}


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, bytes):
        import base64

        return base64.b64encode(value).decode("ascii")
    return value


def message_json(msg: Any) -> bytes:
    """A message dataclass as compact JSON bytes (the recording's payload)."""
    body = {f.name: _jsonable(getattr(msg, f.name)) for f in dataclasses.fields(msg)}
    return json.dumps(body, separators=(",", ":"), allow_nan=True).encode()


class McapLog:
    """Append-only MCAP file: one channel per topic, each message flushed to disk at once.

    ``fsync=True`` also forces each message to stable storage (slower; survives power loss,
    not just a killed process).
    """

    def __init__(self, path: str | Path, *, profile: str = "drs", fsync: bool = False) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - lives as long as the log
        self._w = Writer(self._f, use_chunking=False, compression=CompressionType.NONE)
        self._w.start(profile=profile, library="drs-scan")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._fsync = fsync
        self.count = 0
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
        cid = self.channel(topic, schema_name, schema)
        self._w.add_message(cid, log_time=log_time_ns, data=data,
                            publish_time=log_time_ns if publish_time_ns is None else publish_time_ns,
                            sequence=self.count)
        self.count += 1
        self._flush()

    def write_message(self, topic: str, msg: Any, *, log_time_ns: int) -> None:
        """Write a drs message dataclass (its schema name and JSON Schema from its class)."""
        cls = type(msg)
        stamp = getattr(msg, "stamp_ns", None)
        self.write(topic, cls.SCHEMA, json_schema_of(cls), message_json(msg), log_time_ns=log_time_ns,
                   publish_time_ns=stamp if isinstance(stamp, int) and stamp > 0 else None)

    def close(self) -> None:
        """Write the summary and footer (a file that never gets here is still readable)."""
        if self._f.closed:
            return
        self._w.finish()
        self._f.close()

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


def read_messages(path: str | Path, topics: set[str] | None = None) -> Iterator[RecordedMessage]:
    """Every complete message of an MCAP file, in file order; a file cut short (killed writer)
    yields everything up to its last complete record."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        reader = StreamReader(f, skip_magic=False, emit_chunks=False)
        records = reader.records
        while True:
            try:
                rec = next(records)
            except StopIteration:
                return
            except (McapError, struct.error, EOFError, ValueError) as exc:
                log.info("%s ends early (%s): recovered what was complete", path, type(exc).__name__)
                return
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
