"""The safety layer, alone and through the real bootstrap on a fake twin."""

from __future__ import annotations

import numpy as np
import pytest

from common.clock import ms_to_ns
from common.codec import encode
from common.schemas import EStop, RobotMode, Twist
from services.robot_io.safety import SafetyConfig, SafetyLayer

from .conftest import make_rig

TIP = np.array([0.58, 0.0, 0.2])


def layer(**kw) -> SafetyLayer:
    kw.setdefault("require_servo_liveliness", False)
    return SafetyLayer(SafetyConfig(**kw))


def tw(v, seq=0, stamp_ns=0, source="servo") -> Twist:
    return Twist(stamp_ns=stamp_ns, seq=seq, linear_m_s=list(v), source=source)


# ------------------------------------------------------------------ the layer alone


def test_watchdog_zeroes_velocity_after_100_ms_of_robot_time():
    s = layer()
    assert s.offer_twist(tw([0.005, 0, 0]), now_ns=0) is None
    out = s.command(ms_to_ns(99), TIP, 0.0)
    np.testing.assert_allclose(out.vel_m_s, [0.005, 0, 0])
    assert out.mode == RobotMode.SERVO
    out = s.command(ms_to_ns(100), TIP, 0.0)
    np.testing.assert_array_equal(out.vel_m_s, 0.0)
    assert out.mode == RobotMode.IDLE and "watchdog" in out.faults
    assert s.offer_twist(tw([0.005, 0, 0], seq=1, stamp_ns=ms_to_ns(150)), ms_to_ns(150)) is None
    assert "watchdog" not in s.command(ms_to_ns(151), TIP, 0.0).faults


def test_speed_cap_scales_down_keeping_direction():
    s = layer(speed_cap_m_s=0.02)
    s.offer_twist(tw([0.3, 0.4, 0.0]), 0)
    out = s.command(0, TIP, 0.0)
    assert np.linalg.norm(out.vel_m_s) == pytest.approx(0.02)
    np.testing.assert_allclose(out.vel_m_s / 0.02, [0.6, 0.8, 0.0])
    assert "speed_cap" in out.faults


def test_workspace_box_blocks_outward_components_only():
    s = layer(workspace_min_m=[0.3, -0.2, 0.0], workspace_max_m=[0.58, 0.2, 0.5])
    s.offer_twist(tw([0.01, 0.01, -0.01]), 0)
    out = s.command(0, TIP, 0.0)  # tip x on the +x wall
    np.testing.assert_allclose(out.vel_m_s, [0.0, 0.01, -0.01])
    assert "workspace" in out.faults
    near = TIP - [0.0002, 0.0, 0.0]  # 0.2 mm from the wall: outward speed limited to 0.2 mm / 50 ms
    np.testing.assert_allclose(s.command(0, near, 0.0).vel_m_s, [0.004, 0.01, -0.01])
    far = TIP - [0.01, 0.0, 0.0]
    np.testing.assert_allclose(s.command(0, far, 0.0).vel_m_s, [0.01, 0.01, -0.01])
    outside = TIP + [0.001, 0.0, 0.0]
    np.testing.assert_allclose(s.command(0, outside, 0.0).vel_m_s, [0.0, 0.01, -0.01])
    s.offer_twist(tw([-0.01, 0.0, 0.0], seq=1), 0)
    out = s.command(0, TIP, 0.0)  # back inside is allowed
    np.testing.assert_allclose(out.vel_m_s, [-0.01, 0.0, 0.0])


@pytest.mark.parametrize("twist, reason", [
    (tw([np.nan, 0, 0]), "non_finite"),
    (tw([0, np.inf, 0]), "non_finite"),
    (tw([5.0, 0, 0]), "too_large"),
    (tw([0.0, 0.0]), "bad_shape"),
    (tw([0, 0, 0], seq=-3), "bad_seq"),
    (tw([0.001, 0, 0], stamp_ns=-ms_to_ns(600)), "stale"),
    (tw([0.001, 0, 0], stamp_ns=ms_to_ns(50)), "future"),
])
def test_bad_twists_rejected_and_counted(twist, reason):
    s = layer()
    assert s.offer_twist(twist, now_ns=0) == reason
    assert s.rejected == {reason: 1}
    assert s.accepted == 0
    np.testing.assert_array_equal(s.command(0, TIP, 0.0).vel_m_s, 0.0)


