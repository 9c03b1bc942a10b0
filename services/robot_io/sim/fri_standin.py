"""STAND-IN of the KUKA FRI client API (lbr-stack's ``pyfri``) whose robot is a simulated arm.

This is test/simulation code, never the real robot's path: it lets robot_io's real FRI backend
(:class:`services.robot_io.iiwa.IiwaFriArm`) run unchanged against the MuJoCo twin, so a scan
goes through the FRI backend's code (``backend: iiwa-twin``, ``drs demo --set backend=iiwa-twin``).

:func:`make_bridge` returns a namespace with the names the bridge exposes and the backend uses:
``LBRClient`` (``robotState()``, ``robotCommand()``; the client overrides ``onStateChange``,
``monitor``, ``waitForCommand``, ``command``), ``ClientApplication`` (``connect``, ``step``,
``disconnect``), ``LBRState`` getters (``getSessionState``, ``getConnectionQuality``,
``getSafetyState``, ``getSampleTime``, ``getTimestampSec``/``NanoSec``,
``getMeasuredJointPosition``, ``getIpoJointPosition``, ``getExternalTorque``; float32 arrays as
pyfri returns), ``LBRCommand.setJointPosition`` and the enums ``ESessionState``,
``EConnectionQuality``, ``ESafetyState`` with the SDK's member names and values.

The simulated controller (:class:`StandInController`) behaves like the Sunrise side of one FRI
session: one ``ClientApplication.step`` = one send period; the state goes to the client, the
SDK-style dispatch calls the callbacks, and the robot executes the joint position the client sent
during the next period (the robot reaches it: a position-controlled arm). Outside
COMMANDING_ACTIVE it holds. A bad connection quality does *not* stop it here (a worst case: only
the client's own guard can stop the arm). Tests inject what a real cell does: quality and session
changes (now, at a robot time or when a condition on the robot holds), missed cycles, a safety
stop and a lost connection; every cycle is logged (:attr:`StandInController.log`).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from types import SimpleNamespace
from typing import Any

import numpy as np

from ..iiwa import IiwaConfig, IiwaFriArm

log = logging.getLogger(__name__)


class ESessionState(IntEnum):
    """FRI session states (KUKA::FRI::ESessionState)."""

    IDLE = 0
    MONITORING_WAIT = 1
    MONITORING_READY = 2
    COMMANDING_WAIT = 3
    COMMANDING_ACTIVE = 4


class EConnectionQuality(IntEnum):
    """FRI connection quality (KUKA::FRI::EConnectionQuality)."""

    POOR = 0
    FAIR = 1
    GOOD = 2
    EXCELLENT = 3


class ESafetyState(IntEnum):
    """FRI safety state (KUKA::FRI::ESafetyState)."""

    NORMAL_OPERATION = 0
    SAFETY_STOP_LEVEL_0 = 1
    SAFETY_STOP_LEVEL_1 = 2
    SAFETY_STOP_LEVEL_2 = 3


START_SEQUENCE = (ESessionState.MONITORING_WAIT, ESessionState.MONITORING_READY, ESessionState.COMMANDING_WAIT,
                  ESessionState.COMMANDING_ACTIVE)


@dataclass
class CycleRecord:
    """One FRI cycle as the simulated controller saw it."""

    stamp_ns: int
    session: ESessionState
    quality: EConnectionQuality
    safety: ESafetyState
    q_set_rad: np.ndarray | None  # the joint position the client sent this cycle (None: none)
    q_rad: np.ndarray
    tip_pos_m: np.ndarray


@dataclass
class _Event:
    at_ns: int | None
    when: Callable[[Any], bool] | None
    changes: dict[str, Any]


class StandInController:
    """The simulated Sunrise controller behind the stand-in bridge; ``robot`` is an
    :class:`~services.robot_io.arm.Arm` (the MuJoCo twin, or a kinematic arm in unit tests)
    stepped ``period / robot.control_period_s`` times per FRI cycle."""

    def __init__(self, robot: Any, sample_time_s: float = 0.005, *, port: int = 30200) -> None:
        self.robot = robot
        self.sample_time_s = sample_time_s
        self.port = port
        ratio = sample_time_s / robot.control_period_s
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(f"FRI sample time {sample_time_s} s is not a multiple of the robot's "
                             f"period {robot.control_period_s} s")
        self.substeps = int(round(ratio))
        self.session = ESessionState.IDLE
        self.quality = EConnectionQuality.EXCELLENT
        self.safety = ESafetyState.NORMAL_OPERATION
        self.ipo_q = np.asarray(robot.q(), dtype=float)
        self.q_set: np.ndarray | None = None
        self.connected = False
        self.skip_cycles = 0
        self.fail_steps = 0
        self.log: list[CycleRecord] = []
        self.start_sequence = list(START_SEQUENCE)
        """Session states the Sunrise application still has to go through after connect."""
        self._events: list[_Event] = []
        self._lock = threading.Lock()

    # ------------------------------------------------------------ injection (tests)

    def schedule(self, *, at_ns: int | None = None, when: Callable[[Any], bool] | None = None,
                 **changes: Any) -> None:
        """Apply ``changes`` (``session=``, ``quality=``, ``safety=``, ``skip_cycles=``,
        ``fail_steps=``) at the first cycle at or after robot time ``at_ns``, or at the first
        cycle where ``when(robot)`` is true (neither: the next cycle). Changes apply after the
        robot's period in that cycle, before the client hears the state; ``skip_cycles`` and
        ``fail_steps`` act from the following cycle."""
        with self._lock:
            self._events.append(_Event(at_ns, when, changes))

    def resync(self) -> None:
        """After the robot was teleported: the interpolator position is the robot's again."""
        self.ipo_q = np.asarray(self.robot.q(), dtype=float)
        self.q_set = None

    def _apply_events(self, now_ns: int) -> None:
        with self._lock:
            due = [e for e in self._events if (e.at_ns is None or now_ns >= e.at_ns)
                   and (e.when is None or e.when(self.robot))]
            self._events = [e for e in self._events if e not in due]
        for e in due:
            log.info("stand-in controller at %.3f s: %s", now_ns / 1e9, e.changes)
            for k, v in e.changes.items():
                setattr(self, k, v)

    # ------------------------------------------------------------ one period of the robot

    def execute(self) -> None:
        """The robot runs one send period: toward the client's position while commanding, else holds."""
        commanding = self.session == ESessionState.COMMANDING_ACTIVE and self.q_set is not None
        target = self.q_set if commanding else self.ipo_q
        assert target is not None
        for _ in range(self.substeps):
            dq = (target - np.asarray(self.robot.q(), dtype=float)) / self.robot.control_period_s
            self.robot.command_joint_velocity(dq)
            self.robot.step()
        if commanding:
            self.ipo_q = np.asarray(target, dtype=float).copy()
        self.q_set = None

    def time_ns(self) -> int:
        """Controller clock: the simulated robot's clock (ns)."""
        return int(self.robot.time_ns())

    def external_torque(self) -> np.ndarray:
        """tau_ext = J^T F of the robot's tip force along +z (what the torque sensors would see)."""
        jac = self.robot.tip_jacobian()
        return jac.T @ np.array([0.0, 0.0, float(self.robot.external_force_n()), 0.0, 0.0, 0.0])


