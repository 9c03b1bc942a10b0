"""Every stage transition and safety rule of the controller, on hand-fed messages (robot clock)."""

from __future__ import annotations

import numpy as np
import pytest

from common.clock import s_to_ns
from common.schemas import EStop, Features, Height, RobotMode, RobotState, Stage, Target
from services.servo.camera import PinholeCamera
from services.servo.config import ServoConfig
from services.servo.controller import ServoController
from services.servo.jacobian.analytic import AnalyticJacobian

CAM = PinholeCamera.look_at(fx_px=1100, fy_px=1100, cx_px=320, cy_px=240,
                            position_m=np.array([0.6, -0.45, 0.45]), target_m=np.array([0.6, 0.0, 0.1]))
START, END = [320.0, 240.0], [400.0, 240.0]


class Feeder:
    """Feeds a controller with RobotState, Features and Height at 30 Hz on a fake robot clock."""

    def __init__(self, cfg: ServoConfig | None = None) -> None:
        self.t_ns = 0
        self.wall = 0.0
        self.ctl = ServoController(cfg or ServoConfig(), AnalyticJacobian(CAM, 0.57), wall_clock=lambda: self.wall)
        self.ctl.set_robot_alive(True)
        self.s = START + START
        self.h = 0.0
        self.z = 0.1
        self.vel = [0.0, 0.0, 0.0]
        self.mode = RobotMode.SERVO
        self.features_on = True
        self.height_on = True
        self.robot_on = True
        self.light_valid = True
        self.cmds: list[np.ndarray | None] = []

    def step(self, dt_s: float = 1 / 30) -> np.ndarray | None:
        self.t_ns += s_to_ns(dt_s)
        self.wall += dt_s
        if self.robot_on:
            self.ctl.observe_robot_state(RobotState(self.t_ns, 0, [0.0] * 7, [0.0] * 7, [0.6, 0.0, self.z],
                                                    [0, 1, 0, 0], self.vel, [0.0] * 3, self.mode))
        if self.features_on:
            self.ctl.observe_features(Features(self.t_ns, 0, self.s[:2], self.s[2:], [0.0] * 4, [0.0] * 4,
                                               True, self.light_valid))
        if self.height_on:
            self.ctl.observe_height(Height(self.t_ns, 0, self.h, 0.05, True))
        v, _ = self.ctl.tick()
        self.cmds.append(v)
        return v

    def run(self, seconds: float) -> None:
        for _ in range(int(round(seconds * 30))):
            self.step()

    def submit(self, start=START, end=END, speed=5.0, line_id="L") -> str | None:
        return self.ctl.submit_target(Target(list(start), list(end), speed, line_id))

    @property
    def stage(self) -> str:
        return self.ctl.stage


@pytest.fixture
def fd() -> Feeder:
    f = Feeder()
    f.run(0.1)
    return f


def test_idle_commands_nothing(fd: Feeder) -> None:
    assert fd.stage == Stage.IDLE
    assert all(c is None for c in fd.cmds)


def test_idle_to_approach_to_scan_after_dwell() -> None:
    cfg = ServoConfig()
    cfg.stages.settle_filter_s = 0.0  # the raw error: the dwell alone decides
    fd = Feeder(cfg)
    fd.run(0.1)
    fd.s = [330.0, 230.0, 330.0, 250.0]
    fd.h = 5.0
    assert fd.submit() is None
    assert fd.stage == Stage.APPROACH
    fd.run(1.0)
    assert fd.stage == Stage.APPROACH  # features off target
    assert fd.cmds[-1] is not None and np.linalg.norm(fd.cmds[-1]) > 0
    fd.s, fd.h = START + START, 0.1  # settled
    fd.run(0.2)
    assert fd.stage == Stage.APPROACH  # dwell 0.3 s not over yet
    fd.run(0.2)
    assert fd.stage == Stage.SCAN


