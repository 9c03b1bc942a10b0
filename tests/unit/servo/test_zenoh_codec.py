"""The zenoh-cli codec plug-in: JSON in for every key type, one JSON line out for any payload."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common import codec
from common.errors import EncodeError
from common.schemas import EStop, Image, Request, ServoStatus, Spectrum, Target, Twist
from drs_scan import zenoh_codec


def test_target_short_form_with_line_newline() -> None:
    raw = zenoh_codec.encode("drs/servo/target", '{"start": [300, 240], "end": [380, 240], "speed_mm_s": 5}\n')
    t = codec.decode(raw, Target)
    assert (t.start_px, t.end_px, t.speed_mm_s) == ([300.0, 240.0], [380.0, 240.0], 5.0)
    # another prefix works too
    assert codec.decode(zenoh_codec.encode("lab2/servo/target", '{"start_px": [1, 2], "end_px": [3, 4]}'), Target)


def test_type_comes_from_the_key_or_the_schema_field() -> None:
    e = codec.decode(zenoh_codec.encode("drs/robot/estop", '{"engage": true, "reason": "x"}'), EStop)
    assert e.engage and e.reason == "x"
    tw = codec.decode(zenoh_codec.encode("drs/robot/cmd/twist", '{"stamp_ns": 1, "seq": 2, "linear_m_s": [0, 0, 0]}'),
                      Twist)
    assert tw.seq == 2
    anywhere = zenoh_codec.encode("test/anything", '{"_schema": "drs.EStop", "engage": false}')
    assert codec.decode(anywhere, EStop).engage is False


def test_command_keys_take_args_or_a_full_request() -> None:
    r = codec.decode(zenoh_codec.encode("drs/robot/cmd/place", '{"x_m": 0.6, "y_m": 0, "height_mm": 5}'), Request)
    assert r.command == "place" and r.args == {"x_m": 0.6, "y_m": 0, "height_mm": 5}
    full = '{"command": "calibrate", "args": {"kind": "dark"}}'
    r = codec.decode(zenoh_codec.encode("drs/spectro/cmd/calibrate", full), Request)
    assert r.args == {"kind": "dark"}
    assert codec.decode(zenoh_codec.encode("drs/servo/cmd/status", ""), Request).command == "status"


@pytest.mark.parametrize(("key", "value", "text"), [
    ("drs/servo/target", '{"start": "x"}', "expected a list"),
    ("drs/robot/estop", "not json", "not JSON"),
    ("drs/robot/estop", "[1]", "object"),
    ("drs/unknown/key", '{"a": 1}', "no drs message type"),
    ("drs/robot/estop", '{"_schema": "drs.Nope"}', "unknown schema"),
    ("drs/robot/estop", '{"engage": "yes"}', "expected a bool"),
])
def test_encode_errors_name_the_problem(key: str, value: str, text: str) -> None:
    with pytest.raises(EncodeError) as info:
        zenoh_codec.to_payload(key, value)
    assert text in str(info.value)


def test_decode_prints_one_json_line_with_images_and_arrays_summarised() -> None:
    img = Image.from_array(np.zeros((480, 640, 3), np.uint8), stamp_ns=5, seq=1, camera="scene")
    line = zenoh_codec.decode("drs/camera/scene", codec.encode(img))
    assert "\n" not in line
    d = json.loads(line)
    assert d["_schema"] == "drs.Image" and d["data"] == f"<{640 * 480 * 3} bytes>" and d["width"] == 640
    spec = Spectrum(1, 0, np.linspace(468, 720, 200), np.full(200, 0.5), 0.5, "scan", "L", [0.0, 0.0, 0.0],
                    1000, "sim")
    d = json.loads(zenoh_codec.decode("drs/spectro/spectrum", codec.encode(spec)))
    assert d["mu_drs"] == {"shape": [200], "min": 0.5, "max": 0.5, "mean": 0.5}
    st = ServoStatus(1, 2, "scan", "L", error_px=[1.0, 2.0, 3.0, 4.0])
    assert json.loads(zenoh_codec.decode("drs/servo/status", codec.encode(st)))["error_px"] == [1.0, 2.0, 3.0, 4.0]


def test_decode_never_raises() -> None:
    assert json.loads(zenoh_codec.decode("drs/servo/target", b'{"start": [1, 2]}\n')) == {"start": [1, 2]}
    d = json.loads(zenoh_codec.decode("drs/x", b"\xff\x00garbage"))
    assert d["_undecodable"] == "<9 bytes>" and d["error"]


def test_registered_as_zenoh_cli_plugins() -> None:
    from importlib.metadata import entry_points

    enc = {e.name: e.value for e in entry_points(group="zenoh_cli.codecs.encoders")}
    dec = {e.name: e.value for e in entry_points(group="zenoh_cli.codecs.decoders")}
    assert enc.get("drs") == "drs_scan.zenoh_codec:encode"
    assert dec.get("drs") == "drs_scan.zenoh_codec:decode"