class _State:
    """LBRState of the stand-in (read-only view of the controller)."""

    def __init__(self, ctl: StandInController) -> None:
        self._c = ctl

    def getSampleTime(self) -> float:  # noqa: N802 (the SDK's names)
        return self._c.sample_time_s

    def getSessionState(self) -> ESessionState:  # noqa: N802
        return self._c.session

    def getConnectionQuality(self) -> EConnectionQuality:  # noqa: N802
        return self._c.quality

    def getSafetyState(self) -> ESafetyState:  # noqa: N802
        return self._c.safety

    def getTimestampSec(self) -> int:  # noqa: N802
        return self._c.time_ns() // 1_000_000_000

    def getTimestampNanoSec(self) -> int:  # noqa: N802
        return self._c.time_ns() % 1_000_000_000

    def getMeasuredJointPosition(self) -> np.ndarray:  # noqa: N802
        return np.asarray(self._c.robot.q(), dtype=np.float32)

    def getIpoJointPosition(self) -> np.ndarray:  # noqa: N802
        return self._c.ipo_q.astype(np.float32)

    def getExternalTorque(self) -> np.ndarray:  # noqa: N802
        return self._c.external_torque().astype(np.float32)


class _Command:
    """LBRCommand of the stand-in."""

    def __init__(self, ctl: StandInController) -> None:
        self._c = ctl

    def setJointPosition(self, q: np.ndarray) -> None:  # noqa: N802
        arr = np.asarray(q, dtype=float)
        if arr.shape != (7,) or not np.all(np.isfinite(arr)):
            raise ValueError(f"setJointPosition: 7 finite values expected, got {q!r}")
        self._c.q_set = arr


