"""The camera seam's pure logic: the host->robot clock map, a live source's stamps and rate,
CameraInfo, and the factory's refusals (no library involved)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from common.schemas import Image
from services.robot_io.cameras import (
    BackendUnavailableError,
    CameraConfig,
    CameraFrame,
    ClockMap,
    Intrinsics,
    SourceStream,
    camera_info,
    make_source,
)
from services.robot_io.service import encode_frame
from tests.conftest import wait_for

MS = 1_000_000


def test_clock_map_keeps_the_least_delayed_observation_and_forgets_a_restart():
    clock = ClockMap(window=4)
    assert not clock.synced and clock.to_robot(5) == 5
    for robot, host, in ((1000 * MS, 10 * MS), (1010 * MS, 21 * MS), (1020 * MS, 33 * MS)):  # 0..3 ms late
        clock.observe(robot, host)
    assert clock.offset_ns == 990 * MS and clock.spread_ns == 3 * MS
    assert clock.to_robot(50 * MS) == 1040 * MS
    clock.observe(0, 40 * MS)  # the robot clock restarted (twin reset): the old offsets are dropped
    assert clock.offset_ns == -40 * MS and clock.spread_ns == 0


class LiveFake:
    """A live FrameSource that delivers the frames the test hands it."""

    name, width, height, live = "wrist", 4, 3, True

    def __init__(self) -> None:
        self.frames: list[CameraFrame] = []
        self.cv = threading.Condition()
        self.closed = False

    def give(self, value: int, host_ns: int) -> None:
        with self.cv:
            self.frames.append(CameraFrame(np.full((3, 4), value, np.uint8), host_ns))
            self.cv.notify()

    def read(self):
        with self.cv:
            self.cv.wait_for(lambda: self.frames or self.closed, timeout=0.05)
            return self.frames.pop(0) if self.frames else None

    def intrinsics(self) -> Intrinsics:
        return Intrinsics(4, 3, 2.0, 2.0, 1.5, 1.0)

    def describe(self):
        return {"backend": "fake", "device": "fake0"}

    def close(self) -> None:
        with self.cv:
            self.closed = True
            self.cv.notify()


def wait_taken(stream: SourceStream, now_ns: int, timeout_s: float = 2.0) -> list[Image]:
    done = threading.Event()
    out: list[Image] = []
    for _ in range(int(timeout_s / 0.005)):
        out = stream.poll(now_ns)
        if out:
            break
        done.wait(0.005)
    return out


def test_a_live_frame_is_stamped_with_its_host_capture_time_on_the_robot_clock():
    clock = ClockMap()
    clock.observe(5_000 * MS, 1_000 * MS)  # robot = host + 4 s
    src = LiveFake()
    stream = SourceStream("wrist", src, CameraConfig(hz=30.0), "drs/camera/wrist", clock, encode_frame)
    try:
        src.give(7, host_ns=1_010 * MS)
        (img,) = wait_taken(stream, now_ns=5_020 * MS)
        assert img.stamp_ns == 5_010 * MS and img.to_array()[0, 0] == 7 and img.encoding == "mono8"
        src.give(8, host_ns=1_020 * MS)  # 10 ms later: faster than 30 Hz, held back
        assert wait_taken(stream, now_ns=5_025 * MS, timeout_s=0.1) == []
        src.give(9, host_ns=1_050 * MS)
        assert wait_for(lambda: stream.reader.frames == 3, timeout_s=2.0, what="both frames read")
        (img2,) = wait_taken(stream, now_ns=5_060 * MS)
        assert img2.to_array()[0, 0] == 9 and img2.seq == 1  # the newest frame wins
    finally:
        stream.close()
    assert src.closed


def test_no_live_frame_before_the_robot_clock_is_known():
    src = LiveFake()
    stream = SourceStream("wrist", src, CameraConfig(), "k", ClockMap(), encode_frame)
    try:
        src.give(1, host_ns=10)
        assert wait_taken(stream, now_ns=0, timeout_s=0.1) == []
    finally:
        stream.close()


def test_camera_info_carries_intrinsics_and_the_clock_offset():
    clock = ClockMap()
    clock.observe(3 * MS, 1 * MS)
    info = camera_info("scene", Intrinsics.from_fovy(640, 480, 28.0), stamp_ns=9, seq=2, backend="twin",
                       device="scene", clock=clock)
    assert info.fx_px == pytest.approx(240 / np.tan(np.deg2rad(14.0))) and info.cx_px == 319.5
    assert (info.clock_offset_ns, info.stamp_ns, info.seq) == (2 * MS, 9, 2)


def test_factory_refuses_unknown_and_twin_sources_with_the_fix():
    with pytest.raises(BackendUnavailableError, match="unknown source 'gige'"):
        make_source("scene", CameraConfig(source="gige"))
    with pytest.raises(BackendUnavailableError, match="uvc.device is empty"):
        make_source("scene", CameraConfig(source="uvc"))
    with pytest.raises(BackendUnavailableError, match="replay.file is empty"):
        make_source("scene", CameraConfig(source="replay"))
