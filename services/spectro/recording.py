"""Crash-safe session recordings (MCAP) and a reader that tolerates a file cut short.

Format: standard MCAP, **unchunked**, messages JSON-encoded (``message_encoding = "json"``) with
a JSON Schema per channel (``schema encoding = "jsonschema"``), so ``mcap info``, ``mcap cat``
and Foxglove read it. ``log_time`` and ``publish_time`` are the robot stamp (ns).

Channels:

| topic | schema | content |
|---|---|---|
| ``/spectro/spectrum`` | ``drs.Spectrum`` | every calibrated spectrum with its context (stage, line, tip, sample) |
| ``/spectro/reference`` | ``drs.spectro.Reference`` | dark/white references in use (at start, on each calibration) |
| ``/spectro/raw`` | ``drs.spectro.Raw`` | raw counts of each exposure (optional) |

Crash safety ("write before acknowledge"): each message is written as one record and flushed to
the OS before the service publishes the spectrum, so a SIGKILL loses at most the sample in
flight (``fsync`` also covers power loss). The summary/footer is only written on a clean close;
:func:`read_recording` reads every complete record of a file that lacks them or ends mid-record.
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import os
import struct
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from common.codec import from_fields
from common.errors import DecodeError, DrsError
from common.schemas import Spectrum

from .calibration import Reference

log = logging.getLogger(__name__)

TOPIC_SPECTRUM = "/spectro/spectrum"
TOPIC_REFERENCE = "/spectro/reference"
TOPIC_RAW = "/spectro/raw"
SCHEMA_REFERENCE = "drs.spectro.Reference"
SCHEMA_RAW = "drs.spectro.Raw"
_MAGIC = b"\x89MCAP0\r\n"
_LIBRARY = "drs-scan spectro"


class RecordingError(DrsError):
    """A recording could not be written or is not an MCAP file."""


# --------------------------------------------------------------------------- JSON schemas


def _json_type(tp: Any) -> dict[str, Any]:
    origin = typing.get_origin(tp)
    if tp is bool:
        return {"type": "boolean"}
    if tp is int:
        return {"type": "integer"}
    if tp is float:
        return {"type": "number"}
    if tp is str:
        return {"type": "string"}
    if tp is np.ndarray:
        return {"type": "array", "items": {"type": "number"}}
    if origin is list:
        (item,) = typing.get_args(tp)
        return {"type": "array", "items": _json_type(item)}
    if origin is dict:
        return {"type": "object"}
    raise RecordingError(f"no JSON schema type for {tp!r}")


def json_schema_of(cls: type) -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of a message dataclass: its fields and their types."""
    hints = typing.get_type_hints(cls)
    fields = dataclasses.fields(cls)  # type: ignore[arg-type]
    props = {f.name: _json_type(hints[f.name]) for f in fields}
    required = [f.name for f in fields
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": getattr(cls, "SCHEMA", cls.__name__),
        "description": (cls.__doc__ or "").strip().split("\n\n")[0],
        "type": "object",
        "properties": props,
        "required": required,
    }


_REFERENCE_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": SCHEMA_REFERENCE,
    "description": "A dark or white reference in use: mean raw counts per pixel and how it was taken.",
    "type": "object",
    "properties": {
        "kind": {"type": "string", "enum": ["dark", "white"]},
        "counts": {"type": "array", "items": {"type": "number"}},
        "wavelength_nm": {"type": "array", "items": {"type": "number"}},
        "integration_time_us": {"type": "integer"},
        "device": {"type": "string"},
        "averages": {"type": "integer"},
        "peak_counts": {"type": "number"},
        "stamp_ns": {"type": "integer"},
        "taken_utc": {"type": "string"},
        "note": {"type": "string"},
    },
    "required": ["kind", "counts", "wavelength_nm", "integration_time_us", "device"],
}

_RAW_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": SCHEMA_RAW,
    "description": "Raw counts of one exposure (before dark/white correction).",
    "type": "object",
    "properties": {
        "stamp_ns": {"type": "integer"},
        "seq": {"type": "integer"},
        "counts": {"type": "array", "items": {"type": "number"}},
        "integration_time_us": {"type": "integer"},
    },
    "required": ["stamp_ns", "seq", "counts", "integration_time_us"],
}


def _rounded(arr: np.ndarray, decimals: int) -> list[float]:
    return np.round(np.asarray(arr, dtype=np.float64), decimals).tolist()


