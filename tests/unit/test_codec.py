"""Every wire type round-trips through the codec; malformed payloads raise DecodeError."""

from __future__ import annotations

import contextlib
import dataclasses

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common import codec, schemas
from common.errors import DecodeError

EXAMPLES = [
    schemas.RobotState(1, 2, [0.0] * 7, [0.1] * 7, [0.5, 0.0, 0.2], [0, 1, 0, 0], [0, 0, 0], [0, 0, 0],
                       "servo", ["watchdog"], False, 0.3, 7, "lamb_liver"),
    schemas.Image.from_array(np.arange(12, dtype=np.uint8).reshape(2, 2, 3), stamp_ns=5, seq=1, camera="scene"),
    schemas.Image.from_array(np.zeros((3, 4), np.uint8), stamp_ns=5, seq=1, camera="wrist"),
    schemas.Twist(10, 3, [0.005, 0.0, -0.001], "servo", 9),
    schemas.Features(10, 1, [320.0, 240.0], [321.0, 250.0], [1, 0, 0, 1], [2, 0, 0, 2], True, False, True, 0.9, 120.0),
    schemas.Height(10, 1, -0.5, 0.05, True),
    schemas.Target([100.0, 200.0], [300.0, 200.0], 5.0, "line-1", "rump_steak"),
    schemas.ServoStatus(10, 4, "scan", "line-1", "", [1.0, 2.0, 0.5, 0.4], 0.1, 0.8, 0.5, 2),
    schemas.AreaTarget([[300.0, 200.0], [340.0, 200.0], [330.0, 230.0]], 2.0, 5.0, "area-1", "rump_steak"),
    schemas.AreaPlan(10, 0, "area-1", "rump_steak", [[300.0, 200.0], [340.0, 200.0], [330.0, 230.0]],
                     [[0.60, 0.01], [0.62, 0.01], [0.615, 0.03]], 0.105, 1.9, 5.0, 2, 120.0, 45.0,
                     [[301.0, 201.0, 320.0, 225.0, 322.0, 225.0, 302.0, 202.0]],
                     [[0.6, 0.011, 0.61, 0.02, 0.612, 0.02, 0.601, 0.012]], [[0, -1, 1]]),
    schemas.EStop(True, "operator", "cli", 11),
    schemas.Spectrum(10, 1, np.linspace(468, 720, 5), np.linspace(0.1, 0.5, 5).astype(np.float32), 0.3,
                     "scan", "line-1", [0.5, 0.0, 0.1], 20000, "sim", False, "liver_phantom"),
    schemas.SimTruth(10, 1, [1.0, 2.0], [3.0, 4.0], [0.5, 0, 0.1], [0.5, 0, 0.09], -0.4, 0.3, True,
                     "lamb_liver", [0.1, 0.2]),
    schemas.Request("reset", {"seed": 3, "sample": "lamb_liver"}),
    schemas.Reply(False, "unknown sample 'x'", {}),
]


def _equal(a, b) -> bool:
    for f in dataclasses.fields(a):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(va, np.ndarray):
            if not (np.array_equal(va, vb) and va.dtype == vb.dtype):
                return False
        elif va != vb:
            return False
    return True


def test_examples_cover_every_type() -> None:
    assert {type(m) for m in EXAMPLES} == set(schemas.MESSAGE_TYPES)


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip(msg) -> None:
    out = codec.decode(codec.encode(msg))
    assert type(out) is type(msg)
    assert _equal(out, msg)
    assert type(codec.decode(codec.encode(msg), type(msg))) is type(msg)


def test_wrong_expected_type_is_rejected() -> None:
    with pytest.raises(DecodeError, match="expected drs.Twist"):
        codec.decode(codec.encode(schemas.Height(1, 1, 0.0, 0.1, True)), schemas.Twist)


