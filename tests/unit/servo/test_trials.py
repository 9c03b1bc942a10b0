"""The trial runner (drs_scan.trials): plans, series assembly and a full trial against a scripted
system on a FakeBus (robot_io queries and truth, perception outputs, a servo that follows a
known script), so every score has a value known in advance."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np
import pytest

from common import codec
from common.bus import FakeBus, FakeHub
from common.config import apply_overrides, from_dict
from common.errors import ConfigError
from common.keys import Keys
from common.schemas import Features, Height, Reply, ServoStatus, SimTruth, Stage, Target
from drs_scan.client import SystemClient
from drs_scan.evaluation import EvalConfig
from drs_scan.trials import (
    SweepConfig,
    TargetRejected,
    TrialConfig,
    TrialsAborted,
    build_series,
    plan_sweeps,
    plan_trials,
    run_trials,
    stage_at,
    summary,
)
from services.servo.controller import ROBOT_TOKEN_GONE

KEYS = Keys()
CENTRE = (0.555, 0.045)
MS = 1_000_000


def test_sweeps_cover_the_region_in_alternating_rows() -> None:
    cfg = SweepConfig(region_half_mm=20.0, rows=3)
    sweeps = plan_sweeps(CENTRE, 5, cfg)
    assert len(sweeps) == 5 and all(len(path) == 6 for path in sweeps)
    pts = np.array([q for path in sweeps for q in path]) - CENTRE
    assert np.abs(pts).max() <= 0.020 + 1e-12  # inside the swept square
    for i, path in enumerate(sweeps):
        xy = np.array(path) - CENTRE
        along, across = (xy[:, 0], xy[:, 1]) if i % 2 == 0 else (xy[:, 1], xy[:, 0])
        np.testing.assert_allclose(np.abs(along), 0.020)  # every row spans the square
        np.testing.assert_allclose(across[0::2], across[1::2])  # rows straight along their axis
        assert np.all(np.diff(across[0::2]) > 0)  # row after row
        np.testing.assert_array_equal(np.sign(along[1::2] - along[0::2]), [1, -1, 1])  # a zig-zag
        length_mm = np.linalg.norm(np.diff(xy, axis=0), axis=1).sum() * 1e3
        assert 140 <= length_mm <= 150  # about 30 s at the operator's 5 mm/s
    rows_x = sorted(np.round((np.array(sweeps[0] + sweeps[2] + sweeps[4]) - CENTRE)[:, 1] * 1e3, 3))
    assert len(set(rows_x)) == 9  # passes shift their rows: together they fill the region
    with pytest.raises(ConfigError, match="rows must be >= 1"):
        SweepConfig(rows=0)
    with pytest.raises(ConfigError, match="region_half_mm > 0"):
        from_dict(EvalConfig, apply_overrides({}, ["sweep.region_half_mm=0"]))  # refused before any trial runs


def test_plans_are_deterministic_inside_the_sample_and_in_their_ranges() -> None:
    cfg = TrialConfig(trials=200, seed=5)
    plans = plan_trials("liver_phantom", CENTRE, cfg)
    assert plans == plan_trials("liver_phantom", CENTRE, cfg)
    assert plans != plan_trials("lamb_liver", CENTRE, cfg)
    assert plans[0] != plan_trials("liver_phantom", CENTRE, TrialConfig(trials=1, seed=6))[0]
    c = np.array(CENTRE)
    for p in plans:
        for end in (p.start_xy_m, p.end_xy_m):
            assert np.all(np.abs(np.array(end) - c) <= 0.025 + 1e-12)  # 35 - 10 mm margin
        assert np.all(np.abs(np.array(p.pose_xy_m) - c) <= 0.030 + 1e-12)
        assert np.all(np.abs(np.array(p.pose_xy_m) - np.array(p.start_xy_m)) <= 0.015 + 1e-12)
        assert 20.0 <= p.length_mm <= 40.0 and 5.0 <= p.pose_height_mm <= 35.0
    angles = [np.arctan2(p.end_xy_m[1] - p.start_xy_m[1], p.end_xy_m[0] - p.start_xy_m[0]) for p in plans]
    assert np.histogram(angles, bins=4, range=(-np.pi, np.pi))[0].min() > 20  # every direction
    assert len({p.line_id for p in plans}) == 200


def test_lines_that_cannot_fit_are_refused() -> None:
    with pytest.raises(ValueError, match="do not fit"):
        plan_trials("s", CENTRE, TrialConfig(line_length_mm=[20.0, 60.0]))


def test_stage_at_takes_the_latest_status_at_or_before_each_time() -> None:
    st = stage_at(np.array([0, 5, 10, 14, 20, 99]), np.array([5, 14, 20]), ["approach", "scan", "retract"])
    assert st == ["idle", "approach", "approach", "scan", "retract", "retract"]


def _truth(t_ns: int, x: float) -> SimTruth:
    return SimTruth(t_ns, 0, [x, 0.0], [x, 0.0], [x / 1000, 0.0, 0.1], [x / 1000, 0.0, 0.1], 0.0, 0.0, True, "s")


def test_series_start_at_the_acceptance_and_carry_the_stage() -> None:
    truth = [_truth(t * MS, t / 10) for t in range(0, 1000, 10)]
    statuses = [ServoStatus(200 * MS, 0, Stage.APPROACH, "L"), ServoStatus(500 * MS, 1, Stage.SCAN, "L"),
                ServoStatus(800 * MS, 2, Stage.DONE, "L")]
    series, force, status = build_series(truth, statuses, 200 * MS)
    assert series.t_s[0] == 0.0 and series.t_s[-1] == pytest.approx(0.79)
    assert series.stage[:30] == [Stage.APPROACH] * 30 and series.stage[30] == Stage.SCAN
    assert series.stage[-1] == Stage.DONE and len(force) == len(series.t_s)
    assert status.t_s.tolist() == pytest.approx([0.0, 0.3, 0.6])


class ScriptedSystem:
    """robot_io, perception and servo in one scripted thread on a 5 ms robot clock.

    Pixels: 2 px per mm of x/y around the sample centre, so a line is drawn and followed
    exactly. Servo's script: accept the target, approach for ``approach_s`` (straight to the
    line start in contact), scan the line at its speed, retract for 0.2 s, done."""

    def __init__(self, hub: FakeHub, approach_s: float = 1.2, wall_step_s: float = 0.0005) -> None:
        self.bus = FakeBus(hub)
        self.t_ns = 0
        self.pos = np.array([CENTRE[0], CENTRE[1], 0.13])
        self.approach_s, self.wall_step_s = approach_s, wall_step_s
        self.queries = {c: self.bus.queryable(KEYS.robot_cmd(c)) for c in ("sample", "place")}
        self.targets = self.bus.subscribe(KEYS.target, capacity=16)
        self.script: list[tuple[int, str, np.ndarray]] = []  # (robot time, stage, tip position)
        self.line_id = ""
        self.stage = Stage.IDLE
        self.reason = ""
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.truth_seq = 0
        self.placements = 0
        self.lose_truth: Callable[[int, str], bool] = lambda _t_ns, _stage: False
        """(robot time, stage) → this truth message is lost on its way (its ``seq`` is used up)."""

    def px(self, pos: np.ndarray) -> list[float]:
        return [320.0 + 2000.0 * (pos[0] - CENTRE[0]), 240.0 + 2000.0 * (pos[1] - CENTRE[1])]

    def world(self, px: list[float]) -> np.ndarray:
        return np.array([CENTRE[0] + (px[0] - 320.0) / 2000.0, CENTRE[1] + (px[1] - 240.0) / 2000.0, 0.1])

    def _loop(self) -> None:
        while not self.stop.is_set():
            self._step()

    def _step(self) -> None:
        """One 5-ms step of the robot clock: queries, streams, the script."""
        self.t_ns += 5 * MS
        self._serve()
        if self.t_ns % (10 * MS) == 0:
            h = (self.pos[2] - 0.1) * 1000.0
            if not self.lose_truth(self.t_ns, self.stage):
                self.bus.publish(KEYS.sim_truth, SimTruth(self.t_ns, self.truth_seq, self.px(self.pos),
                                                          self.px(self.pos), list(self.pos), list(self.pos), h, 0.2,
                                                          True, "s"))
            self.truth_seq += 1
            self.bus.publish(KEYS.features, Features(self.t_ns, 0, self.px(self.pos), self.px(self.pos),
                                                     [0.0] * 4, [0.0] * 4, True, True))
            self.bus.publish(KEYS.height, Height(self.t_ns, 0, h, 0.05, True))
        changed = self._advance()
        if changed or self.t_ns % (50 * MS) == 0:
            self.bus.publish(KEYS.servo_status, ServoStatus(self.t_ns, 0, self.stage, self.line_id, self.reason))
        time.sleep(self.wall_step_s)

    def _advance(self) -> bool:
        """Follow the script; True on a stage change."""
        changed = False
        while self.script and self.script[0][0] <= self.t_ns:
            _, stage, pos = self.script.pop(0)
            self.pos = pos
            changed, self.stage = changed or stage != self.stage, stage
        return changed

    def _serve(self) -> None:
        for q in self.queries["sample"].drain():
            q.reply(Reply(True, data={"tip_pos_m": [CENTRE[0], CENTRE[1], 0.13]}))
        for q in self.queries["place"].drain():
            a = q.request().args
            self.pos = np.array([a["x_m"], a["y_m"], 0.1 + a["height_mm"] / 1000.0])
            self.placements += 1
            q.reply(Reply(True, data={"time_ns": self.t_ns}))
        for item in self.targets.drain():
            self._plan(codec.decode_text_or_msgpack(item.payload, Target))

    def _plan(self, t: Target) -> None:
        self.line_id, self.stage = t.line_id, Stage.APPROACH
        a, b = self.world(t.start_px), self.world(t.end_px)
        start, step = self.pos.copy(), 5 * MS
        n_app = int(self.approach_s * 1e9 / step)
        times = [self.t_ns + step * (i + 1) for i in range(10**6)]
        script = [(times[i], Stage.APPROACH, start + (a - start) * (i + 1) / n_app) for i in range(n_app)]
        n_scan = int(np.linalg.norm(b - a) / (t.speed_mm_s / 1000.0) * 1e9 / step)
        script += [(times[n_app + i], Stage.SCAN, a + (b - a) * (i + 1) / n_scan) for i in range(n_scan)]
        k = n_app + n_scan
        script += [(times[k + i], Stage.RETRACT, b + np.array([0, 0, 0.001 * i])) for i in range(40)]
        script.append((times[k + 40], Stage.DONE, b + np.array([0, 0, 0.04])))
        self.script = script
        self.bus.publish(KEYS.servo_status, ServoStatus(self.t_ns, 0, self.stage, self.line_id))


@pytest.fixture
def system():
    hub = FakeHub()
    sim = ScriptedSystem(hub)
    sim.thread.start()
    try:
        yield sim, SystemClient(FakeBus(hub), KEYS)
    finally:
        sim.stop.set()
        sim.thread.join(timeout=5)


def test_a_full_trial_is_scored_with_the_values_of_the_script(system) -> None:
    sim, client = system
    cfg = TrialConfig(trials=2, seed=1, speed_mm_s=5.0)
    records = run_trials(client, "liver_phantom", cfg)
    assert len(records) == 2
    for rec in records:
        r = rec.result
        assert r.success, r.reason
        assert rec.final_stage == Stage.DONE
        # servo's script: 1.2 s of approach, then the scan (stage sampled by 10 ms truth)
        assert r.approach_time_s == pytest.approx(1.2, abs=0.02)
        # the first truth sample of the scan is the line start or one 5-ms script step past it
        # (0.05 px at 5 mm/s and 2 px/mm), depending on the phase of the 10-ms truth stream
        assert r.approach_end_px < 0.06 and r.approach_height_err_mm < 1e-6
        assert r.track_err_tip_px.max() < 1e-6 and r.track_err_light_px.max() < 1e-6
        assert np.median(r.speed_mm_s) == pytest.approx(5.0, rel=0.02)
        assert r.coverage > 0.99
        # the line drawn is the planned one, in the scripted camera's pixels
        assert rec.start_px == pytest.approx(sim.px(np.array([*rec.plan.start_xy_m, 0.1])), abs=1e-9)
        assert 0.0 <= rec.series.t_s[0] < 0.011 and rec.status.stage[0] == Stage.APPROACH
    s = summary(records)
    assert s["trials"] == 2 and s["success_rate"] == 1.0 and len(s["rows"]) == 2
    assert s["rows"][0]["line_id"] == records[0].plan.line_id


def test_messages_lost_during_a_trial_are_counted_and_those_before_it_are_not(system) -> None:
    sim, client = system
    lost_in_scan: dict[str, int] = {}
    lost_before: list[int] = []

    def lose(t_ns: int, stage: str) -> bool:
        """Every other truth message before the runner placed the tip for the first time (what
        waits in its inbox then is dropped before the target), and the first three of each
        line's scan."""
        if sim.placements == 0 and t_ns % (20 * MS) == 0:
            lost_before.append(t_ns)
            return True
        if stage == Stage.SCAN and lost_in_scan.get(sim.line_id, 0) < 3:
            lost_in_scan[sim.line_id] = lost_in_scan.get(sim.line_id, 0) + 1
            return True
        return False

    sim.lose_truth = lose
    deadline = time.monotonic() + 10.0
    while len(lost_before) < 3 and time.monotonic() < deadline:  # some lost before anything runs
        time.sleep(0.001)
    assert len(lost_before) >= 3
    records = run_trials(client, "liver_phantom", TrialConfig(trials=2, seed=1, speed_mm_s=5.0))
    assert all(r.result.success for r in records)
    assert [r.missed_messages for r in records] == [{KEYS.sim_truth: 3}] * 2
    assert [row["missed_messages"] for row in summary(records)["rows"]] == [{KEYS.sim_truth: 3}] * 2


