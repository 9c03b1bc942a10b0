"""Target parsing and validation: every accepted form and every bad target (table-driven)."""

from __future__ import annotations

import json
import math

import msgpack
import pytest

from common import codec
from common.errors import DecodeError, ValidationError
from common.schemas import Target, Twist
from services.servo.config import TargetLimits
from services.servo.target import parse_target, read_target

LIMITS = TargetLimits()


@pytest.mark.parametrize("payload", [
    codec.encode(Target([100.0, 200.0], [300.0, 200.0], 5.0, "a")),
    b'{"start_px": [100, 200], "end_px": [300, 200], "speed_mm_s": 5, "line_id": "a"}',
    b'{"start": [100, 200], "end": [300, 200], "speed_mm_s": 5, "id": "a"}',
    b'{"start": [100, 200], "end": [300, 200], "speed_mm_s": 5, "id": "a"}\n',  # zenoh put --line
    '{"start": [100.0, 200.0], "end": [300, 200.0], "id": "a", "speed_mm_s": 5.0}',
    b'  {"_schema": "drs.Target", "start": [100, 200], "end": [300, 200], "id": "a"}  ',
])
def test_accepted_forms(payload) -> None:
    t = read_target(payload, LIMITS)
    assert (t.start_px, t.end_px, t.speed_mm_s, t.line_id) == ([100.0, 200.0], [300.0, 200.0], 5.0, "a")


def _j(**body) -> bytes:
    base = {"start": [100, 200], "end": [300, 200], "speed_mm_s": 5}
    base.update(body)
    return json.dumps({k: v for k, v in base.items() if v is not ...}).encode()


BAD = [
    # (name, payload, error type, text expected in the reason)
    ("empty", b"", DecodeError, "empty"),
    ("whitespace", b" \n", DecodeError, "empty"),
    ("not json", b"{start: 1}", DecodeError, "invalid JSON"),
    ("json list", b"[1, 2]", DecodeError, "msgpack"),
    ("garbage bytes", b"\xff\x00\x13", DecodeError, ""),
    ("other message", codec.encode(Twist(0, 0, [0.0, 0.0, 0.0])), DecodeError, "expected drs.Target"),
    ("other schema json", b'{"_schema": "drs.Twist", "start": [1, 2], "end": [3, 4]}', DecodeError, "drs.Twist"),
    ("msgpack no schema", msgpack.packb({"start_px": [1, 2]}), DecodeError, "unknown schema"),
    ("both forms", _j(start_px=[1, 2]), DecodeError, "both"),
    ("unknown field", _j(colour="red"), DecodeError, "unknown field"),
    ("missing end", _j(end=...), DecodeError, "missing field"),
    ("start is text", _j(start="100,200"), DecodeError, "expected a list"),
    ("coordinate is text", _j(start=["100", 200]), DecodeError, "expected a number"),
    ("coordinate is bool", _j(end=[True, 200]), DecodeError, "expected a number"),
    ("speed is text", _j(speed_mm_s="fast"), DecodeError, "expected a number"),
    ("id is a number", _j(id=7), DecodeError, "expected a string"),
    ("three coordinates", _j(start=[1, 2, 3]), ValidationError, "[u, v]"),
    ("one coordinate", _j(end=[1]), ValidationError, "[u, v]"),
    ("NaN", b'{"start": [NaN, 200], "end": [300, 200]}', ValidationError, "not finite"),
    ("infinity", b'{"start": [100, 200], "end": [Infinity, 200]}', ValidationError, "not finite"),
    ("negative u", _j(start=[-1, 200]), ValidationError, "outside"),
    ("u = width", _j(end=[640, 200]), ValidationError, "outside"),
    ("v = height", _j(end=[300, 480]), ValidationError, "outside"),
    ("zero length", _j(end=[100, 200]), ValidationError, "long"),
    ("too short", _j(end=[103, 202]), ValidationError, "long"),
    ("speed zero", _j(speed_mm_s=0), ValidationError, "speed_mm_s"),
    ("speed negative", _j(speed_mm_s=-5), ValidationError, "speed_mm_s"),
    ("speed too high", _j(speed_mm_s=500), ValidationError, "speed_mm_s"),
    ("speed NaN", b'{"start": [100, 200], "end": [300, 200], "speed_mm_s": NaN}', ValidationError, "not finite"),
    ("id too long", _j(id="x" * 100), ValidationError, "longer"),
    ("id control chars", _j(id="a\x07b"), ValidationError, "non-printable"),
]


@pytest.mark.parametrize(("name", "payload", "err", "text"), BAD, ids=[b[0] for b in BAD])
def test_bad_targets_are_rejected_with_a_reason(name, payload, err, text) -> None:
    with pytest.raises(err) as info:
        read_target(payload, LIMITS)
    assert text in str(info.value)


def test_limits_come_from_config() -> None:
    strict = TargetLimits(min_length_px=500.0)
    with pytest.raises(ValidationError):
        read_target(_j(), strict)
    t = parse_target(_j(end=[100.5, 200]))  # parsing alone does not judge content
    assert math.isclose(t.end_px[0], 100.5)
