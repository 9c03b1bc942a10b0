"""Property-based fuzzing of every key each service subscribes to, in-process: the service's
real ``bootstrap(...)`` on a FakeBus, driven synchronously (``step_once``/``spin_once``/
``poll_once``/``handle_frame``), so thousands of hostile payloads run in seconds.

For every payload (random bytes, truncated msgpack, wrong field types, NaN/Inf/huge values,
bad envelopes, JSON text; see ``strategies.py``) and for stamps going backwards:

- the service does not raise;
- the payload is accounted for: accepted, rejected with a reason, or counted as malformed;
- what the service publishes stays sane (finite, within its limits, decodable);
- afterwards the service still does its job with a valid input (it did not wedge).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

from common import codec
from common.bus import FakeBus, FakeHub, Received
from common.keys import Keys
from common.mcap_log import McapLog, read_messages
from common.schemas import (
    EStop,
    Features,
    Height,
    Image,
    Reply,
    Request,
    RobotState,
    ServoStatus,
    SimTruth,
    Spectrum,
    Stage,
    Target,
    Twist,
)
from drs_scan import faults
from services.robot_io.config import RobotIoConfig
from services.robot_io.service import bootstrap as robot_bootstrap
from services.servo.config import ServoConfig
from services.servo.service import bootstrap as servo_bootstrap
from services.servo.service import configured_camera_estimator
from services.spectro.config import SpectroConfig
from services.spectro.recording import read_recording
from services.spectro.service import bootstrap as spectro_bootstrap

from .strategies import payloads, stamp_sequences

pytestmark = pytest.mark.faults
KEYS = Keys()
EX = faults.example_messages()
MANY = settings(max_examples=100)
FEW = settings(max_examples=40)
# one long-lived service shared by all examples (as a running service is): no shrinking, whose
# replays would run on a service the earlier examples already changed
SHARED = settings(max_examples=100, phases=[Phase.explicit, Phase.generate])


def junk_lists(example, *, text: bool = False, max_size: int = 6):
    return st.lists(payloads(example, text=text), min_size=1, max_size=max_size)


def decodes(payload: bytes, cls: type, text: bool = False) -> bool:
    if cls is Request and not payload:
        return True  # a query without a body is Request('') by design (IncomingQuery.request)
    try:
        (codec.decode_text_or_msgpack if text else codec.decode)(payload, cls)
    except codec.DecodeError:
        return False
    return True


# ============================================================================ robot_io


class Robot:
    """robot_io on the kinematic backend (no cameras), servo liveliness not required."""

    def __init__(self) -> None:
        cfg = RobotIoConfig(backend="kinematic")
        cfg.safety.require_servo_liveliness = False
        hub = FakeHub()
        self.bus, self.peer = FakeBus(hub), FakeBus(hub)
        self.svc = robot_bootstrap(cfg, bus=self.bus)
        self.cap = cfg.safety.speed_cap_m_s
        self.states = self.peer.subscribe(KEYS.robot_state, capacity=100_000)
        self.svc.step_once()

    def accounted(self) -> int:
        s = self.svc.safety
        return s.accepted + sum(s.rejected.values()) + self.svc.decode_errors.total

    def step(self, n: int = 1) -> list[RobotState]:
        for _ in range(n):
            self.svc.step_once()
        out = [codec.decode(rx.payload, RobotState) for rx in self.states.drain()]
        for st_ in out:
            cmd = np.asarray(st_.cmd_vel_m_s)
            assert np.all(np.isfinite(cmd)) and np.linalg.norm(cmd) <= self.cap * (1 + 1e-9), st_
            assert np.all(np.isfinite(st_.q_rad)) and np.all(np.isfinite(st_.tip_vel_m_s)), st_
            if st_.estop:
                assert st_.mode == "estop" and not np.any(cmd)
        return out

    def healthy(self) -> None:
        """Release whatever the junk latched, then a fresh command sequence moves the tip."""
        self.peer.publish(KEYS.estop, EStop(engage=False, source="test"))
        reply = self.ask("clear", codec.encode(Request("clear")))
        assert reply.ok
        self.step(60)  # silent for more than the watchdog: what follows is a new command sequence
        states: list[RobotState] = []
        for i in range(12):
            self.peer.publish(KEYS.twist, Twist(self.svc.arm.time_ns(), i, [0.0, 0.0, 0.004]))
            states += self.step()
        assert states[-1].mode == "servo" and states[-1].cmd_vel_m_s[2] == pytest.approx(0.004)

    def ask(self, command: str, payload: bytes) -> Reply:
        query = faults.post_raw(self.peer, KEYS.robot_cmd(command), payload)
        self.step()
        answer = faults.answer_of(query)
        assert answer is not None, f"{command}: no reply to {payload!r}"
        return codec.decode(answer, Reply)


@MANY
@given(junk=junk_lists(EX[Twist]))
def test_robot_io_twist_key_counts_every_payload_and_never_commands_beyond_the_cap(junk):
    robot = Robot()
    for payload in junk:
        before = robot.accounted()
        robot.peer.publish(KEYS.twist, payload)
        robot.step(2)
        assert robot.accounted() == before + 1, f"payload not accepted, rejected or counted: {payload!r}"
    robot.healthy()


@MANY
@given(junk=junk_lists(EX[EStop], text=True))
def test_robot_io_estop_key_survives_junk_and_stays_latched_until_released(junk):
    robot = Robot()
    for payload in junk:
        errors = robot.svc.decode_errors.total
        robot.peer.publish(KEYS.estop, payload)
        robot.step()
        valid = decodes(payload, EStop, text=True)
        assert robot.svc.decode_errors.total == errors + (not valid)
        if valid:
            assert robot.svc.safety.estop == codec.decode_text_or_msgpack(payload, EStop).engage
    robot.healthy()


@MANY
@given(command=st.sampled_from(faults.ROBOT_COMMANDS), junk=junk_lists(EX[Request], text=True, max_size=3))
def test_robot_io_queryables_answer_every_malformed_request(command, junk):
    robot = Robot()
    for payload in junk:
        reply = robot.ask(command, payload)
        if not decodes(payload, Request, text=True):
            assert not reply.ok and reply.error.startswith(command)
    robot.healthy()


@FEW
@given(stamps=stamp_sequences())
def test_robot_io_twist_stamps_going_backwards_never_move_the_arm_on_a_stale_command(stamps):
    robot = Robot()
    for i, stamp in enumerate(stamps):
        before = robot.svc.safety.accepted
        robot.peer.publish(KEYS.twist, Twist(stamp, i, [0.003, 0.0, 0.0]))
        robot.step()
        now = robot.svc.arm.time_ns()
        if robot.svc.safety.accepted > before:  # accepted only when fresh (within 500 ms, not ahead)
            assert -5_000_000 <= now - stamp <= 500_000_000 + 5_000_000
    robot.healthy()


# ============================================================================ servo


class Servo:
    """servo on a FakeBus with the analytic Jacobian; a fake robot_io feeds it robot state."""

    def __init__(self) -> None:
        cfg = ServoConfig()
        hub = FakeHub()
        self.bus, self.peer = FakeBus(hub), FakeBus(hub)
        self.cfg = cfg
        self.svc = servo_bootstrap(cfg, bus=self.bus, estimator=configured_camera_estimator(cfg.jacobian))
        self.peer.declare_token(KEYS.alive("robot_io"))
        self.twists = self.peer.subscribe(KEYS.twist, capacity=100_000)
        self.status = self.peer.subscribe(KEYS.servo_status, capacity=100_000)
        self.t_ns = 1_000_000_000
        self.robot_state()

    def robot_state(self) -> None:
        self.peer.publish(KEYS.robot_state, replace(EX[RobotState], stamp_ns=self.t_ns))

    def spin(self) -> None:
        self.svc.spin_once()
        for rx in self.twists.drain():
            tw = codec.decode(rx.payload, Twist)
            v = np.asarray(tw.linear_m_s)
            assert v.shape == (3,) and np.all(np.isfinite(v)), tw
            assert np.linalg.norm(v) <= self.cfg.ibvs.max_speed_m_s + 1e-9, tw
        for rx in self.status.drain():
            assert codec.decode(rx.payload, ServoStatus).stage in Stage.ALL

    def accounted(self) -> int:
        return self.svc.decoder.total

    def healthy(self) -> None:
        """Back to a sane robot clock, then a valid target is accepted (or refused as busy)."""
        self.t_ns += 10_000_000_000
        self.robot_state()
        self.spin()
        self.peer.publish(KEYS.target, Target([300.0, 240.0], [360.0, 240.0], 5.0, "after-junk"))
        self.spin()
        stage = self.svc.controller.stage
        assert stage in Stage.ALL
        query = faults.post_raw(self.peer, KEYS.servo_cmd("status"), codec.encode(Request("status")))
        self.spin()
        answer = faults.answer_of(query)
        assert answer is not None and codec.decode(answer, Reply).ok


SERVO_INPUTS = [("features", EX[Features], False), ("height", EX[Height], False),
                ("robot_state", EX[RobotState], False), ("target", EX[Target], True), ("estop", EX[EStop], False)]


@MANY
@given(which=st.sampled_from(SERVO_INPUTS), data=st.data())
def test_servo_inputs_survive_junk_and_commands_stay_finite_and_bounded(which, data):
    attr, example, text = which
    servo = Servo()
    servo.peer.publish(KEYS.target, Target([300.0, 240.0], [360.0, 240.0], 5.0, "fuzz"))
    servo.spin()
    for payload in data.draw(junk_lists(example, text=text)):
        before = servo.accounted()
        servo.peer.publish(getattr(KEYS, attr), payload)
        servo.spin()
        if not decodes(payload, type(example), text=text):
            assert servo.accounted() == before + 1, f"malformed {attr} payload not counted: {payload!r}"
        servo.t_ns += 5_000_000
        servo.robot_state()
        servo.spin()
    servo.healthy()


@MANY
@given(junk=junk_lists(EX[Request], max_size=3))
def test_servo_status_queryable_answers_every_malformed_request(junk):
    servo = Servo()
    for payload in junk:
        query = faults.post_raw(servo.peer, KEYS.servo_cmd("status"), payload)
        servo.spin()
        answer = faults.answer_of(query)
        assert answer is not None, f"no reply to {payload!r}"
        codec.decode(answer, Reply)
    servo.healthy()


@FEW
@given(stamps=stamp_sequences(), kind=st.sampled_from(["robot_state", "features", "height"]))
def test_servo_stamps_going_backwards(stamps, kind):
    """Robot state jumping back by more than ``clock_jump_s`` ends the line (a robot_io reset);
    perception stamps more than that ahead of the robot state are ignored and counted; the
    robot clock servo keeps never goes back otherwise."""
    servo = Servo()
    servo.peer.publish(KEYS.target, Target([300.0, 240.0], [360.0, 240.0], 5.0, "fuzz"))
    servo.spin()
    assert servo.svc.controller.stage == Stage.APPROACH
    jump_ns = int(servo.cfg.safety.clock_jump_s * 1e9)
    prev, jumped, clock = servo.t_ns, False, servo.svc.controller.now_ns()
    for i, stamp in enumerate(stamps):
        base = {"robot_state": EX[RobotState], "features": EX[Features], "height": EX[Height]}[kind]
        msg = replace(base, stamp_ns=stamp, seq=i)
        servo.peer.publish(getattr(KEYS, kind), msg)
        servo.spin()
        jumped |= kind == "robot_state" and stamp < prev - jump_ns
        prev = stamp
        now = servo.svc.controller.now_ns()
        assert jumped or now >= clock, "the robot clock went back without a restart"
        clock = now
    if jumped:
        assert servo.svc.controller.stage == Stage.ABORTED
    if kind != "robot_state":
        ahead = sum(s > servo.t_ns + jump_ns for s in stamps)
        assert servo.svc.controller.implausible == ahead
    servo.healthy()


# ============================================================================ spectro


@pytest.fixture(scope="module")
def spectro(tmp_path_factory):
    """One long-lived calibrated spectro service with a recording: the fuzz examples all hit it
    (as a running service would be hit), and the recording must still open at the end."""
    tmp = tmp_path_factory.mktemp("spectro_fuzz")
    cfg = SpectroConfig()
    cfg.calibration.dir = str(tmp / "cal")
    cfg.calibration.averages = 2
    cfg.recording.path = str(tmp / "fuzz.mcap")
    hub = FakeHub()
    bus, peer = FakeBus(hub), FakeBus(hub)
    svc = spectro_bootstrap(cfg, bus=bus)
    svc.start()
    svc.calibrate("dark", 2)
    svc.calibrate("white", 2)
    spectra = peer.subscribe(KEYS.spectrum, capacity=100_000)
    clock = {"t": 1_000_000_000}
    yield svc, peer, spectra, clock, Path(cfg.recording.path)
    svc.close()


def _spectro_tick(svc, peer, spectra, clock) -> list[Spectrum]:
    clock["t"] += 60_000_000
    st_, tr = replace(EX[RobotState], stamp_ns=clock["t"]), replace(EX[SimTruth], stamp_ns=clock["t"])
    peer.publish(KEYS.sim_truth, tr)
    peer.publish(KEYS.robot_state, st_)
    svc.poll_once(0.0)
    out = [codec.decode(rx.payload, Spectrum) for rx in spectra.drain()]
    for s in out:
        assert np.all(np.isfinite(s.mu_drs)) and np.isfinite(s.intensity)
    return out


SPECTRO_INPUTS = [("robot_state", EX[RobotState]), ("servo_status", EX[ServoStatus]), ("sim_truth", EX[SimTruth])]


@SHARED
@given(which=st.sampled_from(SPECTRO_INPUTS), data=st.data())
def test_spectro_inputs_survive_junk_and_spectra_stay_finite(spectro, which, data):
    svc, peer, spectra, clock = spectro[:4]
    attr, example = which
    for payload in data.draw(junk_lists(example)):
        before = svc.decoder.total
        peer.publish(getattr(KEYS, attr), payload)
        svc.poll_once(0.0)
        if not decodes(payload, type(example)):
            assert svc.decoder.total == before + 1
        _spectro_tick(svc, peer, spectra, clock)
    clock["t"] += 5_000_000_000  # past any bogus stamp a junk message moved the clock to
    got = [s for _ in range(3) for s in _spectro_tick(svc, peer, spectra, clock)]
    assert got, "spectro stopped publishing after junk input"


@SHARED
@given(command=st.sampled_from(["calibrate", "integration", "status"]),
       junk=junk_lists(EX[Request], text=True, max_size=3))
def test_spectro_queryables_answer_every_malformed_request(spectro, command, junk):
    svc, peer, spectra, clock = spectro[:4]
    for payload in junk:
        query = faults.post_raw(peer, KEYS.spectro_cmd(command), payload)
        svc.poll_once(0.0)
        answer = faults.answer_of(query)
        assert answer is not None, f"{command}: no reply to {payload!r}"
        reply = codec.decode(answer, Reply)
        if not decodes(payload, Request, text=True):
            assert not reply.ok and reply.error
    if not svc.calibrated:  # junk may legitimately change the integration time (drops references)
        svc._cmd_integration({"integration_time_us": svc.cfg.integration_time_us})
        svc.calibrate("dark", 2)
        svc.calibrate("white", 2)


# Found by the property above: a finite but huge surface_xy_m (1e308) once killed spectro (NaN
# reflectance -> ValueError in the Poisson draw). _on_truth now rejects (counts) such points.
def test_spectro_survives_a_far_surface_point_in_sim_truth(tmp_path):
    cfg = SpectroConfig()
    cfg.calibration.dir = str(tmp_path / "cal")
    cfg.calibration.averages = 2
    cfg.recording.enabled = False
    hub = FakeHub()
    bus, peer = FakeBus(hub), FakeBus(hub)
    svc = spectro_bootstrap(cfg, bus=bus)
    svc.start()
    svc.calibrate("dark", 2)
    svc.calibrate("white", 2)
    t_ns = 2_000_000_000
    peer.publish(KEYS.sim_truth, replace(EX[SimTruth], stamp_ns=t_ns, surface_xy_m=[1e308, 0.0]))
    peer.publish(KEYS.robot_state, replace(EX[RobotState], stamp_ns=t_ns))
    svc.poll_once(0.0)
    svc.acquire(t_ns + 1)
    assert svc.counters.invalid_inputs >= 1  # the far point was refused and counted, not fatal
    svc.close()


def test_spectro_recording_opens_after_the_fuzzing(spectro):
    svc, peer, spectra, clock, path = spectro
    published = [s.seq for _ in range(4) for s in _spectro_tick(svc, peer, spectra, clock)]
    rec = read_recording(path)
    in_file = {s.seq for s in rec.spectra}
    assert published and set(published) <= in_file


# ============================================================================ perception


@pytest.fixture(scope="module")
def perception(untrained_models):
    """The real perception service (torch pipeline, untrained weights) on a FakeBus, driven
    synchronously: frames through ``handle_frame``, inference through ``infer_once``."""
    from services.perception.config import PerceptionConfig
    from services.perception.service import bootstrap

    bus = FakeBus()
    svc = bootstrap(PerceptionConfig(models_dir=str(untrained_models)), bus=bus)
    return svc, bus


def _perception_outputs(bus: FakeBus, start: int) -> list:
    out = []
    for key, data in bus.published[start:]:
        if key == KEYS.features:
            f = codec.decode(data, Features)
            assert len(f.tip_px) == 2 and len(f.light_px) == 2
            out.append(f)
        elif key == KEYS.height:
            out.append(codec.decode(data, Height))
    return out


def good_frame(camera: str, stamp_ns: int) -> bytes:
    shape = (480, 640, 3) if camera == "scene" else (120, 160)
    pixels = np.random.default_rng(stamp_ns % 2**32).integers(0, 256, shape, dtype=np.uint8)
    return codec.encode(Image.from_array(pixels, stamp_ns=stamp_ns, seq=0, camera=camera))


@SHARED
@given(camera=st.sampled_from(["scene", "wrist"]), data=st.data())
def test_perception_camera_keys_survive_junk(perception, camera, data):
    svc, bus = perception
    key = KEYS.camera_scene if camera == "scene" else KEYS.camera_wrist
    for payload in data.draw(junk_lists(EX[Image])):
        before = svc.decoder.total + svc.counts[f"{camera}_frames"]
        svc.handle_frame(camera, Received(key, payload))
        svc.infer_once()
        assert svc.decoder.total + svc.counts[f"{camera}_frames"] == before + 1, "frame neither used nor counted"
    assert svc.counts["inference_errors"] == 0


@settings(max_examples=10, phases=[Phase.explicit, Phase.generate])
@given(stamps=stamp_sequences(max_size=6), camera=st.sampled_from(["scene", "wrist"]))
def test_perception_outputs_never_go_back_in_time_within_one_clock(perception, stamps, camera):
    svc, bus = perception
    key = KEYS.camera_scene if camera == "scene" else KEYS.camera_wrist
    start = len(bus.published)
    for stamp in stamps:
        svc.handle_frame(camera, Received(key, good_frame(camera, abs(stamp))))
        svc.infer_once()
    outs = [o for o in _perception_outputs(bus, start) if isinstance(o, Features if camera == "scene" else Height)]
    for a, b in zip(outs, outs[1:], strict=False):
        # a newer output is later, unless the clock restarted (a jump back by more than 1 s)
        assert b.stamp_ns > a.stamp_ns or a.stamp_ns - b.stamp_ns > 1_000_000_000
    assert svc.counts["inference_errors"] == 0


# ============================================================================ recorder


def test_recorder_survives_junk_on_every_key_and_its_file_opens(tmp_path):
    from drs_scan.recorder import RecorderConfig
    from drs_scan.recorder import bootstrap as recorder_bootstrap

    rng = np.random.default_rng(7)
    hub = FakeHub()
    bus, peer = FakeBus(hub), FakeBus(hub)
    out = McapLog(tmp_path / "fuzz.mcap")
    rec = recorder_bootstrap(RecorderConfig(image_hz=0.0), bus=bus, out=out)
    sent = 0
    for sub in faults.SUBSCRIPTIONS["recorder"]:
        example = EX[sub.msg_type]
        for payload in faults.junk_payloads(example, rng, 300, text_ok=sub.text_ok):
            peer.publish(sub.resolve(KEYS), payload)
            sent += 1
        peer.publish(sub.resolve(KEYS), example)
        rec.poll()
    assert rec.decoder.total > 0.5 * sent
    out.close()
    topics = {m.topic for m in read_messages(tmp_path / "fuzz.mcap")}
    assert {KEYS.robot_state, KEYS.target, KEYS.spectrum, KEYS.camera_scene} <= topics