def test_sequence_must_advance_except_a_restart_at_zero():
    s = layer()
    assert s.offer_twist(tw([0.001, 0, 0], seq=5), 0) is None
    assert s.offer_twist(tw([0.002, 0, 0], seq=5), 1) == "duplicate"
    assert s.offer_twist(tw([0.003, 0, 0], seq=3), 2) == "out_of_order"
    np.testing.assert_allclose(s.command(3, TIP, 0.0).vel_m_s, [0.001, 0, 0])  # the old one still rules
    assert s.offer_twist(tw([0.004, 0, 0], seq=0), 4) is None  # publisher restarted
    assert s.offer_twist(tw([0.005, 0, 0], seq=1), 5) is None
    assert dict(s.rejected) == {"duplicate": 1, "out_of_order": 1}


def test_estop_latches_and_only_explicit_release_clears_it():
    s = layer()
    s.offer_twist(tw([0.005, 0, 0], seq=0), 0)
    s.on_estop(EStop(engage=True, reason="test"))
    out = s.command(1, TIP, 0.0)
    assert out.mode == RobotMode.ESTOP and out.hard_stop and "estop" in out.faults
    assert s.offer_twist(tw([0.005, 0, 0], seq=1, stamp_ns=ms_to_ns(10)), ms_to_ns(10)) == "estop"
    s.reset()  # a simulation reset does not clear the e-stop
    assert s.command(ms_to_ns(20), TIP, 0.0).mode == RobotMode.ESTOP
    s.on_estop(EStop(engage=False))
    out = s.command(ms_to_ns(30), TIP, 0.0)
    assert out.mode == RobotMode.IDLE and not np.any(out.vel_m_s)  # nothing resumes by itself


def test_after_release_a_continuing_stream_needs_a_new_sequence():
    s = layer()
    t = 0
    s.offer_twist(tw([0.005, 0, 0], seq=0, stamp_ns=t), t)
    s.engage_estop("x")
    seq = 1
    for _ in range(5):  # servo keeps streaming through the e-stop (every 20 ms)
        t += ms_to_ns(20)
        assert s.offer_twist(tw([0.005, 0, 0], seq=seq, stamp_ns=t), t) == "estop"
        seq += 1
    s.release_estop()
    t += ms_to_ns(20)
    assert s.offer_twist(tw([0.005, 0, 0], seq=seq, stamp_ns=t), t) == "awaiting_new_sequence"
    t += ms_to_ns(150)  # the commander paused: its next command starts a new sequence
    assert s.offer_twist(tw([0.005, 0, 0], seq=seq + 1, stamp_ns=t), t) is None
    assert s.command(t, TIP, 0.0).mode == RobotMode.SERVO


def test_servo_liveliness_gates_motion_and_regain_needs_a_new_sequence():
    s = layer(require_servo_liveliness=True)
    assert s.offer_twist(tw([0.005, 0, 0], seq=0), 0) == "no_servo_liveliness"
    assert "no_servo_liveliness" in s.command(0, TIP, 0.0).faults
    s.set_servo_alive(True)
    assert s.offer_twist(tw([0.005, 0, 0], seq=1, stamp_ns=ms_to_ns(200)), ms_to_ns(200)) is None
    assert s.command(ms_to_ns(201), TIP, 0.0).mode == RobotMode.SERVO
    s.set_servo_alive(False)
    out = s.command(ms_to_ns(202), TIP, 0.0)
    assert not np.any(out.vel_m_s) and "no_servo_liveliness" in out.faults
    s.set_servo_alive(True)  # reconnect: the old stream does not resume by itself
    assert s.offer_twist(tw([0.005, 0, 0], seq=2, stamp_ns=ms_to_ns(220)), ms_to_ns(220)) == "awaiting_new_sequence"
    assert s.offer_twist(tw([0.005, 0, 0], seq=0, stamp_ns=ms_to_ns(240)), ms_to_ns(240)) is None


