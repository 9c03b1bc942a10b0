"""The FRI backend in a closed loop: robot_io's real service with its ``iiwa`` code
(:class:`~services.robot_io.iiwa.IiwaFriArm`) against the stand-in FRI client API whose robot is
the MuJoCo twin (:mod:`services.robot_io.sim.fri_standin`), servo (shipped model) and the oracle
perception, over real Zenoh on loopback.

- the same line scanned on the ``sim`` backend and through FRI: both done, approach time and end
  point within 20 % of each other;
- a quality or session drop mid-scan: commanding stops in the FRI cycle that saw it, the arm is
  still within 150 ms of robot time, the fault is on drs/robot/state, servo aborts, and nothing
  moves again until ``clear`` (refused while the cause persists).
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
import pytest

from common.codec import decode
from common.schemas import ArmFault, RobotMode, RobotState, ServoStatus, Stage, Twist
from drs_scan.client import ClientError, SystemClient
from drs_scan.trials import TrialConfig, TrialRecord, run_trials
from drs_scan.twin_rig import closed_loop
from services.servo.config import ServoConfig
from tests.conftest import wait_for

pytestmark = pytest.mark.integration

SAMPLE = "rump_steak"
TRIAL = TrialConfig(trials=1, seed=3, line_length_mm=[20.0, 20.0], start_height_mm=[10.0, 12.0],
                    start_lateral_mm=6.0, trial_timeout_s=120.0)


def scan(backend: str) -> tuple[TrialRecord, Any]:
    with closed_loop(backend) as (client, _, arm):
        h_star = ServoConfig().mixer.tuning_for(SAMPLE).h_star_mm
        (rec,) = run_trials(client, SAMPLE, TRIAL, h_star_mm=h_star)
        return rec, arm


def test_a_line_through_the_fri_backend_matches_the_twin_backend():
    twin_rec, _ = scan("sim")
    fri_rec, arm = scan("iiwa-twin")
    for rec in (twin_rec, fri_rec):
        assert rec.final_stage == "done" and rec.result.success, (rec.servo_reason, rec.result.reason)
    t_twin, t_fri = twin_rec.result.approach_time_s, fri_rec.result.approach_time_s
    assert abs(t_fri - t_twin) <= 0.2 * t_twin, (t_twin, t_fri)
    end_twin, end_fri = twin_rec.series.tip_pos_m[-1], fri_rec.series.tip_pos_m[-1]
    line_m = TRIAL.line_length_mm[0] / 1000.0
    assert np.linalg.norm(end_fri - end_twin) <= 0.2 * line_m, (end_twin, end_fri)
    ctl = arm.controller
    assert len(ctl.log) > 1000 and arm.faults() == []  # thousands of FRI cycles, never a fault
    print(f"approach time twin {t_twin:.2f} s, FRI {t_fri:.2f} s; end points "
          f"{np.round(end_twin * 1000, 2).tolist()} / {np.round(end_fri * 1000, 2).tolist()} mm, "
          f"{1000 * np.linalg.norm(end_fri - end_twin):.2f} mm apart")


def drop_mid_scan(client: SystemClient, ctl: Any, change: dict[str, Any], stop: threading.Event) -> threading.Thread:
    """Watch servo's status; 0.5 s of robot time into its scan stage, apply ``change`` to the
    stand-in controller (from its next cycle)."""

    def watch() -> None:
        inbox = client.bus.subscribe(client.keys.servo_status, capacity=1000)
        scan_since: int | None = None
        while not stop.is_set():
            item = inbox.recv(timeout_s=0.2)
            if item is None:
                continue
            st = decode(item.payload, ServoStatus)
            if st.stage == Stage.SCAN:
                scan_since = st.stamp_ns if scan_since is None else scan_since
                if st.stamp_ns - scan_since >= 500_000_000:
                    ctl.schedule(**change)
                    return

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread


@pytest.mark.parametrize("drop", ["quality", "session"])
def test_a_drop_mid_scan_stops_the_arm_within_a_cycle_and_needs_a_reset(drop: str):
    from services.robot_io.sim.fri_standin import EConnectionQuality, ESessionState

    change = ({"quality": EConnectionQuality.FAIR} if drop == "quality"
              else {"session": ESessionState.MONITORING_READY})
    fault = ArmFault.QUALITY if drop == "quality" else ArmFault.SESSION
    restore = ({"quality": EConnectionQuality.EXCELLENT} if drop == "quality"
               else {"session": ESessionState.COMMANDING_ACTIVE})
    with closed_loop("iiwa-twin") as (client, robot, arm):
        ctl = arm.controller
        stop = threading.Event()
        watcher = drop_mid_scan(client, ctl, change, stop)
        states = client.bus.subscribe(client.keys.robot_state, capacity=100_000)
        h_star = ServoConfig().mixer.tuning_for(SAMPLE).h_star_mm
        try:
            (rec,) = run_trials(client, SAMPLE, TRIAL, h_star_mm=h_star)
        finally:
            stop.set()
            watcher.join(5.0)
        assert rec.final_stage == "aborted" and "arm fault" in rec.servo_reason, rec.servo_reason
        later = arm.time_ns() + 300_000_000
        wait_for(lambda: arm.time_ns() >= later, 30.0, what="0.3 s more robot time")
        log = list(ctl.log)
        key, value = next(iter(change.items()))
        started = next(k for k, r in enumerate(log) if r.session == ESessionState.COMMANDING_ACTIVE)
        i = next(k for k in range(started, len(log)) if getattr(log[k], key) == value)
        drop_ns, period_ns = log[i].stamp_ns, int(ctl.sample_time_s * 1e9)
        # moving just before the drop; from the drop cycle on no new position is sent
        assert np.linalg.norm(log[i - 1].tip_pos_m - log[i - 20].tip_pos_m) > 1e-4
        sent = [r.q_set_rad for r in log[i - 1:] if r.q_set_rad is not None]
        assert all(np.allclose(q, sent[0], atol=1e-7) for q in sent)
        # the arm is still from one cycle after the drop to 150 ms after it (and on)
        window = [r for r in log if drop_ns + period_ns <= r.stamp_ns <= drop_ns + 150_000_000]
        assert len(window) >= 29
        travel = max(float(np.linalg.norm(r.tip_pos_m - window[0].tip_pos_m)) for r in window)
        assert travel < 1e-6, travel
        moved = [r.stamp_ns for r, prev in zip(log[i:], log[i - 1:-1], strict=True)
                 if np.linalg.norm(r.tip_pos_m - prev.tip_pos_m) > 1e-9]
        last_ms = (max(moved, default=drop_ns) - drop_ns) / 1e6
        print(f"{drop}: drop at {drop_ns / 1e9:.3f} s, last tip motion {last_ms:.0f} ms after it, "
              f"travel over the next 150 ms {travel * 1e6:.3f} um")
        # the fault is on drs/robot/state
        seen = [decode(s.payload, RobotState) for s in states.drain()]
        faulted = [s for s in seen if fault in s.faults]
        assert faulted and faulted[0].mode == RobotMode.ARM_FAULT
        assert faulted[0].stamp_ns - drop_ns <= 2 * period_ns
        # nothing resumes: not when the cause is gone, not for a new command sequence
        with pytest.raises(ClientError, match="cannot clear the FRI fault"):
            client.robot("clear")
        ctl.schedule(**restore)
        held = arm.twin.tip_pose()[0].copy()
        now = arm.time_ns()
        for seq in range(20):
            client.bus.publish(client.keys.twist, Twist(stamp_ns=arm.time_ns(), seq=seq, linear_m_s=[0.005, 0, 0]))
            wait_for(lambda n=now + (seq + 1) * 10_000_000: arm.time_ns() >= n, 10.0, what="robot time")
        assert np.linalg.norm(arm.twin.tip_pose()[0] - held) < 1e-6
        assert robot.safety.rejected["arm_fault"] > 0
        # the explicit reset
        reply = client.robot("clear")
        assert reply["arm_faults_cleared"] == [fault]
        wait_for(lambda: arm.faults() == [], 5.0, what="fault cleared")
