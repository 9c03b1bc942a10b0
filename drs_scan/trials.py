"""Closed-loop approach + scan trials on an already launched twin system, scored with truth.

The evaluation tool of servo on the digital twin (``drs eval`` and ``drs twin-trials`` call it).
It needs robot_io on the twin (``drs/sim/truth``), a perception (the real one or the oracle,
:mod:`drs_scan.oracle`) and servo, all on one bus. For each trial it

1. draws a random line inside the sample (length ``line_length_mm``, any direction, at least
   ``line_margin_mm`` inside the footprint) and a random start pose of the tip
   (``start_height_mm`` above the surface, within ``start_lateral_mm`` of the line start in x
   and y, over the sample);
2. finds the line's pixels with :meth:`SystemClient.surface_pixel` (the probe placed at each end
   in contact, the light centre read from truth), then places the tip at the start pose;
3. waits for perception outputs stamped after the placement, sends the line to servo as a
   :class:`~common.schemas.Target` and records servo status and simulation truth until servo
   reports ``done`` or ``aborted`` for that line (or rejects it);
4. scores the trial with :func:`drs_scan.metrics.score_trial` (robot time from the target's
   acceptance by servo; truth pixels, positions and contact height).

A trial the system stops answering in (a service crashed: its stream ends, a query times out),
or one servo aborted because robot_io went away (:data:`services.servo.controller.ROBOT_GONE`),
is run again, under a line id of its own (``<line_id>-retry<k>``), once the caller's ``recover``
says the system is whole again, up to ``TrialConfig.system_retries`` times; the record keeps
what went wrong before (``TrialRecord.system_errors``). A target servo rejects is not retried.
When the retries run out, :class:`TrialsAborted` carries the trials already finished.

The plans depend only on ``(seed, sample, index)``: every estimator or setting run with the same
:class:`TrialConfig` sees the same lines and start poses. Measured values come from message
stamps (robot clock); the wall-time timeouts only guard against a process that stopped.
"""

from __future__ import annotations

import logging
import time
import zlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from common import codec
from common.bus import Inbox
from common.clock import NS_PER_S
from common.errors import ConfigError, DrsError
from common.schemas import RobotState, ServoStatus, SimTruth, Stage, Target
from services.servo.controller import ROBOT_GONE

from .client import ClientError, SystemClient
from .metrics import TrialResult, TrialSeries, score_trial, summarise

log = logging.getLogger(__name__)

TERMINAL = (Stage.DONE, Stage.ABORTED)


class TargetRejected(ClientError):
    """servo rejected a trial's target (its reason in the message): the plan, not the system."""


class TrialsAborted(ClientError):
    """The system stopped answering and could not be recovered within the retries; ``records``
    are the trials finished before."""

    def __init__(self, message: str, records: list[TrialRecord]) -> None:
        super().__init__(message)
        self.records = records


@dataclass
class TrialConfig:
    """How trials are drawn and run. Lengths in mm on the sample surface, world x/y axes."""

    trials: int = 10
    seed: int = 0
    line_length_mm: list[float] = field(default_factory=lambda: [20.0, 40.0])
    start_height_mm: list[float] = field(default_factory=lambda: [5.0, 35.0])
    start_lateral_mm: float = 15.0
    """The start pose is within +- this of the line start, in x and in y."""
    sample_half_size_mm: float = 35.0
    """Half the edge of a sample's square footprint (the twin's samples are 70 mm)."""
    line_margin_mm: float = 10.0
    """Both line ends stay this far inside the footprint."""
    start_margin_mm: float = 5.0
    """The start pose stays this far inside the footprint (the probe never starts over an edge)."""
    speed_mm_s: float = 5.0
    ready_timeout_s: float = 30.0
    """Wall time to wait for perception outputs after a placement."""
    trial_timeout_s: float = 300.0
    """Wall time one trial may take before the system is declared stuck (ClientError)."""
    line_px: list[float] = field(default_factory=list)
    """A fixed line ``[u1, v1, u2, v2]`` (scene pixels) for every trial instead of the planned
    ones; the start poses are still drawn (around the planned line starts, on the sample)."""
    system_retries: int = 1
    """How many times a trial is run again after the system stopped answering in it (only with
    a ``recover`` callback: :func:`run_trials`)."""


