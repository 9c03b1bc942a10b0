"""The ``drs`` codec plug-in inside the real ``zenoh`` command-line client (a subprocess): a
value of the wrong type is reported in one line (key, field, what was expected, what came) with
a non-zero exit status and no traceback, and nothing is published; a good value is."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from common import codec
from common.bus import BusConfig, ZenohBus
from common.schemas import EStop, Target
from tests.conftest import free_port

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]
ZENOH = shutil.which("zenoh") or str(Path(sys.executable).parent / "zenoh")


def _put(endpoint: str, key: str, value: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([ZENOH, "--connect", endpoint, "put", "--encoder", "drs", "-k", key, "-v", value],
                          capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize(("key", "value", "expected"), [
    ("drs/servo/target", '{"start": ["a", 300], "end": [380, 300], "speed_mm_s": 5}',
     "drs/servo/target: field 'start_px[0]': expected a number, got str"),
    ("drs/servo/target", '{"start": [250, 300], "end": [380, 300], "speed_mm_s": "fast"}',
     "field 'speed_mm_s': expected a number, got str"),
    ("drs/robot/estop", '{"engage": "yes"}', "drs/robot/estop: field 'engage': expected a bool, got str"),
    ("drs/robot/estop", "{not json", "drs/robot/estop: value is not JSON"),
])
def test_a_bad_value_is_one_line_and_a_failing_exit(key: str, value: str, expected: str) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with ZenohBus(BusConfig(listen=[endpoint])) as bus:
        box = bus.subscribe(key, capacity=16)
        bad = _put(endpoint, key, value)
        assert bad.returncode == 2, bad
        lines = bad.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in bad.stderr, bad.stderr
        assert lines[0].startswith("zenoh --encoder drs: ") and expected in lines[0], lines[0]
        # nothing went out: the first message the subscriber gets is the good one sent next
        good = '{"start": [250, 300], "end": [380, 300]}' if key.endswith("target") else '{"engage": false}'
        ok = _put(endpoint, key, good)
        assert ok.returncode == 0 and not ok.stderr.strip(), ok
        rx = box.recv(timeout_s=30.0)
        assert rx is not None, "the good value never arrived"
        msg = codec.decode(rx.payload)
        assert isinstance(msg, Target | EStop), msg
        if isinstance(msg, Target):
            assert msg.start_px == [250.0, 300.0]
        else:
            assert msg.engage is False