@pytest.mark.parametrize(
    "payload, match",
    [
        (b"\xc1", "not a msgpack"),
        (msgpack.packb([1, 2]), "expected a msgpack map"),
        (msgpack.packb({"_schema": "drs.Nope", "_v": 1}), "unknown schema"),
        (msgpack.packb({"_schema": "drs.Height", "_v": 99}), "version"),
        (msgpack.packb({"_schema": "drs.Height", "_v": 1, "stamp_ns": 1, "seq": 1, "height_mm": 1.0,
                        "sigma_mm": 1.0}), "missing field 'valid'"),
        (msgpack.packb({"_schema": "drs.Height", "_v": 1, "stamp_ns": 1, "seq": 1, "height_mm": "x",
                        "sigma_mm": 1.0, "valid": True}), "expected a number"),
        (msgpack.packb({"_schema": "drs.Height", "_v": 1, "stamp_ns": 1.5, "seq": 1, "height_mm": 1,
                        "sigma_mm": 1.0, "valid": True}), "expected an integer"),
        (msgpack.packb({"_schema": "drs.Height", "_v": 1, "stamp_ns": 1, "seq": 1, "height_mm": 1,
                        "sigma_mm": 1.0, "valid": True, "evil": 1}), "unknown field"),
    ],
)
def test_malformed_payloads_raise_decode_error(payload: bytes, match: str) -> None:
    with pytest.raises(DecodeError, match=match):
        codec.decode(payload)


def test_truncated_payload_raises_decode_error() -> None:
    data = codec.encode(EXAMPLES[0])
    for cut in range(1, len(data) - 1, 7):
        with pytest.raises(DecodeError):
            codec.decode(data[:cut])


def test_json_target_with_trailing_newline() -> None:
    t = codec.decode_text_or_msgpack(b'{"start_px": [1, 2], "end_px": [3, 4], "speed_mm_s": 5}\n',
                                     schemas.Target)
    assert t.start_px == [1.0, 2.0] and t.end_px == [3.0, 4.0] and t.speed_mm_s == 5.0


def test_decode_counter_counts_and_never_raises() -> None:
    dc = codec.DecodeCounter()
    assert dc.decode("k", b"garbage", schemas.Twist) is None
    assert dc.decode("k", codec.encode(EXAMPLES[3]), schemas.Twist) is not None
    assert dc.counts["k"] == 1 and dc.total == 1


def _twist(seq: int, source: str = "servo") -> bytes:
    return codec.encode(schemas.Twist(10 + seq, seq, [0.0, 0.0, 0.0], source))


def test_decode_counter_counts_gaps_in_each_publishers_sequence_numbers() -> None:
    """Messages lost anywhere before the decoder show as gaps in ``seq``, per key and per
    ``source``; a duplicate or a publisher restarting from 0 is not a gap; a malformed payload
    and a message without ``seq`` leave the count alone."""
    dc = codec.DecodeCounter()
    for seq in (0, 1, 4, 4, 5, 0, 1, 3):  # gaps 1->4 (2), 1->3 (1); 5->0 is a restart
        assert dc.decode("a", _twist(seq), schemas.Twist) is not None
    for seq in (7, 9):  # another publisher on the same key: its own sequence
        dc.decode("a", _twist(seq, source="cli"), schemas.Twist)
    dc.decode("b", _twist(0), schemas.Twist)
    dc.decode("b", b"garbage", schemas.Twist)
    dc.decode("b", _twist(1), schemas.Twist)
    dc.decode("b", codec.encode(EXAMPLES[6]), schemas.Target)  # no seq
    dc.track("c", schemas.Height(0, 3, 0.0, 0.1, True))
    dc.track("c", schemas.Height(0, 10, 0.0, 0.1, True))
    for seq in (-(2**63), 11, 2**63, 2**63 + 2):  # junk: negative ignored, a huge jump restarts
        dc.track("c", schemas.Height(0, seq, 0.0, 0.1, True))
    assert dc.missed == {"a": 2 + 1 + 1, "c": 6 + 1}
    assert dc.counts == {"b": 1}


@given(st.binary(max_size=256))
def test_fuzz_random_bytes_never_escape_decode_error(data: bytes) -> None:
    with contextlib.suppress(DecodeError):
        codec.decode(data)