def test_settle_check_low_passes_the_error_so_single_noisy_frames_do_not_reset_the_dwell() -> None:
    cfg = ServoConfig()
    cfg.stages.approach_tol_px = 1.0
    fd = Feeder(cfg)
    fd.run(0.1)
    fd.h = 0.0
    fd.submit()
    rng = np.random.default_rng(0)
    for _ in range(60):  # 2 s on target with 0.5 px noise: |e| > 1 px in ~25 % of the frames
        fd.s = list(np.array(START + START) + rng.normal(0, 0.5, 4))
        fd.step()
    assert fd.stage == Stage.SCAN
    cfg.stages.settle_filter_s = 0.0
    raw = Feeder(cfg)
    raw.run(0.1)
    raw.submit()
    rng = np.random.default_rng(0)
    for _ in range(60):
        raw.s = list(np.array(START + START) + rng.normal(0, 0.5, 4))
        raw.step()
    assert raw.stage == Stage.APPROACH  # the unfiltered check keeps restarting the dwell


def test_approach_needs_the_height_band(fd: Feeder) -> None:
    fd.submit()
    fd.h = 0.8  # features on target but above the 0.5 mm band
    fd.run(1.0)
    assert fd.stage == Stage.APPROACH
    fd.h = -0.3
    fd.run(0.5)
    assert fd.stage == Stage.SCAN


def test_scan_drives_the_tip_along_the_line_and_finishes_with_retract_then_done(fd: Feeder) -> None:
    fd.submit()
    fd.run(0.5)
    assert fd.stage == Stage.SCAN
    fd.vel = [0.005, 0.0, 0.0]  # robot reports the set speed
    v = fd.step()
    assert v[0] == pytest.approx(0.005, rel=0.05) and abs(v[1]) < 5e-4  # feed-forward along +u = +x here
    # the tip moves along the line (2 px per frame); the image target rides with it
    for _ in range(600):
        fd.s = [fd.s[0] + 2.0, fd.s[1]] * 2
        fd.step()
        if fd.stage != Stage.SCAN:
            break
        assert fd.ctl.target_px()[0] == pytest.approx(min(fd.s[0], END[0]))  # held at the end
        assert 0 < fd.ctl.progress() <= 1  # 1 during the end dwell
    assert fd.stage == Stage.RETRACT and fd.ctl.reason == "scan complete"
    assert fd.s[0] >= END[0] - fd.ctl.cfg.stages.end_tol_px  # finished within the end tolerance
    assert fd.cmds[-1][2] > 0 and np.allclose(fd.cmds[-1][:2], 0)  # straight up
    for _ in range(200):
        fd.z += 0.01 / 30  # robot rises at the commanded 10 mm/s
        fd.step()
        if fd.stage != Stage.RETRACT:
            break
    assert fd.stage == Stage.DONE
    assert fd.cmds[-1] is None


def test_one_glitched_tip_frame_at_the_line_end_does_not_end_the_scan(fd: Feeder) -> None:
    fd.submit()
    fd.run(0.5)
    assert fd.stage == Stage.SCAN
    for _ in range(10):  # a few px along the line
        fd.s = [fd.s[0] + 2.0, fd.s[1]] * 2
        fd.step()
    on_line = list(fd.s)
    fd.s = END + on_line[2:]  # the tip detector jumps to the line's end for one frame (light stays)
    fd.step()
    fd.s = on_line
    fd.run(0.3)
    assert fd.stage == Stage.SCAN, fd.ctl.reason
    fd.s = END + END  # both features really at the end: complete after end_dwell_s
    fd.step()
    assert fd.stage == Stage.SCAN
    fd.run(fd.ctl.cfg.stages.end_dwell_s + 0.05)
    assert fd.stage == Stage.RETRACT and fd.ctl.reason == "scan complete"


def test_retract_ends_by_timeout_when_the_robot_cannot_rise(fd: Feeder) -> None:
    fd.submit()
    fd.ctl.abort("test")
    assert fd.stage == Stage.RETRACT
    fd.run(4.0)
    assert fd.stage == Stage.RETRACT
    fd.run(1.5)
    assert fd.stage == Stage.ABORTED and fd.ctl.reason == "test"