def test_a_rejected_target_raises_with_servo_reason_and_is_not_run_again() -> None:
    hub = FakeHub()
    sim = ScriptedSystem(hub)
    sim._plan = lambda t: sim.bus.publish(  # type: ignore[method-assign]
        KEYS.servo_status, ServoStatus(sim.t_ns, 0, Stage.IDLE, "", f"target {t.line_id!r} rejected: busy",
                                         refusal="busy", refused_line_id=t.line_id))
    recoveries: list[int] = []
    sim.thread.start()
    try:
        with pytest.raises(TargetRejected, match="rejected: busy"):
            run_trials(SystemClient(FakeBus(hub), KEYS), "liver_phantom", TrialConfig(trials=1),
                       recover=lambda: str(recoveries.append(1)))
    finally:
        sim.stop.set()
        sim.thread.join(timeout=5)
    assert recoveries == []  # the plan was refused, the system is fine: nothing to recover


class CrashingSystem(ScriptedSystem):
    """The scripted system whose robot_io "crashes" half-way through the approach of the
    ``crash_on``-th target: servo aborts the line (as it does when robot_io's token goes), then
    truth, perception and status fall silent until :meth:`restart`, which starts the robot clock
    over from zero, as a restarted twin does."""

    def __init__(self, hub: FakeHub, crash_on: int) -> None:
        super().__init__(hub)
        self.hub, self.crash_on, self.targets_seen, self.restarts = hub, crash_on, 0, 0
        self.down = threading.Event()
        self.crash_at_ns: int | None = None

    def _plan(self, t: Target) -> None:
        super()._plan(t)
        self.targets_seen += 1
        if self.targets_seen == self.crash_on:
            at = self.t_ns + int(self.approach_s * 1e9 / 2)
            self.script = [step for step in self.script if step[0] < at]
            self.script.append((at, Stage.ABORTED, self.script[-1][2]))
            self.crash_at_ns = at

    def _loop(self) -> None:
        while not self.stop.is_set():
            if self.down.is_set():
                time.sleep(0.001)
                continue
            if self.crash_at_ns is not None and self.t_ns > self.crash_at_ns + 20 * MS:
                self.crash_at_ns = None
                self.down.set()  # the abort is out; now the process is gone
                continue
            self._step()

    def _advance(self) -> bool:
        changed = super()._advance()
        self.reason = ROBOT_TOKEN_GONE if self.stage == Stage.ABORTED else ""
        return changed

    def restart(self) -> str:
        """The supervisor's restart, as the campaign's ``recover`` sees it: once the process is
        gone (servo's abort came first), it runs again."""
        assert self.down.wait(timeout=10.0), "recovery asked for while nothing crashed"
        self.t_ns, self.stage, self.line_id, self.script = 0, Stage.IDLE, "", []
        self.restarts += 1
        self.down.clear()
        return "robot_io restarted (pid 1 -> 2)"


