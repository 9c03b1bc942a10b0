"""The servo controller: stages, safety checks, IBVS, height compensation and the mixer, as pure
logic on the robot clock (no bus; the service feeds it messages and publishes what it returns).

Stages (``common.schemas.Stage``)::

    idle ──target──► approach ──settled──► scan ──end of line──► retract ──► done
      any active stage ──problem──► retract ──► aborted     (or straight to aborted when the
                                                             robot cannot move: e-stop, robot lost)

An area target (:class:`~common.schemas.AreaTarget`) is planned into passes of segments
(:mod:`services.servo.area`); servo approaches the first segment's start once, scans each
segment as a line and slides on to the next one in contact, and between passes lifts
(``lift``, by ``area.lift_mm``) and approaches the next pass's start::

    idle ──area──► approach ──► scan (segment ──► segment ...) ──end of pass──► lift ──► approach ...
                                   ──end of the last pass──► retract ──► done

``retract`` (move straight up by ``retract_mm``) runs after a finished scan and after an abort;
its status ``reason`` says why, and the terminal ``done``/``aborted`` is held (with the reason)
until the next target, so a late observer still sees the outcome.

Robot clock: the newest stamp seen on RobotState and Features. Wall time is used for one thing
only: noticing that the robot clock itself stopped (robot_io gone), which only stops commanding.
"""

from __future__ import annotations

import collections
import logging
import math
import time
from collections.abc import Callable

import numpy as np

from common.clock import RobotClock, age_s, ns_to_s, s_to_ns
from common.errors import DrsError
from common.schemas import (
    AreaPlan,
    AreaTarget,
    EStop,
    Features,
    Height,
    Refusal,
    RobotMode,
    RobotState,
    ServoStatus,
    Stage,
    Target,
)

from .camera import PinholeCamera, configured_camera
from .config import SampleTuning, ServoConfig
from .ibvs import Ibvs, feature_error, feedforward, surface_inverse, tip_weight
from .jacobian import InverseJacobian
from .mixer import HeightCompensator, blend_weight, final_limit, limit_descent, mix
from .raster import AreaRun
from .scanline import Line, ScanState, z_at

log = logging.getLogger(__name__)

NO_ROBOT = "no robot state from robot_io"
ROBOT_TOKEN_GONE = "robot_io liveliness token gone"
ROBOT_LOST = "robot_io lost"
ROBOT_CLOCK_RESTARTED = "robot clock restarted"
ROBOT_GONE = (NO_ROBOT, ROBOT_TOKEN_GONE, ROBOT_LOST, ROBOT_CLOCK_RESTARTED)
"""How the abort reasons begin when robot_io itself went away (crashed, restarted, its link lost):
the line failed for want of a robot, not through anything servo did (``drs eval`` runs such a
trial again once the system is whole)."""

ACTIVE = (Stage.APPROACH, Stage.SCAN, Stage.RETRACT, Stage.LIFT)
Z_HISTORY_LEN = 600  # robot states kept for carrying the height forward (3 s at 200 Hz)
ACCEPTING = (Stage.IDLE, Stage.DONE, Stage.ABORTED)
MIN_SEGMENT_PX = 0.5  # an area's segments shorter than this in the image are passed over