def test_scan_speed_loop_raises_the_feed_forward_when_the_tip_is_slow(fd: Feeder) -> None:
    fd.vel = [0.005, 0.0, 0.0]  # the robot moves at the set speed from the start
    fd.submit()
    fd.run(1.5)
    assert fd.stage == Stage.SCAN
    v_ok = float(np.linalg.norm(fd.cmds[-1][:2]))
    assert fd.ctl._scan.scale == pytest.approx(1.0, abs=0.02)
    fd.vel = [0.003, 0.0, 0.0]  # the tip is slower than commanded (say friction)
    fd.run(1.0)
    assert fd.ctl._scan.scale > 1.2 and np.linalg.norm(fd.cmds[-1][:2]) > 1.2 * v_ok


def test_the_scan_commands_the_feed_forward_on_the_very_step_the_approach_ends(fd: Feeder) -> None:
    fd.submit()
    while fd.stage == Stage.APPROACH:
        v = fd.step()
    assert fd.stage == Stage.SCAN and v is not None and v[0] > 0.003  # moving along +u at once


def test_scan_feedback_is_scaled_and_its_along_line_part_weighted_in_cartesian_space() -> None:
    def first_scan_step(along_gain: float, gain_scale: float, offset_px: list[float]) -> np.ndarray:
        cfg = ServoConfig()
        cfg.stages.scan_along_gain, cfg.stages.scan_gain_scale = along_gain, gain_scale
        f = Feeder(cfg)
        f.run(0.1)
        f.submit()
        while f.stage == Stage.APPROACH:
            f.step()
        f.vel = [0.005, 0.0, 0.0]
        f.s = [START[0] + offset_px[0], START[1] + offset_px[1]] * 2
        return f.step()

    # the tissue-plane direction of the line (+u here) is the feed-forward's: J⁺ [d; d], horizontal
    u = AnalyticJacobian(CAM, 0.57).inverse(np.array(START * 2)) @ np.array([1.0, 0.0, 1.0, 0.0])
    u[2] = 0.0
    u /= np.linalg.norm(u)
    for offset in ([-4.0, 0.0], [0.0, 4.0], [3.0, -3.0]):
        full = first_scan_step(1.0, 1.0, offset) - first_scan_step(1.0, 1.0, [0.0, 0.0])
        weak = first_scan_step(0.3, 1.0, offset) - first_scan_step(0.3, 1.0, [0.0, 0.0])
        assert weak @ u == pytest.approx(0.3 * (full @ u), rel=0.05, abs=1e-6)
        across = lambda v: v - (v @ u) * u  # noqa: E731
        assert np.allclose(across(weak), across(full), rtol=0.05, atol=1e-6)  # the tracking correction is kept
        half = first_scan_step(1.0, 0.5, offset) - first_scan_step(1.0, 0.5, [0.0, 0.0])
        assert np.allclose(half, 0.5 * full, rtol=0.05, atol=1e-6)


def test_scan_speed_loop_measures_the_3d_speed() -> None:
    rates = {}
    for three_d in (True, False):
        cfg = ServoConfig()
        cfg.stages.scan_speed_3d = three_d
        f = Feeder(cfg)
        f.run(0.1)
        f.submit()
        while f.stage == Stage.APPROACH:
            f.step()
        f.vel = [0.004, 0.0, 0.003]  # 5 mm/s along a slope: 4 mm/s horizontally
        f.run(2.0)
        rates[three_d] = f.ctl._scan.scale
    assert rates[True] == pytest.approx(1.0, abs=0.05)  # 3-D speed = set speed: no correction
    assert rates[False] > 1.15  # horizontal only: the loop speeds the feed-forward up