@dataclass
class TrialPlan:
    """One trial's set-up: line ends on the surface and the tip's start pose (world, m)."""

    index: int
    sample_id: str
    line_id: str
    start_xy_m: tuple[float, float]
    end_xy_m: tuple[float, float]
    pose_xy_m: tuple[float, float]
    pose_height_mm: float

    @property
    def length_mm(self) -> float:
        """Length of the line on the surface (x/y), mm."""
        return float(np.hypot(self.end_xy_m[0] - self.start_xy_m[0], self.end_xy_m[1] - self.start_xy_m[1]) * 1e3)


@dataclass
class StatusSeries:
    """Servo status during a trial (robot time in s from the target's acceptance)."""

    t_s: np.ndarray
    stage: list[str]
    beta: np.ndarray
    error_px: np.ndarray  # (N, 4): tip u, v, light u, v minus the image target
    height_err_mm: np.ndarray
    progress: np.ndarray


@dataclass
class RobotSeries:
    """What robot_io reported during a trial (robot time in s from the target's acceptance):
    its mode, whether its command watchdog had tripped (no fresh twist for 100 ms: servo or the
    bus fell behind) and the commanded tip speed (mm/s)."""

    t_s: np.ndarray
    mode: list[str]
    watchdog: np.ndarray
    cmd_speed_mm_s: np.ndarray

    @classmethod
    def from_states(cls, states: list[RobotState], t0_ns: int) -> RobotSeries:
        """From the RobotState messages stamped at or after ``t0_ns``."""
        states = sorted((r for r in states if r.stamp_ns >= t0_ns), key=lambda r: r.stamp_ns)
        return cls(np.array([(r.stamp_ns - t0_ns) / NS_PER_S for r in states], float), [r.mode for r in states],
                   np.array(["watchdog" in r.faults for r in states], bool),
                   np.array([np.linalg.norm(r.cmd_vel_m_s) * 1e3 for r in states], float))

    def watchdog_s(self, until_s: float) -> float:
        """Robot time (s) with the watchdog tripped before ``until_s``."""
        if len(self.t_s) < 2:
            return 0.0
        dt = np.diff(self.t_s, append=self.t_s[-1])
        return float(dt[self.watchdog & (self.t_s < until_s)].sum())