def make_bridge(ctl: StandInController) -> SimpleNamespace:
    """A bridge namespace (what ``import pyfri`` gives) bound to the simulated controller ``ctl``."""

    class LBRClient:
        """Stand-in of pyfri.LBRClient: the callbacks are the client's to override."""

        def __init__(self) -> None:
            self._state, self._command = _State(ctl), _Command(ctl)

        def robotState(self) -> _State:  # noqa: N802
            return self._state

        def robotCommand(self) -> _Command:  # noqa: N802
            return self._command

        def onStateChange(self, old_state: ESessionState, new_state: ESessionState) -> None:  # noqa: N802
            raise NotImplementedError

        def monitor(self) -> None:
            raise NotImplementedError

        def waitForCommand(self) -> None:  # noqa: N802
            raise NotImplementedError

        def command(self) -> None:
            raise NotImplementedError

    class ClientApplication:
        """Stand-in of pyfri.ClientApplication: ``step`` is one FRI cycle."""

        def __init__(self, client: LBRClient) -> None:
            self.client = client
            self._last = ESessionState.IDLE

        def connect(self, port: int, hostname: str | None = None) -> bool:
            ctl.connected = port == ctl.port
            return ctl.connected

        def disconnect(self) -> None:
            ctl.connected = False

        def step(self) -> bool:
            if not ctl.connected:
                return False
            if ctl.fail_steps > 0:
                ctl.fail_steps -= 1
                return False
            for _ in range(1 + ctl.skip_cycles):  # skipped cycles: the robot runs on, the client hears nothing
                ctl.execute()
            ctl.skip_cycles = 0
            if ctl.start_sequence:
                ctl.session = ctl.start_sequence.pop(0)
            ctl._apply_events(ctl.time_ns())
            if ctl.session != self._last:
                self.client.onStateChange(self._last, ctl.session)
                self._last = ctl.session
            if ctl.session == ESessionState.COMMANDING_ACTIVE:
                self.client.command()
            elif ctl.session == ESessionState.COMMANDING_WAIT:
                self.client.waitForCommand()
            elif ctl.session != ESessionState.IDLE:
                self.client.monitor()
            ctl.log.append(CycleRecord(ctl.time_ns(), ctl.session, ctl.quality, ctl.safety,
                                       None if ctl.q_set is None else ctl.q_set.copy(),
                                       np.asarray(ctl.robot.q(), dtype=float),
                                       np.asarray(ctl.robot.tip_pose()[0], dtype=float)))
            return True

    return SimpleNamespace(LBRClient=LBRClient, ClientApplication=ClientApplication, ESessionState=ESessionState,
                           EConnectionQuality=EConnectionQuality, ESafetyState=ESafetyState,
                           FRI_CLIENT_VERSION="1.15-stand-in")