class ServoController:
    """Feed it with ``observe_*``/``submit_target``/``on_estop``; call :meth:`tick` whenever new
    input arrived; read :meth:`status`. :meth:`tick` returns the tip velocity to command (m/s,
    world), or None when servo must not command (idle, terminal, robot lost)."""

    def __init__(self, cfg: ServoConfig, estimator: InverseJacobian,
                 wall_clock: Callable[[], float] = time.monotonic, camera: PinholeCamera | None = None) -> None:
        self.cfg = cfg
        self.camera = camera or configured_camera(cfg.jacobian.camera)  # maps area targets onto the tissue
        self.area: AreaRun | None = None
        self.refusal = ""  # Refusal value of the last refused target ("" since an accepted one)
        self.refused_line_id = ""  # that target's id
        self.refused_for = Refusal.BUSY  # why submit_target/submit_area refused last
        self.plan_seq = -1
        self.estimator = estimator
        self.wall_clock = wall_clock
        self.clock = RobotClock()
        self.ibvs = Ibvs(cfg.ibvs)
        self.hc = HeightCompensator(cfg.height_pid)
        self.stage = Stage.IDLE
        self.reason = ""
        self.line: Line | None = None
        self.rejected = 0
        self.implausible = 0  # perception stamps far ahead of the robot clock (ignored)
        self.notice = ""  # the last refused target's reason (shown while there is no other reason)
        self.features: Features | None = None  # latest valid
        self.height: Height | None = None  # latest valid
        self._height_measured: Height | None = None  # latest valid one that is not a prediction
        self.robot: RobotState | None = None
        self._z_history: collections.deque[tuple[int, float]] = collections.deque(maxlen=Z_HISTORY_LEN)
        self.robot_wall_s: float | None = None
        self.robot_alive = not cfg.safety.require_robot_liveliness
        self._new_features = False
        self._prev_feat_ns: int | None = None
        self._stage_since_ns = 0
        self._settled_since_ns: int | None = None
        self._scan = ScanState()
        self._retract_z0: float | None = None
        self._outcome = Stage.DONE
        self._last_cmd: np.ndarray | None = None
        self._error = np.zeros(4)
        self._settle_err: np.ndarray | None = None  # low-passed feature error (settle check)
        self._fresh_ns = 0  # stamp of the newest view of the world that arrived fresh (< hold_after_s old)
        self._d_mm = 0.0
        self._beta = 1.0
        self._tip_w = 1.0  # weight of the tip against the light in contact (ibvs.tip_weight)

    # ------------------------------------------------------------------ inputs

    def observe_robot_state(self, rs: RobotState) -> None:
        """A RobotState (advances the robot clock; e-stop/protective stop abort the line).

        A stamp more than ``safety.clock_jump_s`` behind the last one is a restart of the robot
        clock (robot_io reset): servo forgets its clock and inputs, and aborts an active line."""
        jump = s_to_ns(self.cfg.safety.clock_jump_s)
        if self.robot is not None and rs.stamp_ns < self.robot.stamp_ns - jump:
            log.warning("robot clock restarted (%d ns -> %d ns)", self.robot.stamp_ns, rs.stamp_ns)
            self.clock.reset()
            self.features = self.height = self._height_measured = None
            self._z_history.clear()
            self.abort(f"{ROBOT_CLOCK_RESTARTED} (robot_io reset)", retract=False)
        gap = s_to_ns(self.cfg.safety.robot_lost_s)
        if self.robot is not None and self.stage in ACTIVE and rs.stamp_ns > self.robot.stamp_ns + gap:
            # servo did not watch the robot for that long (its own process stalled, or the link
            # dropped robot states): never carry on with a command based on an unwatched world
            self.abort(f"robot state gap of {ns_to_s(rs.stamp_ns - self.robot.stamp_ns):.2f} s "
                       f"(servo or its link stalled)", retract=False)
        self.clock.observe(rs.stamp_ns)
        self.robot = rs
        if len(rs.tip_pos_m) >= 3 and math.isfinite(rs.tip_pos_m[2]):
            self._z_history.append((rs.stamp_ns, float(rs.tip_pos_m[2])))
        self.robot_wall_s = self.wall_clock()
        if self.stage in ACTIVE:
            if rs.estop or rs.mode == RobotMode.ESTOP:
                self.abort("robot e-stop engaged", retract=False)
            elif rs.mode == RobotMode.PROTECTIVE_STOP:
                self.abort(f"robot protective stop ({', '.join(rs.faults) or 'no faults listed'})",
                           retract=False)
            elif rs.mode == RobotMode.HANDHELD:
                self.abort("robot switched to hand-held mode", retract=False)
            elif rs.mode == RobotMode.ARM_FAULT:
                self.abort(f"robot arm fault ({', '.join(rs.faults) or 'no faults listed'})", retract=False)

    def observe_features(self, f: Features) -> None:
        """Features from perception; only valid ones (both tip and light) are used for control.
        Features stamped far ahead of the robot state (from before a robot clock restart) are
        ignored and counted in ``implausible``."""
        if not self._plausible(f.stamp_ns):
            return
        self.clock.observe(f.stamp_ns)
        px = f.tip_px + f.light_px
        usable = f.tip_valid and f.light_valid and len(px) == 4 and _finite(px)
        if usable and (self.features is None or f.stamp_ns > self.features.stamp_ns):
            self.features = f
            self._new_features = True

    def observe_height(self, h: Height) -> None:
        """Contact height from perception (valid, finite ones are used)."""
        newer = self.height is None or h.stamp_ns >= self.height.stamp_ns
        if self._plausible(h.stamp_ns) and h.valid and math.isfinite(h.height_mm) and newer:
            self.height = h
            if not h.predicted:
                self._height_measured = h

    def _plausible(self, stamp_ns: int) -> bool:
        if self.robot is not None and stamp_ns > self.robot.stamp_ns + s_to_ns(self.cfg.safety.clock_jump_s):
            self.implausible += 1
            return False
        return True

    def set_robot_alive(self, alive: bool) -> None:
        """robot_io's liveliness token (ignored when not required by config)."""
        self.robot_alive = alive or not self.cfg.safety.require_robot_liveliness

    def on_estop(self, e: EStop) -> None:
        """An e-stop on the bus: robot_io latches it; servo aborts at once and stops commanding."""
        if e.engage and self.stage in ACTIVE:
            self.abort(f"e-stop: {e.reason or 'no reason given'}", retract=False)

    def submit_target(self, t: Target) -> str | None:
        """Start a validated target. Returns None if accepted, else the reason it was refused
        (busy, robot not available); the caller counts and reports refusals."""
        problem = self._admission()
        if problem:
            return problem
        self.line = Line(np.asarray(t.start_px, float), np.asarray(t.end_px, float), t.speed_mm_s,
                         t.line_id, t.sample_id)
        self.area = None
        self._start()
        return None

    def submit_area(self, t: AreaTarget) -> tuple[str | None, AreaPlan | None]:
        """Plan and start an area target. Returns ``(None, plan)`` if accepted, else ``(reason,
        None)`` (busy, robot not available); a region that cannot be planned raises
        :class:`~services.servo.area.AreaRejected` (its ``refusal`` says why). The contact plane
        is at the tip's z less perception's height now (the tissue under the tip), else at
        ``area.surface_z_m``."""
        problem = self._admission()
        if problem:
            return problem, None
        z = self.cfg.area.surface_z_m
        if self.height is not None and self.robot is not None and len(self.robot.tip_pos_m) >= 3:
            z = float(self.robot.tip_pos_m[2]) - self.height_now_mm() / 1000.0
        self.area = AreaRun.start(t, self.cfg, self.camera, z, stamp_ns=self.now_ns(), seq=self.plan_seq + 1)
        self.plan_seq += 1
        self._area_line()
        self._start()
        return None, self.area.plan

    def _admission(self) -> str | None:
        """Why no target can start now (busy, robot not available; kind in ``refused_for``)."""
        self.refused_for = Refusal.BUSY
        if self.stage not in ACCEPTING:
            return f"busy with line {self.line.line_id if self.line else ''!r} ({self.stage})"
        self.refused_for = Refusal.NO_ROBOT
        return self._robot_problem() or self._robot_mode_problem()

    def _start(self) -> None:
        self.features = None  # only features newer than the target count
        self._scan = ScanState()
        self.notice = ""
        self.refusal = ""
        self.refused_line_id = ""
        self._set_stage(Stage.APPROACH, "")

    def _area_line(self) -> None:
        """Make the area's current segment the active line."""
        assert self.area is not None
        a, b = self.area.segment_px()
        t = self.area.target
        self.line = Line(np.asarray(a, float), np.asarray(b, float), t.speed_mm_s, t.line_id, t.sample_id,
                         self.area.segment_world_dir())

    def _next_segment(self) -> None:
        """Slide on to the pass's next segment in contact (the speed loop carries on)."""
        assert self.area is not None
        self.area.next_segment()
        self._area_line()
        while self.line is not None and self.line.length_px < MIN_SEGMENT_PX and not self.area.last_in_pass():
            self.area.next_segment()  # a corner's sub-pixel step: nothing to servo along
            self._area_line()
        sc = self._scan
        sc.sigma_px, sc.end_since_ns, sc.at_end_since_ns, sc.off_line_since_ns = 0.0, None, None, None
        sc.advanced_ns, sc.advanced_px = self.now_ns(), 0.0

    def _end_of_line(self, reason: str) -> None:
        """The line (or the area's pass) is scanned: lift to the next pass, or retract and finish."""
        if self.area is not None and self.area.has_next_pass():
            self.area.next_pass()
            self._area_line()
            self._set_stage(Stage.LIFT, f"lifting to pass {self.area.pass_index + 1} of {self.area.passes}")
            return
        if self.area is not None:
            self.area.finish()
            reason = f"area scan complete ({self.area.raster.rows} rows)" + reason.removeprefix("scan complete")
        self._finish(reason)

    # ------------------------------------------------------------------ helpers

    def now_ns(self) -> int:
        """The robot clock (ns)."""
        return self.clock.now_ns()

    def tuning(self) -> SampleTuning:
        """Mixer settings of the sample being scanned (target's sample id, else robot's)."""
        sample = (self.line.sample_id if self.line else "") or (self.robot.sample_id if self.robot else "")
        return self.cfg.mixer.tuning_for(sample)

    def _set_stage(self, stage: str, reason: str) -> None:
        if stage != self.stage:
            log.info("stage %s -> %s %s", self.stage, stage, f"({reason})" if reason else "")
        self.stage = stage
        self.reason = reason
        self._stage_since_ns = self.now_ns()
        self._fresh_ns = self._stage_since_ns
        self._settled_since_ns = None
        self._settle_err = None
        self._last_cmd = None
        self.ibvs.reset()
        self.hc.reset()
        self._prev_feat_ns = None
        if stage == Stage.SCAN:
            self._scan = ScanState()
        if stage in (Stage.RETRACT, Stage.LIFT):
            self._retract_z0 = float(self.robot.tip_pos_m[2]) if self.robot else None

    def abort(self, reason: str, retract: bool = True) -> None:
        """Abort the active line; retract first if the robot can move."""
        if self.stage not in ACTIVE:
            return
        log.warning("aborting line %s: %s", self.line.line_id if self.line else "", reason)
        self._outcome = Stage.ABORTED
        if retract and self.stage != Stage.RETRACT and self.robot is not None:  # a lift goes on up
            self._set_stage(Stage.RETRACT, reason)
        else:
            self._set_stage(Stage.ABORTED, reason)

    def _finish(self, reason: str) -> None:
        self._outcome = Stage.DONE
        self._set_stage(Stage.RETRACT, reason)

    def _robot_problem(self) -> str | None:
        s = self.cfg.safety
        if self.robot is None or self.robot_wall_s is None:
            return NO_ROBOT
        if not self.robot_alive:
            return ROBOT_TOKEN_GONE
        wall_age = self.wall_clock() - self.robot_wall_s
        if wall_age > s.robot_lost_wall_s:
            return f"{ROBOT_LOST}: no robot state for {wall_age:.2f} s (wall)"
        robot_age = age_s(self.now_ns(), self.robot.stamp_ns)
        if robot_age > s.robot_lost_s:
            return f"{ROBOT_LOST}: no robot state for {robot_age:.2f} s (robot time)"
        return None

    def _robot_mode_problem(self) -> str | None:
        rs = self.robot
        if rs is None:
            return None
        if rs.estop or rs.mode == RobotMode.ESTOP:
            return "robot e-stop engaged (release it first)"
        if rs.mode == RobotMode.PROTECTIVE_STOP:
            return "robot in protective stop"
        if rs.mode == RobotMode.HANDHELD:
            return "robot in hand-held mode"
        if rs.mode == RobotMode.ARM_FAULT:
            return "robot arm fault (reset it with clear first)"
        return None

    def _input_age_s(self) -> tuple[float, str]:
        """Age of the older of features and height (robot time) and which one it is."""
        now = self.now_ns()
        since = self._stage_since_ns
        f_age = age_s(now, self.features.stamp_ns if self.features else since)
        h_age = age_s(now, self.height.stamp_ns if self.height else since)
        return (f_age, "features") if f_age >= h_age else (h_age, "height")

    # ------------------------------------------------------------------ the step

    def tick(self) -> tuple[np.ndarray | None, bool]:
        """Advance the stage machine. Returns ``(velocity or None, fresh)``: ``fresh`` is True
        when a new control output was computed from new features (publish it now); otherwise the
        velocity is the held command (publish at the minimum twist rate)."""
        new = self._new_features
        self._new_features = False
        if self.stage not in ACTIVE:
            return None, False
        problem = self._robot_problem()
        if problem:
            self.abort(problem, retract=False)
            return None, False
        if self.stage in (Stage.RETRACT, Stage.LIFT):
            return self._retract(), True
        safety = self.cfg.safety
        age, what = self._input_age_s()
        fresh = age <= safety.hold_after_s and self.features is not None and self.height is not None
        if fresh:  # the stamp of the older input: robot time the last fresh view of the world is from
            self._fresh_ns = max(self._fresh_ns, self.now_ns() - s_to_ns(age))
        unfresh_s = age_s(self.now_ns(), self._fresh_ns)
        if unfresh_s > safety.abort_after_s:
            why = f"lost for {age:.2f} s" if age >= unfresh_s - 1e-3 else f"stale for {unfresh_s:.2f} s"
            self.abort(f"{what} {why}")
            return self._retract(), True
        if not fresh:
            self._last_cmd = np.zeros(3)
            self._prev_feat_ns = None  # no integration across a hold
            return self._last_cmd, new
        if not new and self._last_cmd is not None:
            return self._last_cmd, False
        try:
            cmd = self._control()
        except DrsError as exc:
            self.abort(f"control failed: {exc}")
            return self._retract(), True
        if self.stage in (Stage.APPROACH, Stage.SCAN):
            self._last_cmd = cmd
            return cmd, True
        return self._retract(), True

    def _control(self) -> np.ndarray:
        assert self.line is not None and self.features is not None and self.height is not None
        f = self.features
        dt = ns_to_s(f.stamp_ns - self._prev_feat_ns) if self._prev_feat_ns is not None else 0.0
        self._prev_feat_ns = f.stamp_ns
        s = np.array(f.tip_px + f.light_px, float)
        tune = self.tuning()
        j_inv = self.estimator.inverse(s)
        if not np.all(np.isfinite(j_inv)):
            raise DrsError("inverse Jacobian is not finite")
        target, ff = self._scan_target(j_inv, dt) if self.stage == Stage.SCAN else (self.line.start, np.zeros(3))
        e = feature_error(s, target)
        self._error = e
        h_mm = self.height_now_mm()
        d = h_mm - tune.h_star_mm
        self._d_mm = d
        j_vs = j_inv
        self._tip_w = 1.0
        if self.cfg.mixer.height_compensation:
            a_hc = self.hc.action(h_mm, tune.h_star_mm, dt)
            beta = blend_weight(d, tune, self.cfg.mixer.beta_min)
            if self.cfg.mixer.surface_xy:  # z is height compensation's: fit e horizontally in contact
                contact = float(np.clip((1.0 - beta) / max(1.0 - tune.alpha, 1e-6), 0.0, 1.0))
                self._tip_w = 1.0 - contact * (1.0 - tip_weight(s, self.cfg.mixer.consistent_px))
                j_vs = surface_inverse(j_inv, contact, self._tip_w)
        else:  # the seed's ablation: visual servo alone
            a_hc, beta = np.zeros(3), 1.0
        self._beta = beta
        a_vs = self._scan_feedback(self.ibvs.action(j_vs, e, dt), j_inv)
        v = mix(a_vs, a_hc, beta) + ff  # the feed-forward is horizontal: height compensation owns z
        v = final_limit(limit_descent(v, d, self.cfg.mixer), self.cfg.ibvs.max_speed_m_s)
        self._filter_error(e, dt)
        before = self.stage
        self._check_progress(e, d, tune)
        if before == Stage.APPROACH and self.stage == Stage.SCAN:
            return self._control()  # the scan's first command now, not one feature frame later
        return v

    def height_now_mm(self) -> float:
        """The contact height now (mm): perception's latest measurement carried forward by the
        tip's vertical motion since its stamp (the latest *measured* height: perception's
        predictions between network outputs hold an old value under a new stamp), from the
        robot's own kinematics (RobotState tip
        z, not simulation truth). The tissue does not move, so the height changes exactly as the
        tip's z; perception's height lags by its latency and, under CPU load, by the network's
        rate (seen: 0.2-0.3 s while descending at 25 mm/s, i.e. 5-7 mm) — without this the
        descent limit and height compensation act on where the probe was. Falls back to the
        measurement when the robot history does not cover its stamp."""
        assert self.height is not None
        for h in (self._height_measured, self.height):  # perception's held predictions carry old values
            z_then = z_at(self._z_history, h.stamp_ns) if h is not None else None
            if h is not None and z_then is not None:
                return float(h.height_mm + (self._z_history[-1][1] - z_then) * 1000.0)
        return float(self.height.height_mm)

    def _filter_error(self, e: np.ndarray, dt: float) -> None:
        """Low-pass the feature error over ``stages.settle_filter_s`` of robot time."""
        tau = self.cfg.stages.settle_filter_s
        if self._settle_err is None or tau <= 0:
            self._settle_err = np.array(e, float)
        elif dt > 0:
            self._settle_err = self._settle_err + dt / (tau + dt) * (e - self._settle_err)

    def _scan_feedback(self, a_vs: np.ndarray, j_inv: np.ndarray) -> np.ndarray:
        """The visual-servo feedback during the scan: scaled by ``stages.scan_gain_scale`` and
        its component along the line (the horizontal direction the feed-forward moves the tip,
        ``J⁺ [d; d]``) weighted by ``stages.scan_along_gain``. The feed-forward and the speed
        loop move the tip along the line; the feedback mostly holds it on the line (the tracking
        error) and so injects less feature noise into the scan speed. Cartesian, not image,
        components: a correction across the line in the oblique image is not across it on the
        tissue."""
        c = self.cfg.stages
        if self.stage != Stage.SCAN or self.line is None:
            return a_vs
        out = np.array(a_vs, float) * c.scan_gain_scale
        u = self._tissue_direction(j_inv)
        return out - (1.0 - c.scan_along_gain) * float(out @ u) * u

    def _tissue_direction(self, j_inv: np.ndarray) -> np.ndarray:
        """Unit horizontal direction (world) in which the tip must move for its image to move
        along the line: ``J⁺ [d; d]`` without its vertical part, normalised — or, for an area's
        segment, its direction on the contact plane from the plan (the camera model maps the
        rows exactly where the Jacobian's direction is a few degrees off: that error left the
        rows 0.2-0.45 mm to one side of their travel, alternating with the boustrophedon)."""
        assert self.line is not None
        if self.line.world_dir is not None:
            return self.line.world_dir
        u = feedforward(j_inv, self.line.direction)
        u[2] = 0.0
        norm = float(np.linalg.norm(u))
        if norm <= 1e-9:
            raise DrsError("inverse Jacobian gives no motion along the line")
        return u / norm

    def _scan_target(self, j_inv: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The scan's image target and feed-forward velocity (m/s, world).

        The tip is driven along the line by a Cartesian feed-forward: the horizontal direction
        in which the tip must move for its image to move along the line (``J⁺ [d; d]``,
        normalised), at the set speed times the speed loop's scale (a PI on the measured tip
        speed, ``RobotState.tip_vel_m_s``, low-passed; feed-forward only during the warm-up).
        The image target rides with the tip: it is the line point at the tip's progress (the
        projection of the mean of tip and light onto the line, never decreasing) plus
        ``scan_lead_px``, so the visual servo mostly corrects the error across the line. The
        speed therefore does not depend on the scale of ``J⁺``, only its direction."""
        assert self.line is not None and self.robot is not None
        c = self.cfg.stages
        sc = self._scan
        line = self.line
        v_set = line.speed_mm_s / 1000.0
        u = self._tissue_direction(j_inv)
        vel = np.asarray(self.robot.tip_vel_m_s, float)
        meas = float(np.linalg.norm(vel[:3] if c.scan_speed_3d else vel[:2])) if vel.size >= 3 else 0.0
        if sc.speed_m_s is None:
            sc.speed_m_s = v_set
        a = dt / (c.scan_speed_filter_s + dt) if dt > 0 else 0.0
        sc.speed_m_s += a * (meas - sc.speed_m_s)
        lo, hi = c.scan_ff_min_scale, c.scan_ff_max_scale
        if age_s(self.now_ns(), self._stage_since_ns) >= c.scan_speed_warmup_s:
            rel_err = (v_set - sc.speed_m_s) / v_set
            sc.speed_integral = float(np.clip(sc.speed_integral + rel_err * dt * c.scan_speed_ki_per_s,
                                              lo - 1, hi - 1))
            sc.scale = float(np.clip(1.0 + c.scan_speed_kp * rel_err + sc.speed_integral, lo, hi))
        proj = float((self._mean_feature() - line.start) @ line.direction)
        sc.sigma_px = float(np.clip(max(sc.sigma_px, proj), 0.0, line.length_px))
        moving = sc.sigma_px < line.length_px
        ff = u * (v_set * sc.scale) if moving else np.zeros(3)
        return line.point(min(line.length_px, sc.sigma_px + c.scan_lead_px)), ff

    def _check_progress(self, e: np.ndarray, d_mm: float, tune: SampleTuning) -> None:
        """Stage transitions and in-stage safety after a control step."""
        assert self.line is not None
        c = self.cfg.stages
        now = self.now_ns()
        elapsed = age_s(now, self._stage_since_ns)
        err_tip, err_light = float(np.linalg.norm(e[:2])), float(np.linalg.norm(e[2:]))
        if d_mm < -c.max_press_mm:
            self.abort(f"pressed in {-d_mm:.1f} mm below h* (limit {c.max_press_mm} mm)")
            return
        if self.stage == Stage.APPROACH:
            f = self._settle_err if self._settle_err is not None else e
            tip_err = self._tip_w * float(np.linalg.norm(f[:2]))  # a tip perception contradicts counts less
            settled = (max(tip_err, float(np.linalg.norm(f[2:]))) <= c.approach_tol_px
                       and abs(d_mm) <= c.height_band_mm)
            if not settled:
                self._settled_since_ns = None
            elif self._settled_since_ns is None:
                self._settled_since_ns = now
            if settled and age_s(now, self._settled_since_ns or now) >= c.dwell_s:
                self._set_stage(Stage.SCAN, "")
            elif elapsed > c.approach_timeout_s:
                self.abort(f"approach timed out after {elapsed:.1f} s")
            return
        sc = self._scan
        if max(err_tip, err_light) <= c.scan_abort_err_px:
            sc.off_line_since_ns = None
        elif sc.off_line_since_ns is None:
            sc.off_line_since_ns = now
        if sc.off_line_since_ns is not None and age_s(now, sc.off_line_since_ns) >= c.scan_abort_after_s:
            self.abort(f"scan tracking error {max(err_tip, err_light):.1f} px for "
                       f"{age_s(now, sc.off_line_since_ns):.2f} s")
            return
        if sc.advanced_ns is None or sc.sigma_px >= sc.advanced_px + 1.0:
            sc.advanced_ns, sc.advanced_px = now, sc.sigma_px
        if sc.end_since_ns is None and age_s(now, sc.advanced_ns) > c.scan_stall_s:
            self.abort(f"scan stalled for {age_s(now, sc.advanced_ns):.1f} s (tip not following)")
            return
        if self.area is not None and not self.area.last_in_pass():
            if sc.sigma_px >= self.line.length_px:  # a corner of the pass: slide on in contact
                self._next_segment()
            return
        if self._at_line_end(now):
            self._end_of_line("scan complete")
            return
        if sc.sigma_px >= self.line.length_px:
            end_err = float(np.linalg.norm(self._mean_feature() - self.line.end))
            if sc.end_since_ns is None:
                sc.end_since_ns = now
            if age_s(now, sc.end_since_ns) > c.end_timeout_s:
                self._end_of_line(f"scan complete (end error {end_err:.1f} px)")

    def _mean_feature(self) -> np.ndarray:
        """Mean of the tip and the light centre (px): what the scan's progress follows."""
        assert self.features is not None
        return (np.asarray(self.features.tip_px, float) + np.asarray(self.features.light_px, float)) / 2

    def _at_line_end(self, now: int) -> bool:
        """True when the mean of tip and light has been within ``end_tol_px`` of the line's end,
        measured along the line (the current projection, not the progress's maximum), for
        ``end_dwell_s``: one glitched frame of one feature (it moves the mean by half its jump)
        cannot end the scan early."""
        assert self.line is not None
        c, sc = self.cfg.stages, self._scan
        proj = float((self._mean_feature() - self.line.start) @ self.line.direction)
        if proj < self.line.length_px - c.end_tol_px:
            sc.at_end_since_ns = None
            return False
        if sc.at_end_since_ns is None:
            sc.at_end_since_ns = now
        return age_s(now, sc.at_end_since_ns) >= c.end_dwell_s

    def _retract(self) -> np.ndarray | None:
        c = self.cfg.stages
        rs, z0 = self.robot, self._retract_z0
        done = True
        rise_mm = self.cfg.area.lift_mm if self.stage == Stage.LIFT else c.retract_mm
        if rs is not None and z0 is not None:
            risen = (float(rs.tip_pos_m[2]) - z0) * 1000.0
            done = risen >= rise_mm or age_s(self.now_ns(), self._stage_since_ns) > c.retract_timeout_s
        if done and self.stage == Stage.LIFT:
            self._set_stage(Stage.APPROACH, "")
            self._scan = ScanState()
            return None
        if done:
            self._set_stage(self._outcome, self.reason)
            return None
        return np.array([0.0, 0.0, c.retract_speed_m_s])

    # ------------------------------------------------------------------ output

    def target_px(self) -> np.ndarray | None:
        """The current image target (the line start in approach, the moving point in scan)."""
        if self.line is None:
            return None
        return self.line.point(self._scan.sigma_px) if self.stage == Stage.SCAN else self.line.start

    def progress(self) -> float:
        """Fraction of the line scanned (0 before and during the approach, 1 at its end)."""
        return float(self._scan.sigma_px / self.line.length_px) if self.line else 0.0

    def status(self, seq: int) -> ServoStatus:
        """The status message of this instant (with the area's progress during an area scan)."""
        st = ServoStatus(
            stamp_ns=self.now_ns(), seq=seq, stage=self.stage,
            line_id=self.line.line_id if self.line else "", reason=self.reason or self.notice,
            error_px=[float(x) for x in self._error], height_err_mm=float(self._d_mm),
            beta=float(self._beta), progress=self.progress(), rejected=self.rejected, refusal=self.refusal,
            refused_line_id=self.refused_line_id,
        )
        if self.area is not None:
            self.area.fill_status(st, self.stage == Stage.SCAN, self.progress())
        return st


def _finite(values: list[float]) -> bool:
    return all(math.isfinite(v) for v in values)