def _crashing(crash_on: int) -> CrashingSystem:
    sim = CrashingSystem(FakeHub(), crash_on)
    sim.thread.start()
    return sim


def test_a_trial_the_robot_crashed_in_is_run_again_after_recovery() -> None:
    sim = _crashing(crash_on=1)
    cfg = TrialConfig(trials=2, seed=1, ready_timeout_s=2.0)
    try:
        records = run_trials(SystemClient(FakeBus(sim.hub), KEYS), "liver_phantom", cfg, recover=sim.restart)
    finally:
        sim.stop.set()
        sim.thread.join(timeout=5)
    plans = plan_trials("liver_phantom", CENTRE, cfg)
    assert sim.restarts == 1 and len(records) == 2
    first, second = records
    assert first.plan.line_id == f"{plans[0].line_id}-retry1" and first.plan.start_xy_m == plans[0].start_xy_m
    assert first.result.success and first.final_stage == Stage.DONE  # the rerun, on the restarted clock
    assert first.t0_ns < 2_000 * MS  # the clock started over from zero
    (err,) = first.system_errors
    assert err.startswith(f"{plans[0].line_id}: servo aborted") and ROBOT_TOKEN_GONE in err
    assert err.endswith("(recovery: robot_io restarted (pid 1 -> 2))")
    assert second.plan == plans[1] and second.system_errors == [] and second.result.success
    assert [r["system_errors"] for r in summary(records)["rows"]] == [[err], []]


def test_when_the_retries_run_out_the_finished_trials_come_with_the_error() -> None:
    sim = _crashing(crash_on=2)
    cfg = TrialConfig(trials=3, seed=1, ready_timeout_s=2.0, system_retries=0)
    try:
        with pytest.raises(TrialsAborted, match=f"{ROBOT_TOKEN_GONE}") as info:
            run_trials(SystemClient(FakeBus(sim.hub), KEYS), "liver_phantom", cfg, recover=sim.restart)
    finally:
        sim.stop.set()
        sim.thread.join(timeout=5)
    assert sim.restarts == 0
    (done,) = info.value.records
    assert done.plan == plan_trials("liver_phantom", CENTRE, cfg)[0] and done.result.success

