"""The robot_io service on a FakeBus: publication rates, images, truth, queries, backends."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.bus import FakeBus
from common.codec import decode
from common.config import load_config, to_dict
from common.errors import ConfigError
from common.schemas import Image, Reply, Request, SimTruth
from services.robot_io.backends import BackendUnavailableError, KinematicArm
from services.robot_io.config import CameraConfig, RobotIoConfig
from services.robot_io.service import CameraStream, bootstrap, encode_frame

from .conftest import make_rig
from .fakes import FakeAsyncCamera

DEPLOY = Path(__file__).resolve().parents[3] / "deploy" / "robot_io.yaml"


def stamps(inbox, cls):
    return [decode(r.payload, cls) for r in inbox.drain()]


def test_state_images_and_truth_rates_on_robot_time():
    rig = make_rig()
    scene = rig.peer.subscribe(rig.keys.camera_scene, 1000)
    wrist = rig.peer.subscribe(rig.keys.camera_wrist, 1000)
    truth = rig.peer.subscribe(rig.keys.sim_truth, 1000)
    rig.step(int(2.0 / rig.twin.control_period_s))
    span_s = 2.0
    state_hz = len(rig.log) / span_s
    assert state_hz >= 100 and state_hz == pytest.approx(rig.svc.cfg.state_hz, rel=0.01)
    scenes, wrists, truths = stamps(scene, Image), stamps(wrist, Image), stamps(truth, SimTruth)
    for msgs in (scenes, wrists, truths):
        assert len(msgs) / span_s == pytest.approx(30.0, rel=0.02)
        gaps = np.diff([m.stamp_ns for m in msgs]) / 1e6
        assert gaps.min() >= 32.0 and gaps.max() <= 34.0
        assert [m.seq for m in msgs] == list(range(len(msgs)))
    assert scenes[0].encoding == "rgb8" and scenes[0].to_array().shape == (48, 64, 3)
    assert wrists[0].encoding == "mono8" and wrists[0].to_array().shape == (24, 32)
    # each frame was rendered at the robot time it is stamped with
    assert [m.stamp_ns for m in scenes] == rig.twin.cameras["scene"].grabs
    assert truths[-1].sample_id == "liver_phantom" and len(truths[-1].tip_px) == 2
    assert [s.seq for s in rig.log] == list(range(len(rig.log)))


def test_jpeg_frames_decode_to_the_rendered_image():
    frame = np.zeros((48, 64, 3), np.uint8)
    frame[10:20, 10:30] = (200, 40, 40)
    img = encode_frame(frame, CameraConfig(encoding="jpeg", jpeg_quality=95), stamp_ns=5, seq=0, name="scene")
    assert img.encoding == "jpeg" and (img.width, img.height) == (64, 48)
    out = img.to_array()
    assert out.shape == frame.shape and np.abs(out.astype(int) - frame).mean() < 3.0
    grey = encode_frame(frame, CameraConfig(mono=True), stamp_ns=5, seq=0, name="wrist")
    assert grey.encoding == "mono8" and grey.to_array().shape == (48, 64)


def test_declares_its_liveliness_token_and_withdraws_it_on_close():
    rig = make_rig()
    assert rig.keys.alive("robot_io") in rig.bus.hub.tokens
    rig.bus.close()
    assert rig.keys.alive("robot_io") not in rig.bus.hub.tokens


@pytest.fixture
def running():
    rig = make_rig()
    rig.svc.start()
    yield rig
    rig.svc.stop()


def ask(rig, command: str, **args) -> Reply:
    return rig.peer.query(rig.keys.robot_cmd(command), Request(command, args), timeout_s=5.0)


def test_queries_answer_every_command(running):
    rig = running
    status = ask(rig, "status")
    assert status.ok and status.data["mode"] == "idle" and status.data["backend"] == "kinematic"
    assert ask(rig, "seed", seed=42).data == {"seed": 42}
    reset = ask(rig, "reset")
    assert reset.ok and reset.data["seed"] == 42 and rig.twin.resets[-1] == 42
    assert ask(rig, "sample", id="steak").data["sample_id"] == "steak"
    place = ask(rig, "place", x_m=0.6, y_m=0.05, height_mm=3.0)
    assert place.ok
    np.testing.assert_allclose(place.data["tip_pos_m"], [0.6, 0.05, 0.103], atol=1e-6)
    hh = ask(rig, "handheld", start=[0.6, 0.05], end=[0.6, 0.08], seed=2)
    assert hh.ok and hh.data["duration_s"] > hh.data["scan_s"] > 3.0
    assert ask(rig, "status").data["handheld"]["active"] is True
    assert ask(rig, "handheld", cancel=True).data == {"cancelled": True}
    assert ask(rig, "clear").data == {"was_latched": False, "estop": False, "arm_faults_cleared": []}


@pytest.mark.parametrize("command, args, message", [
    ("place", {"x_m": 0.6}, "missing argument 'y_m'"),
    ("place", {"x_m": "a", "y_m": 0.0}, "'x_m' must be a finite number"),
    ("place", {"x_m": 2.0, "y_m": 0.0, "height_mm": 0.0}, "outside the workspace box"),
    ("sample", {"id": "kidney"}, "unknown sample 'kidney'"),
    ("seed", {"seed": 1.5}, "'seed' must be an integer"),
    ("reset", {"seed": "x"}, "'seed' must be an integer"),
    ("handheld", {"start": [0.6, 0.0], "end": [0.6, 0.0]}, "too short"),
    ("handheld", {"start": [0.6], "end": [0.6, 0.0]}, "must be [x, y] or [x, y, z]"),
    ("handheld", {"start": [0.6, 0.0], "end": [0.6, 0.03], "params": {"bogus": 1}}, "unknown field"),
    ("handheld", {"path": [[0.6, 0.0]]}, "list of 2 to 200 points"),
    ("handheld", {"path": [[0.6, 0.0], [0.6, 0.03, 0.1]]}, "all have z or all be [x, y]"),
    ("handheld", {"path": [[0.6, 0.0], [0.6, 0.0005], [0.6, 0.03]]}, "segment shorter than 1 mm"),
    ("handheld", {"path": [[0.6, 0.0], [0.6, 0.03]], "start": [0.6, 0.0]}, "either path or start and end"),
    ("handheld", {"path": [[0.6, 0.0], [2.0, 0.03]]}, "outside the workspace box"),
])
def test_bad_requests_get_a_clear_error(running, command, args, message):
    reply = ask(running, command, **args)
    assert not reply.ok and message in reply.error and reply.error.startswith(command)


def test_undecodable_query_payload_gets_an_error_reply(running):
    rig = running
    inbox = rig.svc._queries["status"]
    from common.bus import IncomingQuery

    answers: list[bytes] = []
    inbox.put(IncomingQuery(rig.keys.robot_cmd("status"), b"\xc1junk", answers.append))
    from tests.conftest import wait_for

    wait_for(lambda: answers, 5.0, what="reply to a junk query")
    reply = decode(answers[0], Reply)
    assert not reply.ok and "bad request" in reply.error
    assert rig.svc.decode_errors.counts[rig.keys.robot_cmd("status")] == 1


def test_place_refused_under_estop(running):
    rig = running
    rig.svc.safety.engage_estop("test")
    reply = ask(rig, "place", x_m=0.6, y_m=0.0, height_mm=1.0)
    assert not reply.ok and "e-stop" in reply.error


def test_backends_from_config():
    cfg = RobotIoConfig(backend="kinematic")
    svc = bootstrap(cfg, bus=FakeBus())
    assert isinstance(svc.arm, KinematicArm) and svc.twin is None
    svc.step_once()
    with pytest.raises(BackendUnavailableError, match="pyfri"):
        bootstrap(RobotIoConfig(backend="iiwa"), bus=FakeBus())
    with pytest.raises(ConfigError, match="unknown backend"):
        bootstrap(RobotIoConfig(backend="bogus"), bus=FakeBus())


def test_kinematic_backend_refuses_twin_only_commands():
    svc = bootstrap(RobotIoConfig(backend="kinematic"), bus=FakeBus())
    reply = svc._answer("sample", _Query({"id": "steak"}))
    assert not reply.ok and "not supported by the kinematic backend" in reply.error


class _Query:
    key = "drs/robot/cmd/x"

    def __init__(self, args):
        self._args = args

    def request(self) -> Request:
        return Request("x", self._args)


def test_deploy_yaml_mirrors_the_defaults():
    assert DEPLOY.exists()
    assert to_dict(load_config(RobotIoConfig, DEPLOY)) == to_dict(RobotIoConfig())


def test_background_renders_are_published_with_their_exposure_stamp():
    rig = make_rig()
    cam = FakeAsyncCamera("scene", 16, 12, 3, rig.twin)
    stream = CameraStream("scene", cam, CameraConfig(), rig.keys.camera_scene)
    rig.svc._cameras = [stream]
    scene = rig.peer.subscribe(rig.keys.camera_scene, 100)
    rig.step(1)  # t = 0: render submitted, not finished
    assert scene.drain() == [] and len(cam.in_flight) == 1
    rig.step(3)
    cam.finish_all()  # the render finishes while the arm keeps stepping
    rig.step(1)
    first = stamps(scene, Image)
    assert [m.stamp_ns for m in first] == [0]  # stamped with the exposure time, published later
    rig.step(int(0.1 / rig.twin.control_period_s))  # never finished: each is forced when the next is due
    late = stamps(scene, Image)
    assert [m.stamp_ns for m in late] == cam.grabs[1:len(late) + 1]
    assert [m.seq for m in late] == list(range(1, len(late) + 1))