def test_a_tip_that_stops_progressing_stalls_the_scan(fd: Feeder) -> None:
    fd.submit()
    fd.run(0.5)
    assert fd.stage == Stage.SCAN
    fd.vel = [0.005, 0.0, 0.0]
    fd.run(3.0)  # the tip never moves: the target stays with it, the feed-forward keeps pushing
    assert fd.ctl.target_px()[0] == pytest.approx(START[0]) and fd.cmds[-1][0] > 0.003
    assert fd.stage == Stage.SCAN
    fd.run(2.5)  # no progress for 5 s
    assert fd.stage == Stage.RETRACT and "stalled" in fd.ctl.reason


def test_the_target_never_moves_back_along_the_line(fd: Feeder) -> None:
    fd.submit()
    fd.run(0.5)
    fd.s = [START[0] + 10.0, START[1]] * 2
    fd.step()
    fd.s = [START[0] + 4.0, START[1] + 1.0] * 2  # the tip slides back a little
    fd.step()
    assert fd.ctl.target_px() == pytest.approx([START[0] + 10.0, START[1]])
    assert fd.ctl._error[0] == pytest.approx(-6.0) and fd.ctl._error[1] == pytest.approx(1.0)


def test_scan_tracking_error_aborts(fd: Feeder) -> None:
    fd.submit()
    fd.run(0.5)
    assert fd.stage == Stage.SCAN
    on_line = list(fd.s)
    fd.s = [320.0, 320.0, 320.0, 320.0]  # 80 px off the line
    for _ in range(3):  # a glitch of 3 feature frames (0.1 s) is not a lost track
        fd.step()
    assert fd.stage == Stage.SCAN
    fd.s = on_line
    fd.step()
    fd.s = [320.0, 320.0, 320.0, 320.0]
    fd.run(0.25)  # persists past scan_abort_after_s (0.2 s)
    assert fd.stage == Stage.RETRACT and "tracking error" in fd.ctl.reason


def test_pressing_too_deep_aborts(fd: Feeder) -> None:
    fd.submit()
    fd.h = -6.0
    fd.step()
    assert fd.stage == Stage.RETRACT and "pressed in" in fd.ctl.reason


def test_approach_timeout_aborts() -> None:
    cfg = ServoConfig()
    cfg.stages.approach_timeout_s = 2.0
    fd = Feeder(cfg)
    fd.run(0.1)
    fd.s = [300.0, 200.0, 300.0, 220.0]
    fd.h = 10.0
    fd.submit()
    fd.run(1.9)
    assert fd.stage == Stage.APPROACH
    fd.run(0.3)
    assert fd.stage == Stage.RETRACT and "timed out" in fd.ctl.reason


def test_busy_targets_are_refused_and_terminal_stages_accept(fd: Feeder) -> None:
    assert fd.submit(line_id="a") is None
    assert "busy" in fd.submit(line_id="b")
    fd.ctl.abort("x", retract=False)
    assert fd.stage == Stage.ABORTED
    assert fd.submit(line_id="c") is None
    assert fd.ctl.line.line_id == "c"


@pytest.mark.parametrize(("what", "expect_abort_s"), [("features", 1.0), ("height", 1.0)])
def test_stale_inputs_hold_then_abort_and_retract(fd: Feeder, what: str, expect_abort_s: float) -> None:
    fd.s = [330.0, 230.0, 330.0, 250.0]
    fd.h = 10.0
    fd.submit()
    fd.run(0.5)
    assert np.linalg.norm(fd.cmds[-1]) > 0
    setattr(fd, f"{what}_on", False)
    fd.run(0.3)  # past hold_after_s = 0.2
    assert fd.stage == Stage.APPROACH
    assert np.array_equal(fd.cmds[-1], np.zeros(3))  # hold
    fd.run(0.3)  # past abort_after_s = 0.45
    assert fd.stage == Stage.RETRACT and f"{what} lost" in fd.ctl.reason
    assert fd.cmds[-1][2] > 0


