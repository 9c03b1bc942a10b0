"""The robot_io service: the arm and its cameras on the bus, and the last line of safety.

One control loop thread owns the arm. Every control period (robot time) it

1. applies e-stop messages, then offers received twists to the :class:`SafetyLayer`;
2. answers a few queries (``drs/robot/cmd/<c>``: reset, sample, place, seed, handheld, status,
   clear), so the arm is only ever touched from this thread;
3. asks the safety layer for the tip velocity it may execute (the hand-held driver, when active,
   offers its own twists through the same path) and resolves it to joint velocities with the
   :class:`CartesianController`;
4. publishes RobotState (``state_hz``), both camera images (``hz`` of each camera: the twin's
   renders or a source of :mod:`services.robot_io.cameras`), their CameraInfo (``info_hz``) and,
   for the twin, SimTruth (``truth_hz``), all stamped with the robot clock and scheduled on it;
5. steps the arm, and paces robot time to ``real_time_factor`` (wall-clock pacing only).

``bootstrap`` wires everything from a config and a bus (tests pass a :class:`~common.bus.FakeBus`
and a fake arm); ``run`` opens the Zenoh session and loops until SIGINT/SIGTERM.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from common.bus import Bus, BusConfig, QoS, open_bus
from common.codec import DecodeCounter
from common.config import from_dict
from common.errors import DecodeError, DrsError, SimulationError, ValidationError
from common.keys import Keys
from common.rate import StampRate, WallRate
from common.schemas import EStop, Image, Reply, RobotState, SimTruth, Twist
from common.service import stop_event_on_signals

from . import kinematics as kin
from .arm import Arm, Camera
from .backends import make_backend
from .cameras import ClockMap, Intrinsics, SourceStream, camera_info, host_ns, make_source, twin_intrinsics
from .config import CameraConfig, RobotIoConfig
from .control import CartesianController, Resolution
from .handheld import HandheldDriver, HandheldParams, make_path_trajectory
from .safety import SERVO, SafetyLayer, SafetyOutput

log = logging.getLogger(__name__)

COMMANDS = ("reset", "sample", "place", "seed", "handheld", "status", "clear")
HANDHELD = "handheld"
MAX_HANDHELD_WAYPOINTS = 200


def limit_threads(n: int) -> None:
    """Size the numeric thread pools (BLAS/OpenMP through threadpoolctl, OpenCV, torch if loaded)
    to ``n`` threads: the service runs pinned to 2 cores."""
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(n)
    except ImportError:
        log.info("threadpoolctl not installed: BLAS thread pool left as configured by the environment")
    try:
        import cv2

        cv2.setNumThreads(n)
    except ImportError:
        log.info("OpenCV not installed: JPEG encoding unavailable")
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(n)


def encode_frame(frame: np.ndarray, cam: CameraConfig, *, stamp_ns: int, seq: int, name: str) -> Image:
    """Wrap a camera frame as an :class:`Image`: grey if ``cam.mono``, JPEG if configured."""
    if cam.mono and frame.ndim == 3:
        import cv2

        frame = cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2GRAY)
    if cam.encoding == "jpeg":
        import cv2

        src = cv2.cvtColor(frame, cv2.COLOR_RGB2BGR) if frame.ndim == 3 else frame
        ok, buf = cv2.imencode(".jpg", src, [cv2.IMWRITE_JPEG_QUALITY, int(cam.jpeg_quality)])
        if not ok:
            raise SimulationError(f"camera {name}: JPEG encoding failed")
        return Image(stamp_ns, seq, name, frame.shape[1], frame.shape[0], "jpeg", buf.tobytes())
    return Image.from_array(frame, stamp_ns=stamp_ns, seq=seq, camera=name)


class CameraStream:
    """One camera's publication on robot time: a frame is taken when ``hz`` says so and stamped
    with that robot time. A camera with ``submit()`` (the twin's, rendering in a worker thread)
    renders while the arm keeps stepping; its frame is published once ready, and at the latest
    when the next one is due (so the frame rate in robot time is exact)."""

    def __init__(self, name: str, cam: Camera, cfg: CameraConfig, key: str) -> None:
        self.name, self.cam, self.cfg, self.key = name, cam, cfg, key
        self.rate = StampRate(cfg.hz)
        self.seq = 0
        self._pending: tuple[int, Any] | None = None
        self._async = callable(getattr(cam, "submit", None))

    def _image(self, frame: np.ndarray, stamp_ns: int) -> Image:
        img = encode_frame(frame, self.cfg, stamp_ns=stamp_ns, seq=self.seq, name=self.name)
        self.seq += 1
        return img

    def _finish(self) -> Image:
        assert self._pending is not None
        stamp, fut = self._pending
        self._pending = None
        result = fut.result()
        return self._image(getattr(result, "image", result), stamp)

    def poll(self, now_ns: int) -> list[Image]:
        """Frames ready to publish at robot time ``now_ns`` (starts a new one when due)."""
        out = []
        if self._pending is not None and self._pending[1].done():
            out.append(self._finish())
        if self.rate.due(now_ns):
            if self._pending is not None:
                out.append(self._finish())  # the previous render is late: wait for it
            if self._async:
                self._pending = (now_ns, self.cam.submit())  # type: ignore[attr-defined]
            else:
                out.append(self._image(self.cam.grab(), now_ns))
        return out

    def reset(self) -> None:
        """Forget a frame in flight (after a teleport or reset its content is stale). The render
        is left to finish in its worker (not cancelled); its result is dropped."""
        self._pending = None


# ---------------------------------------------------------------- request arguments


def _number(args: dict[str, Any], name: str, default: float | None = None) -> float:
    value = args.get(name, default)
    if value is None:
        raise ValidationError(f"missing argument {name!r}")
    if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
        raise ValidationError(f"argument {name!r} must be a finite number, got {value!r}")
    return float(value)


def _integer(args: dict[str, Any], name: str, default: int | None = None) -> int:
    value = args.get(name, default)
    if value is None:
        raise ValidationError(f"missing argument {name!r}")
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValidationError(f"argument {name!r} must be an integer, got {value!r}")
    return value


def _point(args: dict[str, Any], name: str) -> list[float]:
    value = args.get(name)
    if not isinstance(value, list | tuple) or len(value) not in (2, 3):
        raise ValidationError(f"argument {name!r} must be [x, y] or [x, y, z] in metres, got {value!r}")
    return [_number({"v": v}, "v") for v in value]


class RobotIoService:
    """robot_io's control loop and bus endpoints (see the module docstring)."""

    def __init__(self, cfg: RobotIoConfig, bus: Bus, arm: Arm, *, is_twin: bool, keys: Keys) -> None:
        self.cfg = cfg
        self.bus = bus
        self.arm = arm
        self.twin: Any = arm if is_twin else None
        self.keys = keys
        self.controller = CartesianController(cfg.control, arm.limits)
        self.safety = SafetyLayer(cfg.safety)
        self.decode_errors = DecodeCounter(log)
        self.seed = cfg.seed
        self._twists = bus.subscribe(keys.twist, capacity=64)
        self._estops = bus.subscribe(keys.estop, capacity=64)
        self._queries = {c: bus.queryable(keys.robot_cmd(c)) for c in COMMANDS}
        self._servo_watch = bus.watch_liveliness(keys.alive("servo"))
        self._handlers: dict[str, Callable[[dict[str, Any]], dict[str, Any]]] = {
            "reset": self._cmd_reset, "sample": self._cmd_sample, "place": self._cmd_place,
            "seed": self._cmd_seed, "handheld": self._cmd_handheld, "status": self._cmd_status,
            "clear": self._cmd_clear,
        }
        self.clock = ClockMap()
        """Host monotonic clock -> robot clock, for the live cameras' frames (observed every step)."""
        self._cameras: list[CameraStream | SourceStream] = self._camera_plan()
        self._camera_infos = self._camera_info_plan()
        self._state_rate = StampRate(cfg.state_hz)
        self._truth_rate = StampRate(cfg.truth_hz)
        self._seq: dict[str, int] = {}
        self.handheld: HandheldDriver | None = None
        self.handheld_result: dict[str, Any] = {}
        self._hh_seq = 0
        self.sample_id = self._truth_sample_id()
        self.last_output = SafetyOutput(np.zeros(3), "idle", [])
        self.last_resolution = Resolution(np.zeros(7))
        self.steps = 0
        self.achieved_rtf = 0.0
        self._rtf_mark: tuple[float, int] | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.controller.reset(arm.tip_pose()[1])
        self._token = bus.declare_token(keys.alive("robot_io"))
        log.info("robot_io ready: backend %s, control period %.1f ms, cameras %s", cfg.backend,
                 arm.control_period_s * 1e3, [c.name for c in self._cameras] or "none")

    # ------------------------------------------------------------ set-up helpers

    def _camera_plan(self) -> list[CameraStream | SourceStream]:
        """A stream per enabled camera: the twin's own (source ``twin``), or the configured
        source built by :func:`services.robot_io.cameras.make_source`."""
        cams = getattr(self.twin, "cameras", None) or getattr(self.arm, "cameras", None) or {}
        plan: list[CameraStream | SourceStream] = []
        for name in dict.fromkeys([*cams, "scene", "wrist"]):
            cam_cfg = getattr(self.cfg, name, None)
            if not isinstance(cam_cfg, CameraConfig):
                cam_cfg = CameraConfig()
            if not cam_cfg.enabled:
                continue
            key = {"scene": self.keys.camera_scene, "wrist": self.keys.camera_wrist}.get(
                name, self.keys.camera(name))
            if cam_cfg.source != "twin":
                source = make_source(name, cam_cfg, prefix=self.keys.prefix)
                plan.append(SourceStream(name, source, cam_cfg, key, self.clock, encode_frame))
            elif name in cams:
                plan.append(CameraStream(name, cams[name], cam_cfg, key))
            elif name in ("scene", "wrist"):
                log.info("camera %s: source twin, but the %s backend renders no frames: not published",
                         name, self.cfg.backend)
        return plan

    def _camera_info_plan(self) -> list[tuple[str, StampRate, Intrinsics, str, str, bool]]:
        """(camera, rate, intrinsics, backend, device, live) of each stream's CameraInfo."""
        out = []
        for stream in self._cameras:
            live = False
            if isinstance(stream, SourceStream):
                desc = stream.source.describe()
                intr, backend, device = stream.source.intrinsics(), str(desc["backend"]), str(desc["device"])
                live = stream.reader is not None
            else:
                intr, backend, device = twin_intrinsics(stream.name, self.twin, stream.cam), "twin", stream.name
            if stream.cfg.info_hz > 0:
                out.append((stream.name, StampRate(stream.cfg.info_hz), intr, backend, device, live))
        return out

    def _truth_sample_id(self) -> str:
        return self.twin.truth().sample_id if self.twin is not None else ""

    def _next_seq(self, stream: str) -> int:
        n = self._seq.get(stream, 0)
        self._seq[stream] = n + 1
        return n

    # ------------------------------------------------------------ inputs

    def _process_estops(self) -> None:
        for item in self._estops.drain():
            msg = self.decode_errors.decode(item.key, item.payload, EStop, text_ok=True)
            if msg is not None:
                self.safety.on_estop(msg)

    def _process_twists(self, now_ns: int) -> None:
        for item in self._twists.drain():
            tw = self.decode_errors.decode(item.key, item.payload, Twist)
            if tw is None:
                continue
            tw.source = SERVO  # whatever it claims, a bus twist is a servo command
            self.safety.offer_twist(tw, now_ns)

    def _process_queries(self) -> None:
        budget = self.cfg.max_queries_per_step
        for name, inbox in self._queries.items():
            while budget > 0:
                q = inbox.try_recv()
                if q is None:
                    break
                budget -= 1
                q.reply(self._answer(name, q))

    def _answer(self, name: str, query: Any) -> Reply:
        try:
            req = query.request()
        except DecodeError as exc:
            self.decode_errors.reject(query.key, str(exc))
            return Reply(False, error=f"{name}: bad request: {exc}")
        if not isinstance(req.args, dict):
            return Reply(False, error=f"{name}: args must be a mapping")
        try:
            return Reply(True, data=self._handlers[name](req.args))
        except (DrsError, ValueError) as exc:
            log.warning("command %s %s refused: %s", name, req.args, exc)
            return Reply(False, error=f"{name}: {exc}")
        except Exception as exc:  # a bug must not kill the control loop; it is logged in full
            log.exception("command %s failed", name)
            return Reply(False, error=f"{name}: internal error: {type(exc).__name__}: {exc}")

    # ------------------------------------------------------------ commands

    def _capability(self, name: str) -> Callable[..., Any]:
        target = self.twin if self.twin is not None else self.arm
        fn = getattr(target, name, None)
        if fn is None:
            raise ValidationError(f"not supported by the {self.cfg.backend} backend")
        return fn

    def _after_teleport(self) -> None:
        self._end_handheld("cancelled: arm teleported")
        for stream in self._cameras:
            stream.reset()
        self.safety.reset()
        self.controller.reset(self.arm.tip_pose()[1])
        self.sample_id = self._truth_sample_id()

    def _cmd_reset(self, args: dict[str, Any]) -> dict[str, Any]:
        """reset {seed?: int}: back to home, clock to 0, randomness reseeded (twin)."""
        seed = _integer(args, "seed", self.seed)
        if self.twin is not None:
            self.twin.reset(seed)
        else:
            self._capability("reset_pose")()
        self._after_teleport()
        return {"seed": seed, "time_ns": self.arm.time_ns(), "tip_pos_m": self.arm.tip_pose()[0].tolist(),
                "sample_id": self.sample_id, "estop": self.safety.estop}

    def _cmd_sample(self, args: dict[str, Any]) -> dict[str, Any]:
        """sample {id: str}: choose the tissue sample under the probe (twin)."""
        sample = args.get("id", args.get("sample_id"))
        if self.twin is None:
            raise ValidationError(f"not supported by the {self.cfg.backend} backend")
        ids = tuple(self.twin.sample_ids)
        if not isinstance(sample, str) or sample not in ids:
            raise ValidationError(f"unknown sample {sample!r}; available: {list(ids)}")
        self.twin.set_sample(sample)
        self._after_teleport()
        return {"sample_id": self.sample_id, "tip_pos_m": self.arm.tip_pose()[0].tolist()}

    def _surface_z(self, x: float, y: float) -> float:
        if self.twin is not None:
            return float(self.twin.surface_z_m(x, y))
        fn = getattr(self.arm, "surface_z_m", None)
        if fn is None:
            raise ValidationError(f"surface height unknown on the {self.cfg.backend} backend: give z")
        return float(fn(x, y))

    def _surface_fn(self) -> Callable[[float, float], float] | None:
        target = self.twin if self.twin is not None else self.arm
        return getattr(target, "surface_z_m", None)

    def _check_in_workspace(self, pos: np.ndarray) -> None:
        lo, hi = np.asarray(self.cfg.safety.workspace_min_m), np.asarray(self.cfg.safety.workspace_max_m)
        if np.any(pos < lo) or np.any(pos > hi):
            raise ValidationError(f"point {np.round(pos, 4).tolist()} is outside the workspace box "
                                  f"{lo.tolist()}..{hi.tolist()}")

    def _cmd_place(self, args: dict[str, Any]) -> dict[str, Any]:
        """place {x_m, y_m, height_mm}: teleport the tip above (x, y) at height_mm over the surface."""
        if self.safety.estop:
            raise ValidationError("e-stop engaged")
        x, y = _number(args, "x_m"), _number(args, "y_m")
        height_mm = _number(args, "height_mm", 0.0)
        pos = np.array([x, y, self._surface_z(x, y) + height_mm / 1000.0])
        self._check_in_workspace(pos)
        place = self._capability("place_tip")
        try:
            place(pos)
        except ValueError as exc:
            raise SimulationError(f"cannot place the tip at {pos.tolist()}: {exc}") from exc
        self._after_teleport()
        return {"tip_pos_m": self.arm.tip_pose()[0].tolist(), "time_ns": self.arm.time_ns()}

    def _cmd_seed(self, args: dict[str, Any]) -> dict[str, Any]:
        """seed {seed: int}: default seed of later resets and hand-held runs."""
        self.seed = _integer(args, "seed")
        return {"seed": self.seed}

    def _line_point(self, p: list[float]) -> np.ndarray:
        z = p[2] if len(p) == 3 else self._surface_z(p[0], p[1])
        return np.array([p[0], p[1], z])

    def _cmd_handheld(self, args: dict[str, Any]) -> dict[str, Any]:
        """handheld {start: [x, y(, z)], end: [...] | path: [[x, y(, z)], ...], seed?: int,
        params?: {...}} or {cancel: true}.

        ``path`` (two or more waypoints, all with or all without z) is a sweep through the
        waypoints instead of one line. Without z the hand follows the rest surface between the
        points; with z it follows the straight segments between them."""
        if args.get("cancel"):
            was = self.handheld is not None
            self._end_handheld("cancelled by request")
            return {"cancelled": was}
        if self.safety.estop:
            raise ValidationError("e-stop engaged")
        if self.safety.pstop is not None:
            raise ValidationError("protective stop latched: send clear first")
        raw = self._handheld_waypoints(args)
        follow = all(len(q) == 2 for q in raw)  # no z given: follow the surface
        if not follow and any(len(q) == 2 for q in raw):
            raise ValidationError("hand-held waypoints must all have z or all be [x, y]")
        points = np.array([self._line_point(q) for q in raw])
        for q in points:
            self._check_in_workspace(q)
        seed = _integer(args, "seed", self.seed)
        overrides = args.get("params", {})
        if not isinstance(overrides, dict):
            raise ValidationError("params must be a mapping of HandheldParams fields")
        params = from_dict(HandheldParams, {**dataclasses.asdict(self.cfg.handheld), **overrides})
        traj = make_path_trajectory(points, self.arm.tip_pose()[0], params, seed,
                                    surface_z=self._surface_fn() if follow else None)
        self._end_handheld("replaced by a new hand-held run")
        self.handheld = HandheldDriver(traj, params.tracking_gain_1_s)
        self.handheld_result = {}
        self._hh_seq = 0
        self.safety.set_owner(HANDHELD)
        log.info("hand-held run: %d waypoints from %s to %s, seed %d, %.1f s", len(points),
                 points[0].round(4).tolist(), points[-1].round(4).tolist(), seed, traj.duration_s)
        return {"duration_s": traj.duration_s, "seed": seed, "start_m": points[0].tolist(),
                "end_m": points[-1].tolist(), "waypoints": len(points),
                "scan_s": float(np.count_nonzero(traj.phase == "scan") / params.sample_rate_hz)}

    @staticmethod
    def _handheld_waypoints(args: dict[str, Any]) -> list[list[float]]:
        """The waypoints of a hand-held request: ``path`` or ``start`` and ``end``."""
        if "path" not in args:
            return [_point(args, "start"), _point(args, "end")]
        if "start" in args or "end" in args:
            raise ValidationError("give either path or start and end, not both")
        path = args["path"]
        if not isinstance(path, list | tuple) or len(path) < 2 or len(path) > MAX_HANDHELD_WAYPOINTS:
            raise ValidationError(f"argument 'path' must be a list of 2 to {MAX_HANDHELD_WAYPOINTS} points")
        return [_point({"path point": q}, "path point") for q in path]

    def _cmd_clear(self, args: dict[str, Any]) -> dict[str, Any]:
        """clear {}: the explicit reset of a latched protective stop and of the arm's latched faults
        (FRI: refused while the session is not commanding with a good connection); not the e-stop."""
        clear_arm = getattr(self.arm, "clear_faults", None)
        arm_cleared = clear_arm() if clear_arm is not None else []
        if arm_cleared:
            self.safety.set_arm_faults(self._arm_faults())
        return {"was_latched": self.safety.clear_protective_stop(), "estop": self.safety.estop,
                "arm_faults_cleared": arm_cleared}

    def _arm_faults(self) -> list[str]:
        """The backend's own faults (empty for a backend without any)."""
        fn = getattr(self.arm, "faults", None)
        return list(fn()) if fn is not None else []

    def _cmd_status(self, args: dict[str, Any]) -> dict[str, Any]:
        """status {}: a snapshot of mode, faults, counters and the hand-held run."""
        out = self.last_output
        pos = self.arm.tip_pose()[0]
        hh: dict[str, Any] = dict(self.handheld_result)
        if self.handheld is not None:
            hh = {"active": True, "phase": self.handheld.phase,
                  "elapsed_s": self.handheld.elapsed_s(self.arm.time_ns()),
                  "duration_s": self.handheld.traj.duration_s}
        return {
            "backend": self.cfg.backend, "time_ns": self.arm.time_ns(), "mode": out.mode,
            "faults": sorted(set(out.faults + self.last_resolution.faults)), "estop": self.safety.estop,
            "estop_reason": self.safety.estop_reason, "protective_stop": self.safety.pstop is not None,
            "servo_alive": self.safety.servo_alive, "tip_pos_m": pos.tolist(), "sample_id": self.sample_id,
            "accepted_twists": self.safety.accepted, "rejected_twists": dict(self.safety.rejected),
            "decode_errors": dict(self.decode_errors.counts),
            "missed_messages": dict(self.decode_errors.missed), "handheld": hh, "seed": self.seed,
            "steps": self.steps, "real_time_factor": self.achieved_rtf,
            "condition_number": self.last_resolution.condition,
            "arm_fault": getattr(self.arm, "fault_detail", lambda: "")(),
        }

    # ------------------------------------------------------------ hand-held

    def _end_handheld(self, reason: str) -> None:
        if self.handheld is None:
            return
        log.info("hand-held run ended: %s", reason)
        self.handheld_result = {"active": False, "phase": self.handheld.phase, "reason": reason,
                                "elapsed_s": self.handheld.elapsed_s(self.arm.time_ns())}
        self.handheld = None
        self.safety.set_owner(SERVO)

    def _drive_handheld(self, now_ns: int, tip_pos: np.ndarray) -> None:
        if self.handheld is None:
            return
        if self.safety.estop or self.safety.pstop is not None:
            self._end_handheld("aborted: " + ("e-stop" if self.safety.estop else "protective stop"))
            return
        vel = self.handheld.velocity(now_ns, tip_pos)
        if self.handheld.done:
            self._end_handheld("done")
            return
        tw = Twist(stamp_ns=now_ns, seq=self._hh_seq, linear_m_s=vel.tolist(), source=HANDHELD)
        self._hh_seq += 1
        reason = self.safety.offer_twist(tw, now_ns)
        if reason is not None:
            self._end_handheld(f"aborted: command rejected ({reason})")

    # ------------------------------------------------------------ outputs

    def _publish(self, now_ns: int, out: SafetyOutput, res: Resolution, state_now: bool = False) -> None:
        if self._state_rate.due(now_ns) or state_now:  # an arm fault goes out at once
            self._publish_state(now_ns, out, res)
        for stream in self._cameras:
            for img in stream.poll(now_ns):
                self.bus.publish(stream.key, img, QoS.IMAGE)
        for name, rate, intr, backend, device, live in self._camera_infos:
            if rate.due(now_ns):
                info = camera_info(name, intr, stamp_ns=now_ns, seq=self._next_seq(f"info/{name}"), backend=backend,
                                   device=device, clock=self.clock if live else None)
                self.bus.publish(self.keys.camera_info(name), info, QoS.DATA)
        if self.twin is not None and self._truth_rate.due(now_ns):
            self._publish_truth(now_ns)

    def _publish_state(self, now_ns: int, out: SafetyOutput, res: Resolution) -> None:
        pos, rot = self.arm.tip_pose()
        faults = list(dict.fromkeys(out.faults + res.faults))
        msg = RobotState(
            stamp_ns=now_ns, seq=self._next_seq("state"), q_rad=self.arm.q().tolist(),
            dq_rad_s=self.arm.dq().tolist(), tip_pos_m=pos.tolist(), tip_quat_wxyz=kin.quat_wxyz(rot).tolist(),
            tip_vel_m_s=self.arm.tip_velocity().tolist(), cmd_vel_m_s=out.vel_m_s.tolist(), mode=out.mode,
            faults=faults, estop=self.safety.estop, ext_force_n=float(self.arm.external_force_n()),
            last_cmd_seq=self.safety.last_accepted_seq, sample_id=self.sample_id,
            handheld_phase=self.handheld.phase if self.handheld is not None else "")
        self.bus.publish(self.keys.robot_state, msg, QoS.DATA)

    def _publish_truth(self, now_ns: int) -> None:
        t = self.twin.truth()
        msg = SimTruth(stamp_ns=now_ns, seq=self._next_seq("truth"), tip_px=list(map(float, t.tip_px)),
                       light_px=list(map(float, t.light_px)), tip_pos_m=list(map(float, t.tip_pos_m)),
                       light_pos_m=list(map(float, t.light_pos_m)), contact_height_mm=float(t.contact_height_mm),
                       contact_force_n=float(t.contact_force_n), in_contact=bool(t.in_contact),
                       sample_id=str(t.sample_id), surface_xy_m=self._surface_xy())
        self.bus.publish(self.keys.sim_truth, msg, QoS.DATA)

    def _surface_xy(self) -> list[float]:
        """Tip (x, y) in the frame of the sample under it (twin), else world (x, y)."""
        fn = getattr(self.twin, "surface_xy_m", None)
        if fn is not None:
            return [float(v) for v in fn()]
        pos = self.arm.tip_pose()[0]
        return [float(pos[0]), float(pos[1])]

    # ------------------------------------------------------------ the loop

    def _joint_command(self, out: SafetyOutput) -> np.ndarray:
        dt = self.arm.control_period_s
        if out.hard_stop:
            self.last_resolution = Resolution(np.zeros(7))
            return self.controller.stop(dt, hard=True)
        if not out.hold_orientation and not np.any(out.vel_m_s):
            self.last_resolution = Resolution(np.zeros(7))
            return self.controller.stop(dt)
        _, rot = self.arm.tip_pose()
        self.last_resolution = self.controller.resolve(out.vel_m_s, self.arm.q(), self.arm.tip_jacobian(), rot,
                                                       dt, hold_orientation=out.hold_orientation)
        return self.last_resolution.dq_rad_s

    def step_once(self) -> None:
        """One control cycle: inputs, queries, safety, control, publication, arm step."""
        self._process_estops()
        self._process_twists(self.arm.time_ns())
        self._process_queries()
        now = self.arm.time_ns()
        if self.cfg.safety.require_servo_liveliness:
            self.safety.set_servo_alive(self._servo_watch.alive())
        arm_faults = self._arm_faults()
        faults_changed = arm_faults != self.safety.arm_faults
        self.safety.set_arm_faults(arm_faults)
        tip = self.arm.tip_pose()[0]
        self._drive_handheld(now, tip)
        out = self.safety.command(now, tip, float(self.arm.external_force_n()))
        self.last_output = out
        self.arm.command_joint_velocity(self._joint_command(out))
        self._publish(now, out, self.last_resolution, state_now=faults_changed)
        self.arm.step()
        self.clock.observe(self.arm.time_ns(), host_ns())
        self.steps += 1

    def _update_rtf(self) -> None:
        wall, robot = time.monotonic(), self.arm.time_ns()
        if self._rtf_mark is None or robot < self._rtf_mark[1]:
            self._rtf_mark = (wall, robot)
            return
        dt_wall = wall - self._rtf_mark[0]
        if dt_wall >= self.cfg.status_rtf_window_s:
            self.achieved_rtf = (robot - self._rtf_mark[1]) / 1e9 / dt_wall
            self._rtf_mark = (wall, robot)

    def run_loop(self, stop: threading.Event | None = None) -> None:
        """Step until ``stop`` (or :meth:`stop`) is set, pacing robot time to the real-time factor."""
        stop = stop or self._stop
        rtf = self.cfg.real_time_factor
        pacer = WallRate(rtf / self.arm.control_period_s) if rtf > 0 else None
        while not (stop.is_set() or self._stop.is_set()):
            self.step_once()
            self._update_rtf()
            if pacer is not None:
                pacer.sleep()

    def start(self) -> None:
        """Run the loop in a background thread (tests, benchmark)."""
        self._stop.clear()
        self._thread = threading.Thread(target=self.run_loop, name="robot_io-loop", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the background loop and wait for it."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def close(self) -> None:
        """Stop the loop and release the arm (renderers, FRI connection)."""
        self.stop()
        for stream in self._cameras:
            if isinstance(stream, SourceStream):
                stream.close()
        closer = getattr(self.arm, "close", None)
        if closer is not None:
            closer()


def bootstrap(cfg: RobotIoConfig, *, bus: Bus, arm: Arm | None = None, twin: Any = None,
              keys: Keys | None = None) -> RobotIoService:
    """Wire robot_io: a given ``twin`` (sim features on), a given ``arm``, or the configured backend."""
    if twin is not None:
        the_arm, is_twin = twin, True
    elif arm is not None:
        the_arm, is_twin = arm, False
    else:
        the_arm, is_twin = make_backend(cfg)
    return RobotIoService(cfg, bus, the_arm, is_twin=is_twin, keys=keys or Keys())


def run(cfg: RobotIoConfig, bus_cfg: BusConfig) -> int:
    """Run the service until SIGINT/SIGTERM; returns the exit code."""
    limit_threads(cfg.threads)
    if cfg.backend == "cameras":
        from .cameras.node import run_cameras

        return run_cameras(cfg, bus_cfg)
    stop = stop_event_on_signals()
    with open_bus(bus_cfg) as bus:
        svc = bootstrap(cfg, bus=bus, keys=Keys(bus_cfg.key_prefix))
        try:
            svc.run_loop(stop)
        finally:
            svc.close()
    log.info("robot_io stopped")
    return 0
