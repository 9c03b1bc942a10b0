"""The last line of safety: enforced in robot_io whatever servo (or anyone) sends.

:class:`SafetyLayer` sits between incoming tip-velocity commands and the Cartesian controller.
Every control cycle it turns the latest accepted command and the arm's sensed state into the
tip velocity the controller may execute, and reports the active conditions.

Rules (all on the robot clock, ``now_ns`` = the arm's time):

- **validation**: a twist with a wrong shape, non-finite values or a speed above
  ``reject_above_m_s`` is rejected; so is one whose ``seq`` does not advance (stale, duplicate
  or out of order; ``seq == 0`` starts a new sequence, as a restarted publisher does), and one
  whose ``stamp_ns`` is older than ``max_command_age_ms`` or lies in the future (e.g. computed
  before a simulation reset). Rejections are counted by reason (:attr:`SafetyLayer.rejected`).
- **speed cap**: accepted commands faster than ``speed_cap_m_s`` are scaled down (direction kept).
- **watchdog**: no fresh accepted command for ``watchdog_ms`` of robot time (measured from its
  reception) → zero velocity, fault ``watchdog`` until the next accepted command.
- **workspace box**: a velocity component that takes the tip toward a wall of the box is limited
  to (distance to the wall) / ``workspace_brake_s`` (the tip slows down and stops at the wall; at
  or beyond it the outward component is zero; motion back in is free); fault ``workspace``.
- **contact-force limit**: external force above ``force_limit_n`` → protective stop: the command
  is dropped, the tip retracts ``retract_mm`` straight up at ``retract_speed_m_s``, then holds.
  Latched until :meth:`clear_protective_stop` (explicit reset) or a new command sequence after
  the retract finished.
- **e-stop**: latched by :class:`~common.schemas.EStop` ``engage=True``; only an explicit release
  (``engage=False``) clears it. While engaged the arm stops at once (hard stop).
- **arm faults**: the backend's own latched faults (:class:`~common.schemas.ArmFault`, the FRI
  guard of the iiwa backend) hold the arm (hard stop, mode ``arm_fault``) and refuse twists until
  the backend's explicit reset; any change drops the command (motion needs a new sequence).
- **servo liveliness**: servo commands move the arm only while servo's liveliness token is alive
  (``require_servo_liveliness``; off for tests and data generation).
- **no resume by itself**: after an e-stop release, a protective-stop clear, or a change of servo
  liveliness, the previous command is dropped and motion needs a *new command sequence*: a twist
  with ``seq == 0``, or one arriving after the source was silent for at least ``watchdog_ms``.
  A publisher that kept streaming through the stop must pause (or restart its sequence) first.

A "new command sequence" thus means: the commander stopped and started again.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from common.clock import ms_to_ns
from common.schemas import EStop, RobotMode, Twist

log = logging.getLogger(__name__)

SERVO = "servo"


@dataclass
class SafetyConfig:
    """Safety limits of robot_io (units in the names). World frame, metres."""

    watchdog_ms: float = 100.0
    """Robot time without a fresh accepted command after which the arm is stopped."""
    speed_cap_m_s: float = 0.05
    """Largest tip speed executed; faster commands are scaled down to it."""
    reject_above_m_s: float = 1.0
    """Commands faster than this are treated as garbage and rejected, not capped."""
    max_command_age_ms: float = 500.0
    """A twist whose ``stamp_ns`` is older than this (robot time) is stale and rejected."""
    max_command_future_ms: float = 5.0
    """Tolerance for a twist stamp ahead of the robot clock (more: rejected)."""
    workspace_min_m: list[float] = field(default_factory=lambda: [0.30, -0.40, 0.0])
    """Lower corner of the tip workspace box (world, m)."""
    workspace_max_m: list[float] = field(default_factory=lambda: [0.90, 0.40, 0.60])
    """Upper corner of the tip workspace box (world, m)."""
    workspace_brake_s: float = 0.05
    """Near a wall the outward speed is limited to distance / this time (a soft wall, no overshoot)."""
    force_limit_n: float = 3.0
    """External contact force (N, +z) that triggers a protective stop."""
    retract_mm: float = 10.0
    """Retract distance straight up after a protective stop (mm)."""
    retract_speed_m_s: float = 0.01
    """Speed of that retract (m/s)."""
    require_servo_liveliness: bool = True
    """Servo commands move the arm only while ``alive/servo`` is present."""


@dataclass
class SafetyOutput:
    """What the controller may execute this cycle."""

    vel_m_s: np.ndarray
    mode: str
    faults: list[str]
    hard_stop: bool = False
    hold_orientation: bool = True


@dataclass
class _Command:
    vel_m_s: np.ndarray
    seq: int
    source: str
    rx_ns: int
    capped: bool


@dataclass
class _ProtectiveStop:
    reason: str
    target_z_m: float
    retract_done: bool = False


def _new_sequence(seq: int, last_seq: int | None, last_heard_ns: int | None, now_ns: int,
                  watchdog_ns: int) -> bool:
    """True if a twist starts a new command sequence (restart at 0, or after a silent gap)."""
    if last_seq is None or last_heard_ns is None:
        return True
    return seq == 0 or now_ns - last_heard_ns >= watchdog_ns


class SafetyLayer:
    """Stateful safety filter between commands and the controller (see the module docstring).

    Owned by the control loop thread; not thread-safe.
    """

    def __init__(self, cfg: SafetyConfig) -> None:
        self.cfg = cfg
        self._lo = np.asarray(cfg.workspace_min_m, dtype=float)
        self._hi = np.asarray(cfg.workspace_max_m, dtype=float)
        if self._lo.shape != (3,) or self._hi.shape != (3,) or np.any(self._lo >= self._hi):
            raise ValueError("workspace_min_m/workspace_max_m must be 3-vectors with min < max")
        self._watchdog_ns = ms_to_ns(cfg.watchdog_ms)
        self.rejected: Counter[str] = Counter()
        self.accepted = 0
        self.owner = SERVO
        self.estop_reason = ""
        self.estop = False
        self.arm_faults: list[str] = []
        self.pstop: _ProtectiveStop | None = None
        self.servo_alive = not cfg.require_servo_liveliness
        self._cmd: _Command | None = None
        self._last_seq: dict[str, int] = {}
        self._last_heard_ns: dict[str, int] = {}
        self._need_new_sequence = False
        self._watchdog_tripped = False
        self._workspace_hit = False
        self.last_accepted_seq = -1

    # ------------------------------------------------------------------ inputs

    def _reject(self, reason: str, tw: Twist) -> str:
        self.rejected[reason] += 1
        n = self.rejected[reason]
        if n <= 5 or n % 100 == 0:
            log.warning("twist seq=%s from %r rejected (%s, #%d)", tw.seq, tw.source, reason, n)
        return reason

    def _validate(self, tw: Twist, now_ns: int) -> tuple[str | None, np.ndarray]:
        try:
            vel = np.asarray(tw.linear_m_s, dtype=float)
        except (TypeError, ValueError):
            return "bad_shape", np.zeros(3)
        if vel.shape != (3,):
            return "bad_shape", np.zeros(3)
        if not np.all(np.isfinite(vel)):
            return "non_finite", vel
        if float(np.linalg.norm(vel)) > self.cfg.reject_above_m_s:
            return "too_large", vel
        if tw.seq < 0:
            return "bad_seq", vel
        if now_ns - tw.stamp_ns > ms_to_ns(self.cfg.max_command_age_ms):
            return "stale", vel
        if tw.stamp_ns - now_ns > ms_to_ns(self.cfg.max_command_future_ms):
            return "future", vel
        return None, vel

    def offer_twist(self, tw: Twist, now_ns: int) -> str | None:
        """Consider one received twist at robot time ``now_ns``: None if accepted, else the reason
        it was rejected (also counted in :attr:`rejected`)."""
        reason, vel = self._validate(tw, now_ns)
        if reason is not None:
            return self._reject(reason, tw)
        source = tw.source or SERVO
        last_seq, last_heard = self._last_seq.get(source), self._last_heard_ns.get(source)
        restart = tw.seq == 0 and last_seq is not None and last_seq > 0
        if last_seq is not None and tw.seq <= last_seq and not restart:
            return self._reject("duplicate" if tw.seq == last_seq else "out_of_order", tw)
        new_seq = _new_sequence(tw.seq, last_seq, last_heard, now_ns, self._watchdog_ns)
        self._last_heard_ns[source] = now_ns
        self._last_seq[source] = tw.seq
        blocked = self._blocked_reason(source, new_seq)
        if blocked is not None:
            return self._reject(blocked, tw)
        self._need_new_sequence = False
        if self.pstop is not None:
            log.info("protective stop cleared by a new command sequence from %r", source)
            self.pstop = None
        speed = float(np.linalg.norm(vel))
        capped = speed > self.cfg.speed_cap_m_s
        if capped:
            vel = vel * (self.cfg.speed_cap_m_s / speed)
        self._cmd = _Command(vel, tw.seq, source, now_ns, capped)
        self._watchdog_tripped = False
        self.accepted += 1
        if source == SERVO:
            self.last_accepted_seq = tw.seq
        return None

    def _blocked_reason(self, source: str, new_seq: bool) -> str | None:
        if self.estop:
            return "estop"
        if self.arm_faults:
            return "arm_fault"
        if source != self.owner:
            return "not_owner"
        if source == SERVO and self.cfg.require_servo_liveliness and not self.servo_alive:
            return "no_servo_liveliness"
        if self.pstop is not None and not (self.pstop.retract_done and new_seq):
            return "protective_stop"
        if self._need_new_sequence and not new_seq:
            return "awaiting_new_sequence"
        return None

    def _drop_command(self, need_new_sequence: bool = True) -> None:
        self._cmd = None
        if need_new_sequence:
            self._need_new_sequence = True

    def on_estop(self, msg: EStop) -> None:
        """Apply an EStop message: engage latches, ``engage=False`` releases."""
        if msg.engage:
            self.engage_estop(msg.reason, msg.source)
        else:
            self.release_estop(msg.source)

    def engage_estop(self, reason: str = "", source: str = "") -> None:
        """Latch the e-stop (hard stop, no motion until :meth:`release_estop`)."""
        if not self.estop:
            log.warning("E-STOP engaged by %r: %s", source, reason)
        self.estop = True
        self.estop_reason = reason or "e-stop"
        self._drop_command()

    def release_estop(self, source: str = "") -> None:
        """Explicit release of the e-stop; motion needs a new command sequence afterwards."""
        if self.estop:
            log.warning("e-stop released by %r", source)
        self.estop = False
        self.estop_reason = ""
        self._drop_command()

    def clear_protective_stop(self) -> bool:
        """Explicitly clear a protective stop (returns whether one was latched). The retract, if
        unfinished, is abandoned; the arm holds until a new command sequence."""
        was = self.pstop is not None
        if was:
            log.info("protective stop cleared explicitly")
        self.pstop = None
        self._drop_command()
        return was

    def set_arm_faults(self, faults: list[str]) -> None:
        """Feed the arm backend's faults (latched there, cleared only by its explicit reset).
        While any is present the arm is held; a change drops the command, so motion after the
        reset needs a new command sequence."""
        if faults == self.arm_faults:
            return
        if faults:
            log.warning("arm fault(s) %s: holding the arm", faults)
        else:
            log.info("arm faults cleared")
        self.arm_faults = list(faults)
        self._drop_command()

    def set_servo_alive(self, alive: bool) -> None:
        """Feed servo's liveliness; any change drops the current servo command."""
        if alive == self.servo_alive:
            return
        log.info("servo liveliness %s", "regained" if alive else "lost")
        self.servo_alive = alive
        if self._cmd is not None and self._cmd.source == SERVO:
            self._cmd = None
        self._need_new_sequence = True

    def set_owner(self, source: str) -> None:
        """Choose whose commands move the arm (``servo`` or ``handheld``); drops the current command."""
        if source != self.owner:
            self.owner = source
            self._drop_command()

    def reset(self) -> None:
        """After a simulation reset or teleport: drop the command, the protective stop, the
        watchdog state and the sequence history. The e-stop stays latched."""
        self.pstop = None
        self._cmd = None
        self._last_seq.clear()
        self._last_heard_ns.clear()
        self._watchdog_tripped = False
        self._need_new_sequence = False

    # ------------------------------------------------------------------ output

    def _check_force(self, tip_pos_m: np.ndarray, ext_force_n: float) -> None:
        if self.pstop is None and ext_force_n > self.cfg.force_limit_n:
            log.warning("contact force %.2f N > %.2f N: protective stop, retract %.0f mm",
                        ext_force_n, self.cfg.force_limit_n, self.cfg.retract_mm)
            target = min(float(tip_pos_m[2]) + self.cfg.retract_mm / 1000.0, float(self._hi[2]))
            self.pstop = _ProtectiveStop(f"force {ext_force_n:.2f} N", target)
            self._drop_command()

    def _clip_workspace(self, tip_pos_m: np.ndarray, vel: np.ndarray) -> np.ndarray:
        """Limit each outward velocity component to (distance to the wall) / ``workspace_brake_s``:
        the tip slows as it nears a wall and never crosses it; at or beyond it, zero."""
        brake = max(self.cfg.workspace_brake_s, 1e-6)
        room_hi = np.maximum(self._hi - tip_pos_m, 0.0) / brake
        room_lo = np.maximum(tip_pos_m - self._lo, 0.0) / brake
        out = np.clip(vel, -room_lo, room_hi)
        outside = bool(np.any(tip_pos_m > self._hi) or np.any(tip_pos_m < self._lo))
        self._workspace_hit = bool(np.any(np.abs(out - vel) > 1e-12)) or outside
        return out

    def _retract_velocity(self, tip_pos_m: np.ndarray) -> np.ndarray:
        assert self.pstop is not None
        if not self.pstop.retract_done and tip_pos_m[2] < self.pstop.target_z_m:
            return np.array([0.0, 0.0, self.cfg.retract_speed_m_s])
        self.pstop.retract_done = True
        return np.zeros(3)

    def _commanded_velocity(self, now_ns: int) -> np.ndarray:
        cmd = self._cmd
        if cmd is None:
            return np.zeros(3)
        if now_ns - cmd.rx_ns >= self._watchdog_ns:
            log.info("watchdog: no command for %.0f ms, stopping", (now_ns - cmd.rx_ns) / 1e6)
            self._watchdog_tripped = True
            self._cmd = None
            return np.zeros(3)
        if cmd.source == SERVO and self.cfg.require_servo_liveliness and not self.servo_alive:
            self._drop_command()
            return np.zeros(3)
        return cmd.vel_m_s

    def command(self, now_ns: int, tip_pos_m: np.ndarray, ext_force_n: float) -> SafetyOutput:
        """The tip velocity (world, m/s) the controller may execute now, with mode and faults."""
        tip = np.asarray(tip_pos_m, dtype=float)
        if self.estop:
            return SafetyOutput(np.zeros(3), RobotMode.ESTOP, self._faults(), hard_stop=True)
        if self.arm_faults:
            return SafetyOutput(np.zeros(3), RobotMode.ARM_FAULT, self._faults(), hard_stop=True)
        self._check_force(tip, ext_force_n)
        if self.pstop is not None:
            vel = self._clip_workspace(tip, self._retract_velocity(tip))
            return SafetyOutput(vel, RobotMode.PROTECTIVE_STOP, self._faults())
        vel = self._clip_workspace(tip, self._commanded_velocity(now_ns))
        mode = RobotMode.IDLE
        if self._cmd is not None:
            mode = RobotMode.HANDHELD if self._cmd.source != SERVO else RobotMode.SERVO
        return SafetyOutput(vel, mode, self._faults(), hold_orientation=self._cmd is not None)

    def _faults(self) -> list[str]:
        out = []
        if self.estop:
            out.append("estop")
        out.extend(self.arm_faults)
        if self.pstop is not None:
            out.append("force_limit")
        if self._watchdog_tripped:
            out.append("watchdog")
        if self._workspace_hit:
            out.append("workspace")
        if self._cmd is not None and self._cmd.capped:
            out.append("speed_cap")
        if self.cfg.require_servo_liveliness and not self.servo_alive:
            out.append("no_servo_liveliness")
        return out

    @property
    def active_source(self) -> str | None:
        """Source of the command currently executed (None when holding)."""
        return None if self._cmd is None else self._cmd.source