def test_a_stream_that_stays_late_aborts_like_a_lost_one(fd: Feeder) -> None:
    """Features keep arriving, each 0.3 s old (older than hold_after_s, younger than
    abort_after_s): servo holds, then aborts and retracts abort_after_s after the last fresh one."""
    fd.s = [330.0, 230.0, 330.0, 250.0]
    fd.h = 10.0
    fd.submit()
    fd.run(0.5)
    fd.features_on = False
    late_s = 0.3
    held, t_late = [], fd.t_ns
    for _ in range(30):
        fd.ctl.observe_features(Features(fd.t_ns - s_to_ns(late_s), 0, fd.s[:2], fd.s[2:], [0.0] * 4,
                                         [0.0] * 4, True, True))
        fd.step()
        if fd.stage != Stage.APPROACH:
            break
        held.append(fd.cmds[-1])
    assert fd.stage == Stage.RETRACT and "features stale" in fd.ctl.reason
    gave_up_s = (fd.t_ns - t_late) / 1e9
    assert gave_up_s <= fd.ctl.cfg.safety.abort_after_s + 0.05
    assert all(np.array_equal(c, np.zeros(3)) for c in held[-5:])  # held still before giving up


def test_a_gap_in_the_robot_states_servo_processes_aborts_without_retract(fd: Feeder) -> None:
    """servo's own process stalled (no robot state processed for longer than robot_lost_s): it
    must not carry on commanding the line with what queued up meanwhile."""
    fd.s = [330.0, 230.0, 330.0, 250.0]
    fd.h = 10.0
    fd.submit()
    fd.run(0.5)
    assert fd.stage == Stage.APPROACH
    fd.t_ns += s_to_ns(fd.ctl.cfg.safety.robot_lost_s + 0.1)
    fd.step()
    assert fd.stage == Stage.ABORTED and "robot state gap" in fd.ctl.reason
    assert fd.cmds[-1] is None


def test_invalid_light_counts_as_missing(fd: Feeder) -> None:
    fd.submit()
    fd.light_valid = False
    fd.run(0.3)  # hold (past hold_after_s, before abort_after_s)
    assert np.array_equal(fd.cmds[-1], np.zeros(3))
    fd.run(0.3)
    assert "features lost" in fd.ctl.reason


def test_robot_lost_in_robot_time_stops_commanding(fd: Feeder) -> None:
    fd.submit()
    fd.run(0.2)
    fd.robot_on = False  # features keep coming, robot state does not
    fd.run(0.5)
    assert fd.stage == Stage.ABORTED and "robot_io lost" in fd.ctl.reason
    assert fd.cmds[-1] is None


def test_robot_lost_in_wall_time_stops_commanding(fd: Feeder) -> None:
    fd.submit()
    fd.run(0.2)
    fd.wall += 1.5  # the robot clock stopped: nothing arrives
    v, _ = fd.ctl.tick()
    assert v is None and fd.stage == Stage.ABORTED and "wall" in fd.ctl.reason


def test_robot_liveliness_gone_stops_commanding(fd: Feeder) -> None:
    fd.submit()
    fd.run(0.2)
    fd.ctl.set_robot_alive(False)
    assert fd.step() is None
    assert fd.stage == Stage.ABORTED and "liveliness" in fd.ctl.reason
    assert "liveliness" in fd.submit()  # and no new line starts


def test_estop_message_and_robot_modes_abort_without_retract(fd: Feeder) -> None:
    fd.submit()
    fd.ctl.on_estop(EStop(True, "operator"))
    assert fd.stage == Stage.ABORTED and "operator" in fd.ctl.reason
    fd.mode = RobotMode.ESTOP
    fd.step()
    assert "e-stop" in fd.submit()
    fd.mode = RobotMode.SERVO
    fd.step()
    fd.submit()
    fd.mode = RobotMode.PROTECTIVE_STOP
    fd.step()
    assert fd.stage == Stage.ABORTED and "protective stop" in fd.ctl.reason
    assert fd.cmds[-1] is None
    fd.mode = RobotMode.SERVO
    fd.step()
    fd.submit()
    fd.mode = RobotMode.ARM_FAULT  # the real arm's interface faulted (FRI): abort, refuse new lines
    fd.step()
    assert fd.stage == Stage.ABORTED and "arm fault" in fd.ctl.reason
    assert fd.cmds[-1] is None
    assert "arm fault" in fd.submit()