@dataclass
class TrialRecord:
    """Everything about one trial: its plan, the line in pixels, the scores and the raw series."""

    plan: TrialPlan
    start_px: np.ndarray
    end_px: np.ndarray
    h_star_mm: float
    final_stage: str
    servo_reason: str
    t0_ns: int
    """Robot time of the target's acceptance (series times are relative to it)."""
    result: TrialResult
    series: TrialSeries
    force_n: np.ndarray
    """Contact force on the probe (truth) at each series sample."""
    status: StatusSeries
    robot: RobotSeries
    system_errors: list[str] = field(default_factory=list)
    """What stopped earlier attempts of this trial and what recovery found (empty: first run)."""
    missed_messages: dict[str, int] = field(default_factory=dict)
    """Key → truth, robot-state and servo-status messages published during the trial that never
    reached the runner (gaps in their publishers' ``seq``): what the scored series lack."""

    def active_until_s(self) -> float:
        """End of approach + scan (the start of the retract), s from the acceptance."""
        stage = np.asarray(self.status.stage)
        later = np.flatnonzero(np.isin(stage, (Stage.RETRACT, *TERMINAL)))
        return float(self.status.t_s[later[0]]) if later.size else float("inf")

    def row(self) -> dict[str, Any]:
        """A JSON-able summary line of the trial."""
        r = self.result
        f = lambda x: None if not np.isfinite(x) else round(float(x), 4)  # noqa: E731
        scan = np.asarray(self.series.stage) == Stage.SCAN
        return {
            "index": self.plan.index, "sample_id": self.plan.sample_id, "line_id": self.plan.line_id,
            "success": bool(r.success), "reason": r.reason, "final_stage": self.final_stage,
            "servo_reason": self.servo_reason, "line_length_mm": round(self.plan.length_mm, 2),
            "start_height_mm": round(self.plan.pose_height_mm, 2),
            "start_offset_mm": [round((self.plan.pose_xy_m[i] - self.plan.start_xy_m[i]) * 1e3, 2) for i in (0, 1)],
            "start_px": [round(float(x), 2) for x in self.start_px],
            "end_px": [round(float(x), 2) for x in self.end_px],
            "approach_time_s": f(r.approach_time_s), "approach_end_px": f(r.approach_end_px),
            "approach_height_err_mm": f(r.approach_height_err_mm),
            "track_err_tip_px_mean": f(float(np.mean(r.track_err_tip_px))) if r.track_err_tip_px.size else None,
            "track_err_light_px_mean": f(float(np.mean(r.track_err_light_px))) if r.track_err_light_px.size else None,
            "speed_mm_s_mean": f(float(np.mean(r.speed_mm_s))) if r.speed_mm_s.size else None,
            "speed_mm_s_std": f(float(np.std(r.speed_mm_s))) if r.speed_mm_s.size else None,
            "coverage": round(float(r.coverage), 3),
            "scan_height_mm_mean": f(float(np.mean(self.series.contact_height_mm[scan]))) if scan.any() else None,
            "final_height_mm": f(float(self.series.contact_height_mm[-1])) if len(self.series.t_s) else None,
            "min_height_mm": f(float(np.min(self.series.contact_height_mm))) if len(self.series.t_s) else None,
            "max_force_n": f(float(np.max(self.force_n))) if self.force_n.size else None,
            "duration_s": f(float(self.series.t_s[-1])) if len(self.series.t_s) else None,
            "watchdog_s": round(self.robot.watchdog_s(self.active_until_s()), 3),
            "system_errors": list(self.system_errors),
            "missed_messages": dict(self.missed_messages),
        }


# ---------------------------------------------------------------------------- plans


def _rng(seed: int, sample_id: str) -> np.random.Generator:
    return np.random.default_rng([int(seed), zlib.crc32(sample_id.encode())])


@dataclass
class SweepConfig:
    """The hand-held baseline's passes: each one covers the region where the trials' lines lie in
    a boustrophedon sweep, as the seed's operator "covered the selected region in approximately
    30 s" (rows of 2 ``region_half_mm``, about 150 mm of path at the operator's 5 mm/s)."""

    region_half_mm: float = 20.0
    """Half the edge of the swept square, centred on the sample (the trials' lines lie within
    ``sample_half_size_mm - line_margin_mm`` = 25 mm of the centre, mostly nearer)."""
    rows: int = 3
    """Rows per pass. Successive passes alternate the row direction (x, y) and shift the rows
    by a fraction of their spacing, so that the passes together cover the region evenly."""

    def __post_init__(self) -> None:
        if self.rows < 1 or not self.region_half_mm > 0:
            raise ConfigError(f"sweep: rows must be >= 1 and region_half_mm > 0, "
                              f"got {self.rows}, {self.region_half_mm}")