class FriTwin:
    """The MuJoCo twin driven through robot_io's real FRI backend: every :class:`Arm` call goes to
    :class:`IiwaFriArm` (the backend's code), which talks FRI to the stand-in controller whose
    robot is ``twin``; the twin-only features (cameras, truth, reset, samples, teleports) are the
    twin's, with the FRI side re-synchronised after each teleport."""

    def __init__(self, twin: Any, cfg: IiwaConfig | None = None) -> None:
        cfg = cfg or IiwaConfig()
        cfg.probe_length_m = float(getattr(twin, "probe_length_m", cfg.probe_length_m))
        self.twin = twin
        self.controller = StandInController(twin, cfg.send_period_ms / 1e3, port=cfg.port)
        self.fri = IiwaFriArm(cfg, bridge=make_bridge(self.controller))
        while self.fri.faults() and self.controller.start_sequence:  # the Sunrise app's start sequence
            self.fri.step()
        self.limits = self.fri.limits
        self.cameras = getattr(twin, "cameras", {})
        self.sample_ids = getattr(twin, "sample_ids", ())

    # Arm: the FRI backend
    @property
    def control_period_s(self) -> float:
        """FRI sample time (s)."""
        return self.fri.control_period_s

    def time_ns(self) -> int:
        """The controller's FRI timestamp (ns)."""
        return self.fri.time_ns()

    def q(self) -> np.ndarray:
        """Measured joint positions (rad), through FRI."""
        return self.fri.q()

    def dq(self) -> np.ndarray:
        """Joint velocities from measured positions (rad/s)."""
        return self.fri.dq()

    def tip_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Tip pose of the FRI backend's DH model."""
        return self.fri.tip_pose()

    def tip_jacobian(self) -> np.ndarray:
        """Tip Jacobian of the FRI backend's DH model."""
        return self.fri.tip_jacobian()

    def tip_velocity(self) -> np.ndarray:
        """Tip velocity (m/s) of the FRI backend."""
        return self.fri.tip_velocity()

    def command_joint_velocity(self, dq_rad_s: np.ndarray) -> None:
        """Joint velocity into the FRI position overlay."""
        self.fri.command_joint_velocity(dq_rad_s)

    def step(self) -> None:
        """One FRI cycle."""
        self.fri.step()

    def external_force_n(self) -> float:
        """Tip force estimated by the FRI backend from the external joint torques (N)."""
        return self.fri.external_force_n()

    def faults(self) -> list[str]:
        """The FRI backend's faults."""
        return self.fri.faults()

    def fault_detail(self) -> str:
        """Why the FRI backend faulted."""
        return self.fri.fault_detail()

    def clear_faults(self) -> list[str]:
        """The FRI backend's explicit reset."""
        return self.fri.clear_faults()

    # Twin: the simulator's, then the FRI side follows the teleport
    def reset(self, seed: int | None = None) -> None:
        """Twin reset, then FRI re-synchronised to the new pose."""
        self.twin.reset(seed)
        self._resync()

    def set_sample(self, sample_id: str) -> None:
        """Twin sample choice (a teleport), then FRI re-synchronised."""
        self.twin.set_sample(sample_id)
        self._resync()

    def place_tip(self, pos_m: np.ndarray) -> None:
        """Twin teleport, then FRI re-synchronised."""
        self.twin.place_tip(pos_m)
        self._resync()

    def _resync(self) -> None:
        self.controller.resync()
        self.fri.resync()

    def __getattr__(self, name: str) -> Any:  # truth, surface_z_m, project_scene_px, ...: the twin's
        return getattr(self.twin, name)

    def close(self) -> None:
        """Disconnect FRI and close the twin."""
        self.fri.close()
        closer = getattr(self.twin, "close", None)
        if closer is not None:
            closer()


def make_fri_twin(iiwa: IiwaConfig, sim_kwargs: dict[str, Any]) -> FriTwin:
    """robot_io's ``iiwa-twin`` backend: the MuJoCo twin behind the stand-in FRI bridge."""
    from .twin import make_twin

    return FriTwin(make_twin(**sim_kwargs), IiwaConfig(**vars(iiwa)))