def spectrum_to_json(spec: Spectrum) -> dict[str, Any]:
    """The JSON body of a spectrum (wavelengths to 0.1 pm, ``mu_drs`` to 1e-7)."""
    body: dict[str, Any] = {}
    for f in dataclasses.fields(spec):
        v = getattr(spec, f.name)
        if f.name == "wavelength_nm":
            v = _rounded(v, 4)
        elif f.name == "mu_drs":
            v = _rounded(v, 7)
        elif isinstance(v, np.ndarray):
            v = v.tolist()
        elif isinstance(v, np.generic):
            v = v.item()
        body[f.name] = v
    return body


def reference_to_json(ref: Reference) -> dict[str, Any]:
    """The JSON body of a reference."""
    body = ref.meta()
    body.pop("pixels", None)
    body["counts"] = _rounded(ref.counts, 3)
    body["wavelength_nm"] = _rounded(ref.wavelength_nm, 4)
    return body


def reference_from_json(body: dict[str, Any]) -> Reference:
    """Rebuild a :class:`Reference` from its JSON body."""
    return Reference(
        kind=str(body["kind"]), counts=np.asarray(body["counts"], dtype=np.float64),
        wavelength_nm=np.asarray(body["wavelength_nm"], dtype=np.float64),
        integration_time_us=int(body["integration_time_us"]), device=str(body["device"]),
        averages=int(body.get("averages", 0)), peak_counts=float(body.get("peak_counts", 0.0)),
        stamp_ns=int(body.get("stamp_ns", 0)), taken_utc=str(body.get("taken_utc", "")),
        note=str(body.get("note", "")),
    )


def _dumps(body: dict[str, Any]) -> bytes:
    try:
        return json.dumps(body, separators=(",", ":"), allow_nan=False).encode("utf-8")
    except ValueError as exc:
        raise RecordingError(f"message cannot be written as JSON: {exc}") from exc


# --------------------------------------------------------------------------- writer