def test_commands_of_a_non_owner_are_rejected():
    s = layer()
    s.set_owner("handheld")
    assert s.offer_twist(tw([0.001, 0, 0]), 0) == "not_owner"
    assert s.offer_twist(tw([0.001, 0, 0], source="handheld"), 0) is None
    assert s.command(0, TIP, 0.0).mode == RobotMode.HANDHELD


# ------------------------------------------------------------------ through the service


def test_watchdog_stops_the_tip_within_the_watchdog_period():
    rig = make_rig()
    rig.stream([0.005, 0.0, 0.0], 0.5)
    last_cmd_rx = rig.state.stamp_ns  # the final twist was sent 10 steps before the end at most
    moving = [s for s in rig.log if np.linalg.norm(s.tip_vel_m_s) > 4.9e-3]
    assert moving, "the tip never reached the commanded speed"
    rig.step(200)
    stopped = [s for s in rig.log if s.stamp_ns > last_cmd_rx and np.linalg.norm(s.tip_vel_m_s) < 1e-4]
    assert stopped and "watchdog" in stopped[0].faults
    final_twist_rx_ns = (int(0.5 / rig.twin.control_period_s) - 10) * rig.twin._period_ns
    assert stopped[0].stamp_ns - final_twist_rx_ns <= ms_to_ns(100 + 10)
    assert rig.state.mode == RobotMode.IDLE


def test_speed_cap_enforced_on_the_tip():
    rig = make_rig(safety__speed_cap_m_s=0.01)
    rig.stream([0.0, 0.03, 0.0], 0.4)
    speeds = [np.linalg.norm(s.tip_vel_m_s) for s in rig.log]
    assert max(speeds) <= 0.01 * (1 + 1e-6)
    assert max(speeds) > 0.0099
    assert "speed_cap" in rig.state.faults


def test_workspace_box_keeps_the_tip_inside():
    rig = make_rig(safety__workspace_max_m=[0.585, 0.4, 0.6])
    x0 = rig.tip()[0]
    assert x0 < 0.585
    rig.stream([0.02, 0.0, 0.0], 1.0)
    xs = [s.tip_pos_m[0] for s in rig.log]
    assert max(xs) <= 0.585 + 1e-6
    assert max(xs) > 0.5849
    assert "workspace" in rig.state.faults


def test_force_limit_protective_stop_retracts_and_latches():
    rig = make_rig(safety__force_limit_n=3.0)  # surface at z = 0.10 m, 1000 N/m
    rig.stream([0.0, 0.0, -0.02], 2.0)
    stop = next(s for s in rig.log if s.mode == RobotMode.PROTECTIVE_STOP)
    assert stop.ext_force_n > 3.0 and "force_limit" in stop.faults
    z_trigger = stop.tip_pos_m[2]
    rig.stream([0.0, 0.0, -0.02], 1.5)  # servo keeps pushing: ignored while latched
    assert rig.state.mode == RobotMode.PROTECTIVE_STOP
    assert rig.tip()[2] == pytest.approx(z_trigger + 0.010, abs=0.0005)  # retracted 10 mm, holding
    assert rig.state.ext_force_n == 0.0
    assert rig.svc.safety.rejected["protective_stop"] > 0
    # an explicit clear releases it (the next command must start a new sequence)
    assert rig.svc._cmd_clear({})["was_latched"] is True
    rig.step(60)
    rig.twist([0.0, 0.0, 0.005], seq=0)
    rig.step(5)
    assert rig.state.mode == RobotMode.SERVO


def test_protective_stop_clears_on_a_new_command_sequence_after_the_retract():
    rig = make_rig(safety__force_limit_n=3.0)
    rig.stream([0.0, 0.0, -0.02], 2.5)
    assert rig.state.mode == RobotMode.PROTECTIVE_STOP
    rig.step(700)  # the commander stops; the retract finishes
    rig.twist([0.005, 0.0, 0.0])
    rig.step(5)
    assert rig.state.mode == RobotMode.SERVO and "force_limit" not in rig.state.faults


