"""robot_io's camera sources through the libraries' own code paths: ``uvc`` reads a video file
written from twin frames with cv2.VideoWriter through cv2.VideoCapture; ``realsense`` plays a
recording that pyrealsense2 itself made of a software D405 through the same pipeline code that
opens a device; ``replay`` reads an MCAP recording. Then robot_io (kinematic arm, no twin)
publishes those frames on the robot clock with their CameraInfo, and a camera-only robot_io
stamps a file's frames on the RobotState clock of another."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from common.bus import FakeBus, FakeHub
from common.codec import decode
from common.keys import Keys
from common.schemas import CameraInfo, Image, RobotState
from services.robot_io.cameras import (
    BackendUnavailableError,
    CameraConfig,
    RealsenseConfig,
    ReplayConfig,
    UvcConfig,
    make_source,
    twin_intrinsics,
)
from services.robot_io.cameras.config import IntrinsicsConfig
from services.robot_io.cameras.node import CameraNode
from services.robot_io.config import RobotIoConfig
from services.robot_io.service import bootstrap
from tests.camera_media import D405_SERIAL, record_d405, write_recording, write_video

pytestmark = pytest.mark.integration
pytest.importorskip("pyrealsense2")


def read_all(src, limit: int = 100) -> list[np.ndarray]:
    out = []
    for _ in range(limit):
        frame = src.read()
        if frame is None:
            break
        out.append(frame.image)
    return out


@pytest.fixture(scope="module")
def twin_media(tmp_path_factory):
    """Three scene (rgb) and wrist (grey) frames of the twin, its scene intrinsics, and the media."""
    from services.robot_io.sim import MujocoTwin, TwinConfig

    d = tmp_path_factory.mktemp("media")
    with MujocoTwin(TwinConfig()) as twin:
        sample = twin.sample_ids[0]
        cx, cy = twin.samples[sample].centre_xy_m
        scenes, wrists = [], []
        for dx, h_mm in ((-0.01, 1.0), (0.0, 0.0), (0.01, 2.0)):
            twin.place_tip(np.array([cx + dx, cy, twin.surface_z_m(cx + dx, cy) + h_mm / 1000.0]))
            scenes.append(twin.cameras["scene"].grab())
            wrists.append(twin.cameras["wrist"].grab())
        scene_intr = twin_intrinsics("scene", twin, twin.cameras["scene"])
        wrist_intr = twin_intrinsics("wrist", twin, twin.cameras["wrist"])
    return {
        "scenes": scenes, "wrists": wrists, "scene_intr": scene_intr, "wrist_intr": wrist_intr,
        "mkv": write_video(d / "scene.mkv", scenes), "wrist_mkv": write_video(d / "wrist.mkv", wrists),
        "color_db3": record_d405(d / "scene.db3", scenes, scene_intr),
        "ir_db3": record_d405(d / "wrist.db3", wrists, wrist_intr, stream="infrared"),
        # the wrist frames on the colour stream (grey in all three channels: robot_io's mono8 is exact)
        "wrist_db3": record_d405(d / "wrist_rgb.db3", [np.dstack([w] * 3) for w in wrists], wrist_intr),
        "mcap": write_recording(d / "scene.mcap", scenes, "scene", stamps_ns=[0, 33_333_333, 66_666_667]),
    }


def uvc_cfg(path: Path, **kw) -> CameraConfig:
    return CameraConfig(source="uvc", uvc=UvcConfig(device=str(path), **kw))


def rs_cfg(path: Path, **kw) -> CameraConfig:
    return CameraConfig(source="realsense", realsense=RealsenseConfig(bag_file=str(path), **kw))


def test_uvc_reads_a_lossless_video_of_twin_frames_back_exactly(twin_media):
    src = make_source("scene", uvc_cfg(twin_media["mkv"]))
    try:
        frames = read_all(src)
        assert not src.live and (src.width, src.height) == (640, 480)
        assert src.describe()["version"].startswith("opencv")
    finally:
        src.close()
    assert len(frames) == 3
    for got, want in zip(frames, twin_media["scenes"], strict=True):
        assert got.dtype == np.uint8 and np.array_equal(got, want)


def test_realsense_pipeline_plays_the_sdks_own_recording_of_a_d405(twin_media):
    intr = twin_media["scene_intr"]
    src = make_source("scene", rs_cfg(twin_media["color_db3"], serial=D405_SERIAL))
    frames = []
    try:
        for _ in range(10):  # each frame checked against its frame number (playback may skip one)
            frame = src.read()
            if frame is None:
                break
            frames.append((src.frame_number, frame.image))
        got = src.intrinsics()
        desc = src.describe()
        exposure = src.option("exposure")
    finally:
        src.close()
    assert frames and all(np.array_equal(img, twin_media["scenes"][n]) for n, img in frames)
    assert (got.width, got.height) == (640, 480) and got.distortion_model == "brown_conrady"
    assert got.fx_px == pytest.approx(intr.fx_px, rel=1e-6) and got.cy_px == pytest.approx(intr.cy_px, abs=1e-4)
    assert "D405" in desc["device"] and D405_SERIAL in desc["device"] and "pyrealsense2" in desc["version"]
    assert exposure == pytest.approx(8500.0)


def test_realsense_infrared_stream_gives_the_grey_wrist_frames(twin_media):
    """The y8 infrared stream of the recording (librealsense's playback of it was seen to skip
    a frame now and then on this machine, so each frame is checked against its frame number)."""
    src = make_source("wrist", rs_cfg(twin_media["ir_db3"], stream="infrared", width_px=160, height_px=120))
    got = []
    try:
        for _ in range(10):
            frame = src.read()
            if frame is None:
                break
            got.append((src.frame_number, frame.image))
    finally:
        src.close()
    assert got and all(img.ndim == 2 for _, img in got)
    assert all(np.array_equal(img, twin_media["wrists"][n]) for n, img in got)


def test_realsense_refuses_a_recording_of_another_serial(twin_media):
    with pytest.raises(BackendUnavailableError, match="serial"):
        make_source("scene", rs_cfg(twin_media["color_db3"], serial="000000000000"))


def test_missing_devices_and_libraries_name_their_fix(monkeypatch):
    with pytest.raises(BackendUnavailableError, match=r"serial 123.*udev"):
        make_source("wrist", CameraConfig(source="realsense", realsense=RealsenseConfig(serial="123")))
    with pytest.raises(BackendUnavailableError, match="udev"):
        make_source("scene", uvc_cfg(Path("/dev/video97")))
    with pytest.raises(BackendUnavailableError, match="video file"):
        make_source("scene", uvc_cfg(Path("/nonexistent/scene.mkv")))
    with pytest.raises(BackendUnavailableError, match="backend sim"):
        make_source("scene", CameraConfig(source="twin"))
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # as if not installed
    with pytest.raises(BackendUnavailableError, match="pip install pyrealsense2"):
        make_source("wrist", CameraConfig(source="realsense"))
    monkeypatch.setitem(sys.modules, "cv2", None)
    with pytest.raises(BackendUnavailableError, match="pip install opencv"):
        make_source("scene", uvc_cfg(Path("/dev/video0")))


def test_replay_gives_the_recorded_frames(twin_media):
    src = make_source("scene", CameraConfig(source="replay", replay=ReplayConfig(file=str(twin_media["mcap"]))))
    frames = read_all(src)
    assert len(frames) == 3 and all(np.array_equal(a, b) for a, b in zip(frames, twin_media["scenes"], strict=True))
    assert src.recorded_stamps_ns == [0, 33_333_333, 66_666_667]


def robot_io(scene: CameraConfig, wrist: CameraConfig):
    hub = FakeHub()
    cfg = RobotIoConfig(backend="kinematic", real_time_factor=0.0, scene=scene, wrist=wrist)
    cfg.safety.require_servo_liveliness = False
    svc = bootstrap(cfg, bus=FakeBus(hub))
    return svc, FakeBus(hub), Keys()


def test_robot_io_with_a_kinematic_arm_publishes_uvc_and_realsense_frames_on_robot_time(twin_media):
    intr = twin_media["scene_intr"]
    scene = uvc_cfg(twin_media["mkv"], intrinsics=IntrinsicsConfig(intr.fx_px, intr.fy_px, intr.cx_px, intr.cy_px))
    wrist = rs_cfg(twin_media["wrist_db3"], width_px=160, height_px=120)
    wrist.mono = True
    svc, peer, keys = robot_io(scene, wrist)
    boxes = {k: peer.subscribe(k, 100) for k in (keys.camera_scene, keys.camera_wrist, keys.camera_info("scene"),
                                                 keys.camera_info("wrist"))}
    try:
        for _ in range(int(0.2 / svc.arm.control_period_s)):
            svc.step_once()
    finally:
        svc.close()
    scenes = [decode(r.payload, Image) for r in boxes[keys.camera_scene].drain()]
    wrists = [decode(r.payload, Image) for r in boxes[keys.camera_wrist].drain()]
    assert [np.array_equal(m.to_array(), f) for m, f in zip(scenes, twin_media["scenes"], strict=True)] == [True] * 3
    assert [m.stamp_ns for m in scenes] == [0, 34_000_000, 68_000_000]  # robot time: 30 Hz on 2 ms steps
    # each wrist frame is one of the recorded ones, in order (small-frame playback may skip one)
    assert wrists and all(m.encoding == "mono8" for m in wrists)
    which = [next(i for i, f in enumerate(twin_media["wrists"]) if np.array_equal(m.to_array(), f)) for m in wrists]
    assert which == sorted(set(which))
    info = decode(boxes[keys.camera_info("scene")].drain()[0].payload, CameraInfo)
    assert (info.backend, info.width, info.fx_px) == ("uvc", 640, pytest.approx(intr.fx_px))
    winfo = decode(boxes[keys.camera_info("wrist")].drain()[0].payload, CameraInfo)
    assert winfo.backend == "realsense" and winfo.fx_px == pytest.approx(twin_media["wrist_intr"].fx_px, rel=1e-6)


def test_camera_only_robot_io_stamps_frames_on_the_robot_state_clock(twin_media):
    hub = FakeHub()
    cfg = RobotIoConfig(backend="cameras", scene=uvc_cfg(twin_media["mkv"]), wrist=CameraConfig(enabled=False))
    keys = Keys()
    node = CameraNode(cfg, FakeBus(hub), keys)
    arm_side = FakeBus(hub)
    frames = arm_side.subscribe(keys.camera_scene, 10)
    try:
        assert node.step_once() == 0  # no robot clock yet: nothing can be stamped
        robot_ns = 5_000_000_000
        arm_side.publish(keys.robot_state, RobotState(robot_ns, 0, [0.0] * 7, [0.0] * 7, [0.5, 0, 0.2],
                                                      [0, 1, 0, 0], [0, 0, 0], [0, 0, 0], "idle"))
        assert node.step_once() == 1
    finally:
        node.close()
    img = decode(frames.drain()[0].payload, Image)
    assert np.array_equal(img.to_array(), twin_media["scenes"][0])
    assert robot_ns <= img.stamp_ns < robot_ns + 1_000_000_000  # the robot clock, not the host's
    with pytest.raises(BackendUnavailableError, match="camera-only"):
        CameraNode(RobotIoConfig(backend="cameras"), FakeBus(hub), keys)


def test_camera_only_robot_io_process_publishes_over_zenoh_on_the_arms_clock(twin_media):
    """``python -m services.robot_io --set backend=cameras`` as its own process (the host a
    camera's cable reaches): its frames come stamped on the RobotState clock another publishes."""
    import subprocess
    import threading

    from common.bus import BusConfig, QoS, ZenohBus
    from tests.conftest import free_port, wait_for

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys()
    with ZenohBus(BusConfig(listen=[endpoint])) as bus:
        frames = bus.subscribe(keys.camera_scene, 100)
        infos = bus.subscribe(keys.camera_info("scene"), 10)
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.robot_io", "--connect", endpoint, "--set", "backend=cameras",
             "--set", "scene.source=uvc", "--set", f"scene.uvc.device={twin_media['mkv']}", "--set",
             "scene.uvc.loop=true", "--set", "wrist.enabled=false"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        stop = threading.Event()
        robot_base = 7_000_000_000

        def arm() -> None:  # the arm's robot_io, as far as the camera host sees it: RobotState at 100 Hz
            from services.robot_io.cameras import host_ns

            t0, seq = host_ns(), 0
            while not stop.wait(0.01):
                bus.publish(keys.robot_state, RobotState(robot_base + host_ns() - t0, seq, [0.0] * 7, [0.0] * 7,
                                                         [0.5, 0, 0.2], [0, 1, 0, 0], [0, 0, 0], [0, 0, 0], "idle"),
                            QoS.DATA)
                seq += 1

        thread = threading.Thread(target=arm, daemon=True)
        thread.start()
        try:
            first = wait_for(lambda: frames.recv(timeout_s=0.5), timeout_s=120.0, what="a frame of the camera process")
            info_rx = wait_for(lambda: infos.recv(timeout_s=0.5), timeout_s=30.0, what="its CameraInfo")
        finally:
            stop.set()
            thread.join(2.0)
            proc.terminate()
            out = proc.communicate(timeout=30)[0].decode(errors="replace")
    img = decode(first.payload, Image)
    assert img.stamp_ns >= robot_base and img.to_array().shape == (480, 640, 3), out[-2000:]
    info = decode(info_rx.payload, CameraInfo)
    assert info.backend == "uvc" and info.width == 640