def plan_sweeps(centre_xy_m: tuple[float, float], passes: int, cfg: SweepConfig) -> list[list[tuple[float, float]]]:
    """The waypoints (world x, y in m) of each hand-held pass: ``cfg.rows`` rows across the square
    of half edge ``cfg.region_half_mm`` around ``centre_xy_m``, joined at alternate ends. Pass
    ``i`` runs its rows along x for even ``i``, along y for odd ``i``, at offsets
    ``(k + (i + 0.5) / passes) * spacing`` from the square's edge (``spacing = 2 half / rows``)."""
    half = cfg.region_half_mm / 1000.0
    spacing = 2.0 * half / cfg.rows
    out = []
    for i in range(passes):
        frac = (i + 0.5) / passes
        pts: list[tuple[float, float]] = []
        for k in range(cfg.rows):
            across = -half + (k + frac) * spacing
            ends = (-half, half) if k % 2 == 0 else (half, -half)
            for along in ends:
                a, b = (along, across) if i % 2 == 0 else (across, along)
                pts.append((centre_xy_m[0] + a, centre_xy_m[1] + b))
        out.append(pts)
    return out


def plan_trials(sample_id: str, centre_xy_m: Iterable[float], cfg: TrialConfig) -> list[TrialPlan]:
    """``cfg.trials`` random lines and start poses on the sample centred at ``centre_xy_m``
    (deterministic for ``(cfg.seed, sample_id)``)."""
    cx, cy = (float(v) for v in centre_xy_m)
    rng = _rng(cfg.seed, sample_id)
    line_half = (cfg.sample_half_size_mm - cfg.line_margin_mm) / 1e3
    pose_half = (cfg.sample_half_size_mm - cfg.start_margin_mm) / 1e3
    lo_len, hi_len = (v / 1e3 for v in cfg.line_length_mm)
    if hi_len > 2 * line_half:
        raise ValueError(f"lines of {hi_len * 1e3:.0f} mm do not fit {2 * line_half * 1e3:.0f} mm inside the sample")
    plans = []
    for i in range(cfg.trials):
        length = float(rng.uniform(lo_len, hi_len))
        while True:  # rejection sampling: both ends inside
            angle = float(rng.uniform(0.0, 2 * np.pi))
            start = rng.uniform(-line_half, line_half, 2)
            end = start + length * np.array([np.cos(angle), np.sin(angle)])
            if np.all(np.abs(end) <= line_half):
                break
        lat = cfg.start_lateral_mm / 1e3
        while True:
            pose = start + rng.uniform(-lat, lat, 2)
            if np.all(np.abs(pose) <= pose_half):
                break
        height = float(rng.uniform(cfg.start_height_mm[0], cfg.start_height_mm[1]))
        plans.append(TrialPlan(i, sample_id, f"{sample_id}-s{cfg.seed}-{i:03d}",
                               (cx + float(start[0]), cy + float(start[1])), (cx + float(end[0]), cy + float(end[1])),
                               (cx + float(pose[0]), cy + float(pose[1])), height))
    return plans


# ---------------------------------------------------------------------------- series


def stage_at(times_ns: np.ndarray, status_ns: np.ndarray, status_stage: list[str],
             before: str = Stage.IDLE) -> list[str]:
    """Servo stage in force at each of ``times_ns``: the stage of the latest status stamped at or
    before it (``before`` ahead of the first status). ``status_ns`` must be sorted."""
    idx = np.searchsorted(status_ns, times_ns, side="right") - 1
    return [status_stage[i] if i >= 0 else before for i in idx]