def test_estop_message_stops_at_once_and_release_does_not_resume():
    rig = make_rig()
    rig.stream([0.01, 0.0, 0.0], 0.3)
    rig.peer.publish(rig.keys.estop, EStop(engage=True, reason="test", source="pytest"))
    t_estop = rig.twin.time_ns()
    rig.step(10)
    assert rig.state.estop and rig.state.mode == RobotMode.ESTOP
    after = [s for s in rig.log if s.stamp_ns > t_estop]  # the state at t_estop shows the last motion
    assert after and all(np.linalg.norm(s.tip_vel_m_s) == 0.0 for s in after)  # hard stop: no ramp
    x_stop = rig.tip()[0]
    rig.stream([0.01, 0.0, 0.0], 0.3)
    assert rig.tip()[0] == x_stop
    # a person can release it with JSON text (zenoh put)
    rig.peer.publish(rig.keys.estop, b'{"engage": false, "source": "operator"}\n')
    rig.stream([0.01, 0.0, 0.0], 0.3)  # the old stream continues: no motion
    assert rig.tip()[0] == x_stop and not rig.state.estop
    assert rig.svc.safety.rejected["awaiting_new_sequence"] > 0
    rig.step(60)  # pause, then a fresh command
    rig.stream([0.01, 0.0, 0.0], 0.1)
    assert rig.tip()[0] > x_stop


def test_no_motion_without_servo_liveliness_token():
    rig = make_rig(require_servo_liveliness=True)
    x0 = rig.tip()[0]
    rig.stream([0.01, 0.0, 0.0], 0.3)
    assert rig.tip()[0] == x0 and "no_servo_liveliness" in rig.state.faults
    rig.peer.declare_token(rig.keys.alive("servo"))
    rig.step(60)
    rig.stream([0.01, 0.0, 0.0], 0.3)
    assert rig.tip()[0] > x0 + 0.002 and rig.state.mode == RobotMode.SERVO
    rig.peer.undeclare_token(rig.keys.alive("servo"))  # servo dies
    rig.step(2)
    x_dead = rig.tip()[0]
    rig.stream([0.01, 0.0, 0.0], 0.2)
    assert rig.tip()[0] == pytest.approx(x_dead, abs=2e-5)  # only the deceleration ramp


def test_malformed_and_bad_twists_are_counted_never_crash():
    rig = make_rig()
    rig.peer.publish(rig.keys.twist, b"\x00garbage")
    rig.peer.publish(rig.keys.twist, encode(EStop(engage=True)))  # wrong schema on the twist key
    rig.peer.publish(rig.keys.estop, b"not json either")
    rig.twist([float("nan"), 0.0, 0.0])
    rig.twist([1e6, 0.0, 0.0])
    rig.twist([0.001, 0.0, 0.0])
    rig.twist([0.001, 0.0, 0.0], seq=2)
    rig.step(3)
    assert rig.svc.decode_errors.counts == {rig.keys.twist: 2, rig.keys.estop: 1}
    assert dict(rig.svc.safety.rejected) == {"non_finite": 1, "too_large": 1, "duplicate": 1}
    assert not rig.state.estop
    status = rig.svc._cmd_status({})
    assert status["rejected_twists"] == {"non_finite": 1, "too_large": 1, "duplicate": 1}
    assert status["decode_errors"] == {rig.keys.twist: 2, rig.keys.estop: 1}


def test_twists_lost_on_the_way_show_in_the_status_and_the_next_one_is_still_taken():
    rig = make_rig()
    rig.twist([0.001, 0.0, 0.0], seq=0)
    rig.twist([0.001, 0.0, 0.0], seq=1)
    rig.step(1)
    rig.twist([0.001, 0.0, 0.0], seq=5)  # 2, 3 and 4 never arrived
    rig.step(1)
    status = rig.svc._cmd_status({})
    assert status["missed_messages"] == {rig.keys.twist: 3}
    assert status["accepted_twists"] == 3 and status["rejected_twists"] == {}
