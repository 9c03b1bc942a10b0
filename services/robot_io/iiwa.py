"""Real-arm backend: the KUKA LBR iiwa 14 R820 through the KUKA Fast Robot Interface (FRI).

The bridge is ``pyfri`` (lbr-stack/pyfri, pybind11 bindings of KUKA's FRI client SDK: classes
``LBRClient`` and ``ClientApplication``, enums ``ESessionState``, ``EConnectionQuality``,
``ESafetyState``), built on the robot host against the FRI SDK version of the controller. The
module names tried (``pyfri``, ``pyFRI``, ``pyFRIClient``: the names its releases used) are
configuration (``bridge_modules``); the bridge is imported only when this backend is chosen, and
a missing one raises :class:`~services.robot_io.backends.BackendUnavailableError` with the fix.

The arm runs an FRI joint-position overlay (Sunrise application in the ``LBRJointSineOverlay``
style, client command mode POSITION, send period ``send_period_ms``). Each :meth:`IiwaFriArm.step`
is one FRI cycle (``ClientApplication.step``: the SDK receives the controller's state and calls
``onStateChange`` / ``monitor`` / ``waitForCommand`` / ``command``). In ``command`` the commanded
joint velocity is integrated into the joint-position command (``q_cmd += dq * sample_time``),
bounded per cycle and kept ``joint_limit_margin_rad`` inside the controller's own limits.

**Commanding is guarded.** The overlay moves only while the session is COMMANDING_ACTIVE, the
connection quality GOOD or EXCELLENT, the safety state NORMAL_OPERATION and no cycle was missed
(controller timestamp advancing by one sample time). Anything else latches an
:class:`~common.schemas.ArmFault` in the very cycle it is seen: from that cycle on the command is
the position last sent (the arm stops), velocity commands are ignored, and only
:meth:`IiwaFriArm.clear_faults` (robot_io's ``clear`` command) resumes, and only while the
session is back in COMMANDING_ACTIVE with a good connection. Before the session first becomes
COMMANDING_ACTIVE the arm is simply not commanded (``fri_session`` is reported, not latched).

The robot clock is the controller's FRI timestamp. Tip pose and Jacobian come from the DH model
(:mod:`services.robot_io.kinematics`) at the measured joint angles; the external force is the z
component of ``pinv(J^T) tau_ext`` (an estimate: assumes ``tau_ext = J^T F`` at the tip).

Tested in a closed loop against :mod:`services.robot_io.sim.fri_standin`, a stand-in of the
bridge's client API whose robot is the MuJoCo twin (no arm in CI).
"""

from __future__ import annotations

import importlib
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.errors import ConfigError, SafetyError
from common.schemas import ArmFault

from . import kinematics as kin
from .arm import JointLimits

log = logging.getLogger(__name__)

BRIDGE_MODULES = ("pyfri", "pyFRI", "pyFRIClient")
GOOD_QUALITIES = ("GOOD", "EXCELLENT")
SEND_PERIOD_RANGE_MS = (5.0, 10.0)


@dataclass
class IiwaConfig:
    """Connection to the KUKA Sunrise controller's FRI, its timing and the tool geometry."""

    hostname: str = ""
    """Controller address (empty: FRI's default, the KONI interface peer)."""
    port: int = 30200
    """FRI UDP port."""
    probe_length_m: float = 0.12
    """Probe-tip offset along the flange z axis (measure on the real tool)."""
    max_step_rad: float = 0.002
    """Largest joint-position change sent in one FRI cycle (rad), a last sanity bound."""
    bridge_modules: list[str] = field(default_factory=lambda: list(BRIDGE_MODULES))
    """Python modules tried in order for the FRI client bindings."""
    send_period_ms: float = 5.0
    """FRI send period of the Sunrise application (5-10 ms); the controller's sample time must match."""
    joint_limit_margin_rad: float = 0.035
    """Commanded joint positions stay this far inside the controller's own limits (rad, ~2 deg)."""
    missed_cycle_tolerance: float = 0.5
    """A controller timestamp step above (1 + this) sample times is a missed cycle (a fault)."""

    def validate(self) -> None:
        """Raise ConfigError for a send period outside 5-10 ms or a negative margin/tolerance."""
        lo, hi = SEND_PERIOD_RANGE_MS
        if not lo <= self.send_period_ms <= hi:
            raise ConfigError(f"iiwa.send_period_ms {self.send_period_ms} outside {lo}-{hi} ms")
        if self.joint_limit_margin_rad < 0 or self.missed_cycle_tolerance <= 0 or self.max_step_rad <= 0:
            raise ConfigError("iiwa: joint_limit_margin_rad >= 0, missed_cycle_tolerance > 0 and "
                              "max_step_rad > 0 required")
        if not self.bridge_modules:
            raise ConfigError("iiwa.bridge_modules is empty")