def build_series(truth: list[SimTruth], statuses: list[ServoStatus],
                 t0_ns: int) -> tuple[TrialSeries, np.ndarray, StatusSeries]:
    """Trial series (truth with the servo stage at each sample), contact forces and the status
    series, all from ``t0_ns`` on and in seconds from it."""
    truth = sorted((t for t in truth if t.stamp_ns >= t0_ns), key=lambda t: t.stamp_ns)
    statuses = sorted((s for s in statuses if s.stamp_ns >= t0_ns), key=lambda s: s.stamp_ns)
    t_ns = np.array([t.stamp_ns for t in truth], np.int64)
    st_ns = np.array([s.stamp_ns for s in statuses], np.int64)
    st_stage = [s.stage for s in statuses]
    series = TrialSeries(
        t_s=(t_ns - t0_ns) / NS_PER_S,
        tip_px=np.array([t.tip_px for t in truth], float).reshape(-1, 2),
        light_px=np.array([t.light_px for t in truth], float).reshape(-1, 2),
        tip_pos_m=np.array([t.tip_pos_m for t in truth], float).reshape(-1, 3),
        contact_height_mm=np.array([t.contact_height_mm for t in truth], float),
        stage=stage_at(t_ns, st_ns, st_stage, Stage.APPROACH),
    )
    force = np.array([t.contact_force_n for t in truth], float)
    status = StatusSeries(
        t_s=(st_ns - t0_ns) / NS_PER_S, stage=st_stage, beta=np.array([s.beta for s in statuses], float),
        error_px=np.array([s.error_px if len(s.error_px) == 4 else [np.nan] * 4 for s in statuses],
                          float).reshape(-1, 4),
        height_err_mm=np.array([s.height_err_mm for s in statuses], float),
        progress=np.array([s.progress for s in statuses], float),
    )
    return series, force, status


# ---------------------------------------------------------------------------- running