def test_target_refused_without_robot() -> None:
    ctl = ServoController(ServoConfig(), AnalyticJacobian(CAM, 0.57), wall_clock=lambda: 0.0)
    assert "no robot state" in ctl.submit_target(Target(START, END))
    assert ctl.stage == Stage.IDLE


def test_status_reports_stage_errors_and_beta(fd: Feeder) -> None:
    fd.s = [330.0, 230.0, 330.0, 250.0]
    fd.h = 8.0
    fd.submit(line_id="L7")
    fd.run(0.2)
    st = fd.ctl.status(seq=3)
    assert (st.stage, st.line_id, st.seq) == (Stage.APPROACH, "L7", 3)
    assert st.error_px == pytest.approx([10.0, -10.0, 10.0, 10.0])
    assert st.height_err_mm == pytest.approx(8.0 - fd.ctl.tuning().h_star_mm)  # h - h*
    assert 0.2 < st.beta < 1.0
    assert st.stamp_ns == fd.t_ns


def test_robot_clock_restart_aborts_and_old_features_are_ignored(fd: Feeder) -> None:
    fd.t_ns = s_to_ns(100.0)
    fd.run(0.5)
    fd.submit()
    fd.run(0.2)
    old_stamp = fd.t_ns
    fd.t_ns = 0  # robot_io reset: its clock starts again
    fd.features_on = False
    fd.step()
    assert fd.stage == Stage.ABORTED and "clock restarted" in fd.ctl.reason
    assert fd.ctl.now_ns() == fd.t_ns
    late = Features(old_stamp, 0, START, START, [0.0] * 4, [0.0] * 4, True, True)  # from before the reset
    fd.ctl.observe_features(late)
    assert fd.ctl.features is None and fd.ctl.implausible == 1
    assert fd.ctl.now_ns() == fd.t_ns
    fd.features_on = True
    fd.run(0.2)
    assert fd.submit(line_id="after-reset") is None


def test_the_height_is_carried_forward_by_the_robots_own_vertical_motion(fd: Feeder) -> None:
    """Perception's height lags (latency, slow networks under load): servo adds the tip's z
    change since the height's stamp, from RobotState, so it acts on where the probe is now."""
    fd.submit()
    fd.h, fd.z = 12.0, 0.112
    fd.run(0.2)
    assert fd.ctl.height_now_mm() == pytest.approx(12.0)
    fd.height_on = False  # the last height stays the one stamped here, at z = 112 mm
    for _ in range(6):  # 0.2 s descending at 30 mm/s: 6 mm down
        fd.z -= 0.001
        fd.step()
    assert fd.ctl.height_now_mm() == pytest.approx(6.0, abs=1e-6)
    assert fd.ctl._d_mm == pytest.approx(6.0, abs=0.5)  # the control step used it (last step: 7 mm)


def test_height_without_robot_history_is_the_measurement() -> None:
    cfg = ServoConfig()
    ctl = ServoController(cfg, AnalyticJacobian(CAM, 0.57))
    ctl.observe_height(Height(5_000_000_000, 0, 3.5, 0.05, True))
    assert ctl.height_now_mm() == 3.5


def test_perceptions_held_predictions_do_not_hide_the_motion(fd: Feeder) -> None:
    """Between network outputs perception publishes predictions (held after 0.15 s) with new
    stamps and old values: servo carries the last *measured* height forward instead."""
    fd.submit()
    fd.h, fd.z = 12.0, 0.112
    fd.run(0.2)
    fd.height_on = False
    for _ in range(6):
        fd.z -= 0.001
        fd.step()
        fd.ctl.observe_height(Height(fd.t_ns, 0, 12.0, 0.5, True, predicted=True))
    assert fd.ctl.height_now_mm() == pytest.approx(6.0, abs=1e-6)
