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
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.records import Channel, Message, Schema

from common.codec import from_fields
from common.errors import DecodeError
from common.mcap_log import (
    McapLog,
    McapLogError,
    complete_prefix,
    dumps_json,
    json_schema_of,
    read_metadata,
    read_records,
)
from common.schemas import Spectrum

from .calibration import Reference

log = logging.getLogger(__name__)

TOPIC_SPECTRUM = "/spectro/spectrum"
TOPIC_REFERENCE = "/spectro/reference"
TOPIC_RAW = "/spectro/raw"
SCHEMA_REFERENCE = "drs.spectro.Reference"
SCHEMA_RAW = "drs.spectro.Raw"
_LIBRARY = "drs-scan spectro"

RecordingError = McapLogError
"""A recording could not be written or is not an MCAP file (the shared MCAP error)."""

__all__ = ["RecordingError", "SessionRecorder", "Recording", "RawRecord", "complete_prefix", "read_recording",
           "read_spectra", "json_schema_of"]


# --------------------------------------------------------------------------- JSON schemas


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


# --------------------------------------------------------------------------- writer


class SessionRecorder:
    """Writes one session file (a :class:`common.mcap_log.McapLog`): every ``write_*`` call has
    reached the OS when it returns. ``metadata`` (str → str) goes into a metadata record
    named ``session``."""

    def __init__(self, path: str | Path, *, fsync: bool = False, metadata: dict[str, str] | None = None) -> None:
        self._log = McapLog(path, profile="", library=_LIBRARY, fsync=fsync, metadata=metadata, exclusive=True)
        self.path = self._log.path
        self._schemas = {TOPIC_SPECTRUM: (Spectrum.SCHEMA, json_schema_of(Spectrum)),
                         TOPIC_REFERENCE: (SCHEMA_REFERENCE, _REFERENCE_SCHEMA),
                         TOPIC_RAW: (SCHEMA_RAW, _RAW_SCHEMA)}
        for topic, (name, schema) in self._schemas.items():
            self._log.channel(topic, name, schema)

    @property
    def closed(self) -> bool:
        return self._log.closed

    @property
    def written(self) -> int:
        """Messages written so far."""
        return self._log.count

    def _write(self, topic: str, stamp_ns: int, body: dict[str, Any]) -> None:
        name, schema = self._schemas[topic]
        self._log.write(topic, name, schema, dumps_json(body, strict=True), log_time_ns=int(stamp_ns))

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
        self._log.close()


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


def read_recording(path: str | Path) -> Recording:
    """Read a session file, recovering every complete message of a truncated one."""
    p = Path(path)
    records, complete = read_records(p)
    out = Recording(path=p, complete=complete, metadata=read_metadata(records))
    schemas: dict[int, str] = {}
    channels: dict[int, str] = {}
    for rec in records:
        if isinstance(rec, Schema):
            schemas[rec.id] = rec.name
        elif isinstance(rec, Channel):
            channels[rec.id] = schemas.get(rec.schema_id, "")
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