class TrialRunner:
    """Runs trials through a :class:`SystemClient` (one bus, one system at a time)."""

    def __init__(self, client: SystemClient, cfg: TrialConfig) -> None:
        self.client = client
        self.cfg = cfg
        keys = client.keys
        self.truth = client.truth_inbox()
        self.status = client.bus.subscribe(keys.servo_status, capacity=8192)
        self.features = client.bus.subscribe(keys.features, capacity=64)
        self.height = client.bus.subscribe(keys.height, capacity=64)
        self.states = client.bus.subscribe(keys.robot_state, capacity=8192)
        self.decoder = codec.DecodeCounter(log)
        """Decodes what one trial records (a fresh one from the drains before each target on, so
        its ``missed`` is what the trial's series lack, not what the runner dropped itself)."""

    def _decode_all(self, inbox: Inbox, cls: type, wait_s: float = 0.0) -> list[Any]:
        """Every message waiting in ``inbox`` (after waiting up to ``wait_s`` wall for the first)."""
        first = inbox.recv(timeout_s=wait_s) if wait_s > 0 else None
        out: list[Any] = []
        for item in ([first] if first is not None else []) + inbox.drain():
            msg = self.decoder.decode(item.key, item.payload, cls)
            if msg is not None:
                out.append(msg)
        return out

    def _wait_perception(self, after_ns: int) -> None:
        """Wait for perception to lock on after the placement at ``after_ns`` (robot time)."""
        self.client.wait_perception_locked(self.features, self.height, after_ns, self.cfg.ready_timeout_s)

    def _wait_servo_idle(self) -> None:
        """Wait until servo accepts targets (idle, done or aborted)."""
        self.client.wait_message(self.status, ServoStatus, lambda s: s.stage in (Stage.IDLE, *TERMINAL),
                                 self.cfg.ready_timeout_s, "servo to be idle")

    def run_one(self, plan: TrialPlan, h_star_mm: float) -> TrialRecord:
        """Run one planned trial (see the module docstring)."""
        c = self.client
        if self.cfg.line_px:
            if len(self.cfg.line_px) != 4:
                raise ValueError(f"line_px needs 4 numbers (u1, v1, u2, v2), got {self.cfg.line_px}")
            start_px, end_px = np.asarray(self.cfg.line_px[:2], float), np.asarray(self.cfg.line_px[2:], float)
        else:
            start_px = c.surface_pixel(*plan.start_xy_m)
            end_px = c.surface_pixel(*plan.end_xy_m)
        self._wait_servo_idle()
        placed = c.robot("place", x_m=plan.pose_xy_m[0], y_m=plan.pose_xy_m[1], height_mm=plan.pose_height_mm)
        self._wait_perception(int(placed["time_ns"]))
        self.truth.drain()
        self.status.drain()
        self.states.drain()
        self.decoder = codec.DecodeCounter(log)
        target = Target([float(x) for x in start_px], [float(x) for x in end_px], self.cfg.speed_mm_s,
                        plan.line_id, plan.sample_id)
        c.bus.publish(c.keys.target, target)
        statuses, truth, states, final = self._follow(plan.line_id)
        if final.stage == Stage.ABORTED and final.reason.startswith(ROBOT_GONE):
            raise ClientError(f"servo aborted {plan.line_id}: {final.reason}")  # the robot went, not servo
        truth += self._truth_until(final.stamp_ns)
        states += self._decode_all(self.states, RobotState)
        mine = [s for s in statuses if s.line_id == plan.line_id]
        t0 = mine[0].stamp_ns
        series, force, status = build_series(truth, mine, t0)
        robot = RobotSeries.from_states(states, t0)
        result = score_trial(series, start_px, end_px, h_star_mm, final_stage=final.stage)
        rec = TrialRecord(plan, start_px, end_px, h_star_mm, final.stage, final.reason, t0, result, series, force,
                          status, robot, missed_messages=dict(self.decoder.missed))
        log.info("trial %s: %s (%s) approach %.2f s", plan.line_id, "ok" if result.success else "FAILED",
                 result.reason or final.reason, result.approach_time_s)
        return rec

    def _follow(self, line_id: str) -> tuple[list[ServoStatus], list[SimTruth], list[RobotState], ServoStatus]:
        """Collect status, truth and robot state until servo ends ``line_id`` (done/aborted) or
        rejects it."""
        statuses: list[ServoStatus] = []
        truth: list[SimTruth] = []
        states: list[RobotState] = []
        started = False
        deadline = time.monotonic() + self.cfg.trial_timeout_s
        while time.monotonic() < deadline:
            new_status = self._decode_all(self.status, ServoStatus, wait_s=0.2)
            truth += self._decode_all(self.truth, SimTruth)
            states += self._decode_all(self.states, RobotState)
            for s in new_status:
                statuses.append(s)
                if s.refuses(line_id):
                    raise TargetRejected(f"servo rejected {line_id}: {s.reason}")
                if s.line_id != line_id:
                    continue
                started = started or s.stage in (Stage.APPROACH, Stage.SCAN, Stage.RETRACT)
                if started and s.stage in TERMINAL:
                    return statuses, truth, states, s
        raise ClientError(f"trial {line_id}: no outcome within {self.cfg.trial_timeout_s:.0f} s (wall)")

    def _truth_until(self, stamp_ns: int) -> list[SimTruth]:
        out: list[SimTruth] = []
        deadline = time.monotonic() + self.cfg.ready_timeout_s
        while time.monotonic() < deadline:
            out += self._decode_all(self.truth, SimTruth, wait_s=0.2)
            if out and max(t.stamp_ns for t in out) >= stamp_ns:
                return out
        raise ClientError("simulation truth stopped arriving")

    def drain(self) -> None:
        """Drop every message waiting on this runner's subscriptions."""
        for box in (self.truth, self.status, self.features, self.height, self.states):
            box.drain()

    def close(self) -> None:
        """Close this runner's subscriptions."""
        for box in (self.status, self.features, self.height, self.states):
            box.close()