def import_bridge(names: Sequence[str] = BRIDGE_MODULES) -> Any:
    """Import the first FRI bridge module of ``names``, or raise BackendUnavailableError naming the fix."""
    from .backends import BackendUnavailableError

    errors = []
    for name in names:
        try:
            return importlib.import_module(name)
        except ImportError as exc:
            errors.append(f"{name}: {exc}")
    raise BackendUnavailableError(
        "iiwa backend needs the KUKA FRI Python bridge 'pyfri' (https://github.com/lbr-stack/pyfri), "
        "built against the controller's FRI client SDK on the robot host (see docs/hardware.md); "
        "it is not installed here (" + "; ".join(errors) + ")")


def _name(value: Any) -> str:
    """Enum member name of a bridge enum value (pybind11 enums and IntEnums both have ``name``)."""
    return str(getattr(value, "name", value))


@dataclass
class _Latch:
    fault: str
    detail: str
    stamp_ns: int


class IiwaFriArm:
    """:class:`~services.robot_io.arm.Arm` on the real iiwa 14 through FRI (joint-position overlay),
    with the session/quality/cycle guard of the module docstring.

    ``bridge``: the FRI bindings module (default: imported from ``cfg.bridge_modules``).
    """

    def __init__(self, cfg: IiwaConfig, *, bridge: Any = None) -> None:
        cfg.validate()
        self.cfg = cfg
        lim, margin = kin.IIWA14_LIMITS, cfg.joint_limit_margin_rad
        self.limits = JointLimits(lim.lower_rad + margin, lim.upper_rad - margin, lim.velocity_rad_s)
        fri = bridge if bridge is not None else import_bridge(cfg.bridge_modules)
        self._fri = fri
        self._dq_cmd = np.zeros(7)
        self._q_cmd: np.ndarray | None = None
        self._q_prev: np.ndarray | None = None
        self._dq_meas = np.zeros(7)
        self._last_stamp_ns: int | None = None
        self._armed = False
        self._latch: _Latch | None = None
        self._waiting_for: list[tuple[str, str]] = [(ArmFault.SESSION, "no FRI state yet")]
        self.cycles = 0
        self._kin: tuple[int, np.ndarray, np.ndarray, np.ndarray] | None = None
        self._client = self._make_client(fri)
        self._app = fri.ClientApplication(self._client)
        if not self._app.connect(cfg.port, cfg.hostname or None):
            raise SafetyError(f"FRI: cannot connect to the KUKA controller on port {cfg.port}")
        self.step()  # first state

    def _make_client(self, fri: Any) -> Any:
        arm = self

        class _Client(fri.LBRClient):  # type: ignore[misc, name-defined]
            def __init__(self) -> None:
                super().__init__()

            def onStateChange(self, old_state: Any, new_state: Any) -> None:  # noqa: N802 (FRI's names)
                arm._guarded(self, lambda: arm._on_state_change(old_state, new_state))

            def monitor(self) -> None:
                arm._guarded(self, lambda: arm._on_monitor(self))

            def waitForCommand(self) -> None:  # noqa: N802
                arm._guarded(self, lambda: arm._on_wait(self), command=True)

            def command(self) -> None:
                arm._guarded(self, lambda: arm._on_command(self), command=True)

        return _Client()

    # ------------------------------------------------------------ FRI callbacks (inside step)

    def _guarded(self, client: Any, fn: Callable[[], None], command: bool = False) -> None:
        """Run a callback; an error in it latches a controller fault and still sends the hold."""
        try:
            fn()
        except Exception as exc:  # an error escaping into the C++ SDK would end the session
            log.exception("FRI callback failed")
            self._set_latch(ArmFault.CONTROLLER, f"FRI callback error: {type(exc).__name__}: {exc}")
            if command:
                self._send_hold(client)

    def _on_state_change(self, old: Any, new: Any) -> None:
        log.info("FRI session %s -> %s", _name(old), _name(new))

    def _on_monitor(self, client: Any) -> None:
        self._observe(client.robotState())
        self._q_cmd = None  # not commanding: start again from the controller's position

    def _on_wait(self, client: Any) -> None:
        state = client.robotState()
        self._observe(state)
        self._q_cmd = None
        client.robotCommand().setJointPosition(np.asarray(state.getIpoJointPosition(), dtype=np.float32))

    def _on_command(self, client: Any) -> None:
        state = client.robotState()
        self._observe(state)
        if self._q_cmd is None:
            self._q_cmd = np.asarray(state.getIpoJointPosition(), dtype=float)
        if self._latch is None and self._armed:
            step = np.clip(self._dq_cmd * state.getSampleTime(), -self.cfg.max_step_rad, self.cfg.max_step_rad)
            self._q_cmd = np.clip(self._q_cmd + step, self.limits.lower_rad, self.limits.upper_rad)
        client.robotCommand().setJointPosition(self._q_cmd.astype(np.float32))

    def _send_hold(self, client: Any) -> None:
        q = self._q_cmd if self._q_cmd is not None else np.asarray(client.robotState().getIpoJointPosition())
        client.robotCommand().setJointPosition(np.asarray(q, dtype=np.float32))

    # ------------------------------------------------------------ the guard

    def _problems(self, state: Any) -> list[tuple[str, str]]:
        """(fault, detail) of every condition that forbids commanding in this state."""
        fri, out = self._fri, []
        session = state.getSessionState()
        if session != fri.ESessionState.COMMANDING_ACTIVE:
            out.append((ArmFault.SESSION, f"session {_name(session)}"))
        quality = state.getConnectionQuality()
        if _name(quality) not in GOOD_QUALITIES:
            out.append((ArmFault.QUALITY, f"connection quality {_name(quality)}"))
        safety = state.getSafetyState()
        if safety != fri.ESafetyState.NORMAL_OPERATION:
            out.append((ArmFault.CONTROLLER, f"safety state {_name(safety)}"))
        period_s = float(state.getSampleTime())
        if abs(period_s * 1e3 - self.cfg.send_period_ms) > 0.05:
            out.append((ArmFault.CONTROLLER, f"FRI sample time {period_s * 1e3:.1f} ms, configured "
                                             f"iiwa.send_period_ms {self.cfg.send_period_ms:.1f} ms"))
        return out

    def _observe(self, state: Any) -> None:
        """Track measured motion and the controller clock; latch or arm the guard for this cycle."""
        stamp = int(state.getTimestampSec()) * 1_000_000_000 + int(state.getTimestampNanoSec())
        period_ns = float(state.getSampleTime()) * 1e9
        q = np.asarray(state.getMeasuredJointPosition(), dtype=float)
        if self._q_prev is not None and self._last_stamp_ns is not None and stamp > self._last_stamp_ns:
            self._dq_meas = (q - self._q_prev) / ((stamp - self._last_stamp_ns) / 1e9)
        gap_ns = 0 if self._last_stamp_ns is None else stamp - self._last_stamp_ns
        self._q_prev, self._last_stamp_ns = q, stamp
        problems = self._problems(state)
        if gap_ns > (1.0 + self.cfg.missed_cycle_tolerance) * period_ns:
            problems.append((ArmFault.MISSED_CYCLE, f"controller clock jumped {gap_ns / 1e6:.1f} ms"))
        self._waiting_for = problems
        if not self._armed:
            if not problems:
                self._armed = True
                log.info("FRI commanding active (quality %s): motion enabled",
                         _name(state.getConnectionQuality()))
            return
        if problems and self._latch is None:
            self._set_latch(*problems[0], stamp_ns=stamp)

    def _set_latch(self, fault: str, detail: str, stamp_ns: int | None = None) -> None:
        if self._latch is not None:
            return
        stamp = stamp_ns if stamp_ns is not None else (self._last_stamp_ns or 0)
        self._latch = _Latch(fault, detail, stamp)
        self._dq_cmd = np.zeros(7)
        log.error("FRI fault %s (%s): commanding stopped, holding; reset with the clear command", fault, detail)

    # ------------------------------------------------------------ faults (robot_io's seam)

    def faults(self) -> list[str]:
        """Active arm faults: the latched :class:`ArmFault` (until :meth:`clear_faults`), or,
        before the session first allowed commanding, what it is still waiting for (not latched)."""
        if self._latch is not None:
            return [self._latch.fault]
        return [] if self._armed else list(dict.fromkeys(f for f, _ in self._waiting_for))

    def fault_detail(self) -> str:
        """Why the latched fault was raised, or what the start waits for ("" if commanding)."""
        if self._latch is not None:
            return f"{self._latch.fault}: {self._latch.detail}"
        return "" if self._armed else "; ".join(d for _, d in self._waiting_for)

    def clear_faults(self) -> list[str]:
        """Explicit reset of a latched fault; returns the faults cleared. Refused (SafetyError)
        unless the last FRI state allows commanding (COMMANDING_ACTIVE, quality GOOD or better,
        normal safety state). Motion resumes from the controller's current position."""
        if self._latch is None:
            return []
        problems = self._problems(self._client.robotState())
        if problems:
            raise SafetyError("cannot clear the FRI fault yet: " + "; ".join(d for _, d in problems))
        cleared = [self._latch.fault]
        log.warning("FRI fault %s cleared by an explicit reset", self.fault_detail())
        self._latch = None
        self._q_cmd = None
        self._dq_cmd = np.zeros(7)
        return cleared

    def resync(self) -> None:
        """The arm moved outside FRI (a simulator teleport; never on the real arm): forget the
        command and measurement history, so the next command starts from the controller's position."""
        self._q_cmd = self._q_prev = self._last_stamp_ns = None
        self._kin = None
        self._dq_cmd = np.zeros(7)
        self._dq_meas = np.zeros(7)

    # ------------------------------------------------------------ Arm

    def _state(self) -> Any:
        return self._client.robotState()

    @property
    def control_period_s(self) -> float:
        """FRI sample time (s)."""
        return float(self._state().getSampleTime())

    def time_ns(self) -> int:
        """Controller timestamp (ns)."""
        s = self._state()
        return int(s.getTimestampSec()) * 1_000_000_000 + int(s.getTimestampNanoSec())

    def q(self) -> np.ndarray:
        """Measured joint positions (rad)."""
        return np.asarray(self._state().getMeasuredJointPosition(), dtype=float)

    def dq(self) -> np.ndarray:
        """Joint velocities from the last two measured positions (FRI reports no velocity), rad/s."""
        return self._dq_meas.copy()

    def _kinematics(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tip position, rotation and Jacobian (DH model) at this cycle's measured angles, computed
        once per FRI cycle (the control loop asks several times)."""
        if self._kin is None or self._kin[0] != self.cycles:
            q = self.q()
            pos, rot = kin.tip_pose(q, self.cfg.probe_length_m)
            self._kin = (self.cycles, pos, rot, kin.tip_jacobian(q, self.cfg.probe_length_m))
        return self._kin[1], self._kin[2], self._kin[3]

    def tip_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Tip pose from the DH model at the measured joint angles."""
        pos, rot, _ = self._kinematics()
        return pos.copy(), rot.copy()

    def tip_jacobian(self) -> np.ndarray:
        """Tip Jacobian from the DH model."""
        return self._kinematics()[2].copy()

    def tip_velocity(self) -> np.ndarray:
        """Tip linear velocity from the Jacobian and the measured joint velocity (m/s)."""
        return self._kinematics()[2][:3] @ self._dq_meas

    def command_joint_velocity(self, dq_rad_s: np.ndarray) -> None:
        """Joint velocity integrated into the position overlay from the next FRI cycle (ignored
        while a fault is latched or the session is not commanding)."""
        if self._latch is None:
            self._dq_cmd = np.asarray(dq_rad_s, dtype=float).copy()

    def step(self) -> None:
        """Serve one FRI cycle. A failed step (connection lost) latches a controller fault and
        waits one send period, so a dead link does not spin the control loop."""
        try:
            ok = bool(self._app.step())
        except Exception as exc:  # the bridge's own errors (pybind11 raises RuntimeError subclasses)
            log.exception("FRI step failed")
            ok, why = False, f"FRI step error: {type(exc).__name__}: {exc}"
        else:
            why = "FRI connection lost (ClientApplication.step failed)"
        self.cycles += 1
        if not ok:
            self._armed = True  # a lost session always needs the explicit reset
            self._set_latch(ArmFault.CONTROLLER, why)
            time.sleep(self.cfg.send_period_ms / 1e3)

    def external_force_n(self) -> float:
        """Estimated external force along +z at the tip (N) from the external joint torques."""
        tau = np.asarray(self._state().getExternalTorque(), dtype=float)
        wrench = np.linalg.pinv(self.tip_jacobian().T) @ tau
        return float(wrench[2])

    def close(self) -> None:
        """Disconnect from the controller."""
        self._app.disconnect()