class SessionRecorder:
    """Writes one session file. Every ``write_*`` call has reached the OS when it returns.

    ``metadata`` (str → str) goes into an MCAP metadata record named ``session``.
    """

    def __init__(self, path: str | Path, *, fsync: bool = False, metadata: dict[str, str] | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fsync = fsync
        try:
            self._file: IO[bytes] = open(self.path, "xb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise RecordingError(f"cannot create recording {self.path}: {exc}") from exc
        self._writer = Writer(self._file, use_chunking=False, compression=CompressionType.NONE)
        self._writer.start(profile="", library=_LIBRARY)
        self._channels = {
            TOPIC_SPECTRUM: self._channel(TOPIC_SPECTRUM, Spectrum.SCHEMA, json_schema_of(Spectrum)),
            TOPIC_REFERENCE: self._channel(TOPIC_REFERENCE, SCHEMA_REFERENCE, _REFERENCE_SCHEMA),
            TOPIC_RAW: self._channel(TOPIC_RAW, SCHEMA_RAW, _RAW_SCHEMA),
        }
        self._seq: dict[str, int] = dict.fromkeys(self._channels, 0)
        if metadata:
            self._writer.add_metadata("session", {str(k): str(v) for k, v in metadata.items()})
        self._sync()
        self.closed = False
        self.written = 0

    def _channel(self, topic: str, name: str, schema: dict[str, Any]) -> int:
        sid = self._writer.register_schema(name=name, encoding="jsonschema",
                                           data=json.dumps(schema).encode("utf-8"))
        return self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)

    def _sync(self) -> None:
        self._writer.flush()
        if self._fsync:
            os.fsync(self._file.fileno())

    def _write(self, topic: str, stamp_ns: int, body: dict[str, Any]) -> None:
        if self.closed:
            raise RecordingError(f"recording {self.path} is closed")
        data = _dumps(body)
        try:
            self._writer.add_message(channel_id=self._channels[topic], log_time=max(int(stamp_ns), 0),
                                     data=data, publish_time=max(int(stamp_ns), 0), sequence=self._seq[topic])
            self._sync()
        except OSError as exc:
            raise RecordingError(f"cannot write to {self.path}: {exc}") from exc
        self._seq[topic] += 1
        self.written += 1

    def write_spectrum(self, spec: Spectrum) -> None:
        """Write and flush one spectrum (before it is published)."""
        self._write(TOPIC_SPECTRUM, spec.stamp_ns, spectrum_to_json(spec))

    def write_reference(self, ref: Reference) -> None:
        """Write and flush a reference now in use."""
        self._write(TOPIC_REFERENCE, ref.stamp_ns, reference_to_json(ref))

    def write_raw(self, stamp_ns: int, seq: int, counts: np.ndarray, integration_time_us: int) -> None:
        """Write and flush the raw counts of one exposure."""
        self._write(TOPIC_RAW, stamp_ns, {"stamp_ns": int(stamp_ns), "seq": int(seq),
                                          "counts": _rounded(counts, 1),
                                          "integration_time_us": int(integration_time_us)})

    def close(self) -> None:
        """Write the summary and footer (a clean end), and close the file."""
        if self.closed:
            return
        self.closed = True
        try:
            self._writer.finish()
            self._file.flush()
            if self._fsync:
                os.fsync(self._file.fileno())
        finally:
            self._file.close()


# --------------------------------------------------------------------------- reader


@dataclass
class RawRecord:
    """Raw counts of one exposure, as recorded."""

    stamp_ns: int
    seq: int
    counts: np.ndarray
    integration_time_us: int


@dataclass
class Recording:
    """Everything read from one session file.

    ``complete`` is False for a file that was cut short (no footer); ``skipped`` counts
    messages that could not be decoded (unknown schema, bad JSON).
    """

    path: Path
    spectra: list[Spectrum] = field(default_factory=list)
    references: list[Reference] = field(default_factory=list)
    raw: list[RawRecord] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    complete: bool = False
    skipped: int = 0


def complete_prefix(data: bytes) -> tuple[int, bool]:
    """Length of the prefix of ``data`` made of whole MCAP records, and whether the file ends
    properly (footer and closing magic). Raises RecordingError if it is not MCAP at all."""
    if not data.startswith(_MAGIC):
        raise RecordingError("not an MCAP file (bad magic)")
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


def _iter_records(data: bytes) -> tuple[list[Any], bool]:
    end, complete = complete_prefix(data)
    reader = StreamReader(io.BytesIO(data[:end]), skip_magic=False)
    records: list[Any] = []
    try:
        for rec in reader.records:
            records.append(rec)
    except EndOfFile:
        if complete:
            raise
    except (McapError, struct.error) as exc:
        raise RecordingError(f"corrupt MCAP record: {exc}") from exc
    return records, complete


def read_recording(path: str | Path) -> Recording:
    """Read a session file, recovering every complete message of a truncated one."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise RecordingError(f"cannot read {p}: {exc}") from exc
    records, complete = _iter_records(data)
    out = Recording(path=p, complete=complete)
    schemas: dict[int, str] = {}
    channels: dict[int, str] = {}
    for rec in records:
        if isinstance(rec, Schema):
            schemas[rec.id] = rec.name
        elif isinstance(rec, Channel):
            channels[rec.id] = schemas.get(rec.schema_id, "")
        elif isinstance(rec, Metadata):
            out.metadata[rec.name] = dict(rec.metadata)
        elif isinstance(rec, Message):
            _decode_message(out, channels.get(rec.channel_id, ""), rec.data)
    return out


def _decode_message(out: Recording, schema: str, data: bytes) -> None:
    try:
        body = json.loads(data)
        if schema == Spectrum.SCHEMA:
            out.spectra.append(from_fields(Spectrum, body))
        elif schema == SCHEMA_REFERENCE:
            out.references.append(reference_from_json(body))
        elif schema == SCHEMA_RAW:
            out.raw.append(RawRecord(int(body["stamp_ns"]), int(body["seq"]),
                                     np.asarray(body["counts"], dtype=np.float64),
                                     int(body["integration_time_us"])))
        else:
            out.skipped += 1
    except (json.JSONDecodeError, UnicodeDecodeError, DecodeError, KeyError, TypeError, ValueError) as exc:
        out.skipped += 1
        log.warning("skipped undecodable %s message in %s: %s", schema or "unknown", out.path, exc)


def read_spectra(path: str | Path, stage: str | None = None) -> list[Spectrum]:
    """All spectra of a session file (optionally only those tagged ``stage``), in order."""
    spectra = read_recording(path).spectra
    return spectra if stage is None else [s for s in spectra if s.stage == stage]