def run_trials(client: SystemClient, sample_id: str, cfg: TrialConfig, *, h_star_mm: float = 0.0,
               progress: Callable[[TrialRecord], None] | None = None,
               recover: Callable[[], str] | None = None) -> list[TrialRecord]:
    """Run ``cfg.trials`` trials on ``sample_id`` of a launched twin system; one record per trial.

    The sample is chosen with robot_io's ``sample`` command (its reply gives the sample centre).
    ``h_star_mm`` is the settle height servo uses on this sample (for scoring). ``progress`` is
    called after each trial. ``recover`` waits until the system is whole again after it stopped
    answering and says what it found (e.g. which service was restarted); with it a trial is run
    again up to ``cfg.system_retries`` times (the module docstring). Raises
    :class:`TargetRejected` when servo rejects a target, :class:`TrialsAborted` when the system
    stops answering beyond that.
    """
    centre = client.robot("sample", id=sample_id)["tip_pos_m"][:2]
    runner = TrialRunner(client, cfg)
    records: list[TrialRecord] = []
    try:
        for plan in plan_trials(sample_id, centre, cfg):
            rec = _run_with_retries(runner, plan, h_star_mm, records, recover)
            records.append(rec)
            if progress is not None:
                progress(rec)
    finally:
        runner.close()
    return records


def _run_with_retries(runner: TrialRunner, plan: TrialPlan, h_star_mm: float, done: list[TrialRecord],
                      recover: Callable[[], str] | None) -> TrialRecord:
    """One trial, run again under a new line id after each system error that ``recover`` mends."""
    errors: list[str] = []
    retries = runner.cfg.system_retries if recover is not None else 0
    attempt = plan
    while True:
        try:
            rec = runner.run_one(attempt, h_star_mm)
        except TargetRejected:
            raise
        except ClientError as exc:
            if len(errors) >= retries or recover is None:
                raise TrialsAborted(f"trial {attempt.line_id}: {exc}", list(done)) from exc
            log.warning("trial %s: %s; recovering the system to run it again", attempt.line_id, exc)
            try:
                found = recover()
                runner.drain()  # what the lost processes sent last, on a robot clock that may have restarted
                runner.client.robot("sample", id=plan.sample_id)  # a restarted twin starts on its default
            except DrsError as rexc:
                raise TrialsAborted(f"trial {attempt.line_id}: {exc}; recovery failed: {rexc}", list(done)) from rexc
            errors.append(f"{attempt.line_id}: {exc} (recovery: {found})")
            attempt = replace(plan, line_id=f"{plan.line_id}-retry{len(errors)}")
            continue
        rec.system_errors = errors
        return rec


def summary(records: list[TrialRecord]) -> dict[str, Any]:
    """Campaign figures (:func:`drs_scan.metrics.summarise`) plus the per-trial rows."""
    out = summarise([r.result for r in records])
    out["rows"] = [r.row() for r in records]
    return out


def save_series(records: list[TrialRecord], path: str | Path) -> Path:
    """Write every record's raw series into one ``.npz`` (keys ``<line_id>/<name>``, no pickles)."""
    arrays: dict[str, np.ndarray] = {}
    for r in records:
        p = r.plan.line_id
        s = r.series
        arrays.update({
            f"{p}/t_s": s.t_s, f"{p}/tip_px": s.tip_px, f"{p}/light_px": s.light_px, f"{p}/tip_pos_m": s.tip_pos_m,
            f"{p}/contact_height_mm": s.contact_height_mm, f"{p}/stage": np.asarray(s.stage, dtype="U16"),
            f"{p}/force_n": r.force_n, f"{p}/start_px": r.start_px, f"{p}/end_px": r.end_px,
            f"{p}/status_t_s": r.status.t_s, f"{p}/status_stage": np.asarray(r.status.stage, dtype="U16"),
            f"{p}/status_beta": r.status.beta, f"{p}/status_error_px": r.status.error_px,
            f"{p}/status_height_err_mm": r.status.height_err_mm, f"{p}/status_progress": r.status.progress,
            f"{p}/robot_t_s": r.robot.t_s, f"{p}/robot_mode": np.asarray(r.robot.mode, dtype="U16"),
            f"{p}/robot_watchdog": r.robot.watchdog, f"{p}/robot_cmd_speed_mm_s": r.robot.cmd_speed_mm_s,
        })
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("wb") as fh:
        np.savez_compressed(fh, **arrays)  # type: ignore[arg-type]
    return out
