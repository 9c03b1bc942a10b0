"""The console's pure core: commands to targets, access and origin rules, the release gate, the
e-stop timing, the command log and the state the page shows."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.errors import ConfigError
from common.schemas import Features, RobotState, ServoStatus, Spectrum, Stage, Target
from services.console.config import ConsoleConfig
from services.console.core import (
    AccessPolicy,
    CommandError,
    CommandKind,
    CommandLog,
    ConsoleState,
    EStopTimer,
    ReleaseGate,
    command_kind,
    origin_allowed,
    rejection_reason,
    target_from_command,
)


def robot(stamp_ns: int, vel=(0.0, 0.0, 0.0), estop: bool = False) -> RobotState:
    return RobotState(stamp_ns, 0, [0.0] * 7, [0.0] * 7, [0.6, 0.0, 0.1], [1, 0, 0, 0], list(vel), [0.0] * 3,
                      "estop" if estop else "servo", estop=estop)


def test_a_line_command_becomes_the_cli_s_target() -> None:
    t = target_from_command({"type": "line", "start": [250, 300], "end": [380.5, 300], "speed_mm_s": 4,
                             "tissue": "rump_steak"}, "console-1")
    assert t == Target([250.0, 300.0], [380.5, 300.0], 4.0, "console-1", "rump_steak")
    assert target_from_command({"start": [1, 2], "end": [3, 4], "line_id": "mine"}, "x").line_id == "mine"


@pytest.mark.parametrize("body, why", [
    ({"start": [1], "end": [3, 4]}, "start must be"),
    ({"start": [1, "a"], "end": [3, 4]}, "finite numbers"),
    ({"start": [1, float("nan")], "end": [3, 4]}, "finite numbers"),
    ({"start": [1, 2], "end": None}, "end must be"),
    ({"start": [1, 2], "end": [3, 4], "speed_mm_s": "fast"}, "speed_mm_s"),
    ({"start": [1, 2], "end": [3, 4], "speed_mm_s": True}, "speed_mm_s"),
    ({"start": [1, 2], "end": [3, 4], "tissue": 7}, "sample_id"),
])
def test_malformed_line_commands_are_refused_with_the_reason(body, why) -> None:
    with pytest.raises(CommandError, match=why):
        target_from_command(body, "id")


def test_command_kinds() -> None:
    assert command_kind({"type": "estop"}) is CommandKind.ESTOP
    for bad in ({"type": "fly"}, {}, [], None):
        with pytest.raises(CommandError, match="unknown command"):
            command_kind(bad)  # type: ignore[arg-type]


def test_a_non_loopback_bind_needs_a_token_and_the_token_is_checked() -> None:
    with pytest.raises(ConfigError, match="needs a token"):
        AccessPolicy("0.0.0.0", "")
    assert AccessPolicy("127.0.0.1", "").allows(None)
    policy = AccessPolicy("0.0.0.0", "s3cret")
    assert policy.required and policy.allows("s3cret")
    assert not policy.allows(None) and not policy.allows("s3cre") and not policy.allows("")


def test_only_the_console_s_own_origin_may_send() -> None:
    assert origin_allowed(None, "127.0.0.1:8470")  # not a browser
    assert origin_allowed("http://127.0.0.1:8470", "127.0.0.1:8470")
    assert not origin_allowed("http://evil.example", "127.0.0.1:8470")
    assert not origin_allowed("http://127.0.0.1:9999", "127.0.0.1:8470")
    assert not origin_allowed("http://127.0.0.1:8470", None)


def test_release_needs_a_fresh_nonce_used_once() -> None:
    now = [0.0]
    gate = ReleaseGate(10.0, lambda: now[0])
    with pytest.raises(CommandError, match="no pending"):
        gate.confirm("guess")
    nonce = gate.request()
    gate.confirm(nonce)
    with pytest.raises(CommandError, match="no pending"):
        gate.confirm(nonce)  # used
    late = gate.request()
    now[0] = 11.0
    with pytest.raises(CommandError, match="within 10 s"):
        gate.confirm(late)


def test_estop_timer_counts_robot_time_from_arrival_to_still() -> None:
    timer = EStopTimer(still_speed_mm_s=0.5)
    assert timer.observe(robot(0, estop=True)) is None  # not armed
    timer.engage(1_000_000_000)
    assert timer.observe(robot(990_000_000, estop=True)) is None  # older than the arrival
    assert timer.observe(robot(1_010_000_000, vel=(0.004, 0, 0), estop=False)) is None  # still moving
    assert timer.observe(robot(1_020_000_000, vel=(0.002, 0, 0), estop=True)) is None  # latched, not still
    assert timer.observe(robot(1_045_000_000, vel=(0.0001, 0, 0), estop=True)) == pytest.approx(45.0)
    assert timer.delay_ms == pytest.approx(45.0)
    assert timer.observe(robot(1_100_000_000, estop=True)) is None  # measured once


def test_command_log_keeps_and_writes_every_command_with_its_origin() -> None:
    lines: list[str] = []
    log = CommandLog(lines.append, keep=2)
    log.record("127.0.0.1:5000", "estop", True, "e-stop engaged", 1.0, 42)
    log.record("127.0.0.1:5000", "line", False, "start must be [u, v]", 2.0, None, {"start": [1]})
    log.record("10.0.0.2:7", "abort", True, "", 3.0, 50)
    assert [e["command"] for e in log.recent()] == ["line", "abort"]
    rows = [json.loads(x) for x in lines]
    assert [r["origin"] for r in rows] == ["127.0.0.1:5000", "127.0.0.1:5000", "10.0.0.2:7"]
    assert rows[1]["ok"] is False and rows[1]["args"] == {"start": [1]} and rows[0]["robot_ns"] == 42


def test_rejection_reason_follows_servo_s_refusal_and_its_line_id() -> None:
    st = status(Stage.IDLE, "", "target 'a' rejected: line is 2.0 px long (minimum 5.0 px)", rejected=1,
                refusal="invalid", refused="a")
    assert rejection_reason(st, "a") == "line is 2.0 px long (minimum 5.0 px) (invalid)"
    assert rejection_reason(st, "ab") is None  # another target: never a match on the text
    assert rejection_reason(status(Stage.IDLE, "", st.reason, rejected=1), "a") is None  # no refusal field


def status(stage: str, line_id: str, reason: str = "", progress: float = 0.0, rejected: int = 0,
           refusal: str = "", refused: str = "") -> ServoStatus:
    return ServoStatus(1, 0, stage, line_id, reason, progress=progress, rejected=rejected, refusal=refusal,
                       refused_line_id=refused)


def features(u: float, v: float, valid: bool = True) -> Features:
    return Features(1, 0, [u, v], [u + 1, v + 1], [1, 0, 0, 1], [1, 0, 0, 1], valid, valid)


def test_state_follows_a_line_from_sent_to_done_with_its_travelled_path() -> None:
    st = ConsoleState(ConsoleConfig())
    st.on_target(Target([10, 10], [100, 10], 5.0, "L1"), from_console=True)
    st.on_features(features(5, 5))  # servo not active on it yet: not travelled
    st.on_servo_status(status(Stage.APPROACH, "L1"))
    st.on_features(features(6, 6))
    st.on_servo_status(status(Stage.SCAN, "L1", progress=0.5))
    st.on_features(features(50, 10))
    st.on_features(features(60, 10, valid=False))  # invalid: not drawn
    st.on_servo_status(status(Stage.DONE, "L1", "end of line", 1.0))
    snap = st.snapshot()
    assert snap["planned"]["line_id"] == "L1" and snap["planned"]["state"] == Stage.DONE
    assert snap["planned"]["from_console"] is True and snap["planned"]["progress"] == 1.0
    assert snap["track"] == [[6.0, 6.0], [50.0, 10.0]]
    json.dumps(snap)  # the page gets it as JSON


def test_state_marks_a_refused_line_with_servo_s_reason_and_keeps_it() -> None:
    st = ConsoleState(ConsoleConfig())
    st.on_target(Target([10, 10], [11, 10], 5.0, "bad"), from_console=True)
    why = "target 'bad' rejected: line is 1.0 px long (minimum 5.0 px)"
    st.on_servo_status(status(Stage.IDLE, "", why, rejected=1, refusal="invalid", refused="bad"))
    st.on_servo_status(status(Stage.IDLE, "", ""))
    (line,) = st.snapshot()["lines"]
    assert line["state"] == "refused" and "minimum" in line["reason"]


def test_state_spectrum_is_decimated_and_intensity_kept_over_time() -> None:
    cfg = ConsoleConfig(spectrum_max_points=50, intensity_max_points=3)
    st = ConsoleState(cfg)
    wl = np.linspace(468, 720, 500)
    for i in range(5):
        st.on_spectrum(Spectrum(i * 50_000_000, i, wl, np.full(500, 0.1 * i), 0.1 * i, "scan", "L", [0, 0, 0],
                                20000, "sim"))
    snap = st.snapshot()
    assert len(snap["spectrum"]["wavelength_nm"]) == 50 and snap["spectrum"]["intensity"] == pytest.approx(0.4)
    assert [round(t, 2) for t, _ in snap["intensity"]] == [0.1, 0.15, 0.2]


def test_state_estop_timing_through_the_feeds() -> None:
    st = ConsoleState(ConsoleConfig())
    st.on_estop_command()  # no robot state yet: nothing to time against
    st.on_robot_state(robot(100_000_000, vel=(0.005, 0, 0)))
    st.on_estop_command()
    st.on_robot_state(robot(110_000_000, vel=(0.003, 0, 0), estop=True))
    st.on_robot_state(robot(120_000_000, estop=True))
    assert st.snapshot()["estop_delay_ms"] == pytest.approx(20.0)
    assert st.snapshot()["robot"]["estop"] is True


def test_state_follows_a_restarted_robot_clock() -> None:
    st = ConsoleState(ConsoleConfig())
    st.on_robot_state(robot(18_000_000_000))
    st.on_robot_state(robot(5_000_000))  # robot_io reset: its clock starts again
    assert st.robot_stamp_ns() == 5_000_000


def test_an_area_command_becomes_the_short_form_servo_reads() -> None:
    from services.console.core import area_from_command, parse_area

    area = area_from_command({"polygon": [[100, 100], [200, 100], [150, 180.5]], "spacing_mm": 2,
                              "speed_mm_s": 5, "tissue": "rump_steak"}, "console-area-1")
    body = json.loads(area.payload())
    assert body == {"polygon": [[100.0, 100.0], [200.0, 100.0], [150.0, 180.5]], "spacing_mm": 2.0,
                    "speed_mm_s": 5.0, "id": "console-area-1", "tissue": "rump_steak"}
    assert parse_area(area.payload()) == area
    import msgpack

    long_form = msgpack.packb({"_schema": "drs.AreaTarget", "_v": 1, "polygon_px": body["polygon"],
                               "spacing_mm": 2.0, "speed_mm_s": 5.0, "line_id": "x", "sample_id": ""})
    assert parse_area(long_form).line_id == "x"  # type: ignore[union-attr]
    assert parse_area(b'{"start": [1, 2], "end": [3, 4]}') is None and parse_area(b"\xc1junk") is None
    for bad, why in (({"polygon": [[1, 2], [3, 4]]}, ">= 3"), ({"polygon": [[1, 2], [3, 4], [5, "x"]]}, "finite"),
                     ({"polygon": [[1, 2], [3, 4], [5, 6]], "spacing_mm": None}, "spacing_mm")):
        with pytest.raises(CommandError, match=why):
            area_from_command(bad, "a")


def test_the_map_fills_in_with_each_spectrum_at_the_light_centre() -> None:
    from services.console.core import AreaCommand

    st = ConsoleState(ConsoleConfig())
    st.on_target(AreaCommand([[10, 10], [100, 10], [50, 90]], 2.0, 5.0, "A1", ""), from_console=True)
    wl = np.linspace(468, 720, 10)
    for i, (u, line_id) in enumerate(((30.0, "A1"), (40.0, "A1"), (50.0, "other"))):
        st.on_features(features(u, 20))
        st.on_spectrum(Spectrum(i, i, wl, np.zeros(10), 0.1 * (i + 1), "scan", line_id, [0, 0, 0], 20000, "sim"))
    snap = st.snapshot()
    assert snap["planned"]["polygon"] == [[10, 10], [100, 10], [50, 90]]
    assert snap["spots"] == [[31.0, 21.0, 0.1], [41.0, 21.0, 0.2]]  # light centre = tip + 1 in these features


def test_state_keeps_servo_s_newest_refusal_of_any_target() -> None:
    st = ConsoleState(ConsoleConfig())
    why = "target '?' rejected: Target: unknown field(s) ['polygon']"
    st.on_servo_status(status(Stage.IDLE, "", why, rejected=1, refusal="malformed", refused="?"))
    st.on_servo_status(status(Stage.IDLE, "", why, rejected=1, refusal="malformed", refused="?"))  # held: no new one
    st.on_servo_status(status(Stage.ABORTED, "L", "e-stop: operator", rejected=1))
    assert st.snapshot()["notice"] == {"text": why, "n": 1}
    st.on_servo_status(status(Stage.IDLE, "", why, rejected=2, refusal="malformed", refused="?"))  # the same again
    assert st.snapshot()["notice"]["n"] == 2
