"""Media for the camera tests, written with the libraries themselves: twin frames as a video
file (``cv2.VideoWriter``), as a RealSense recording (``rs.software_device`` recorded by
``rs.recorder``, the SDK's own .db3 format) and as an MCAP session recording."""

from __future__ import annotations

import gc
import threading
from pathlib import Path

import numpy as np

from common.mcap_log import McapLog
from common.schemas import Image
from services.robot_io.cameras import Intrinsics

D405_SERIAL = "218622270001"


def write_video(path: Path, frames: list[np.ndarray], fourcc: str = "FFV1", fps: float = 30.0,
                quality: int = 95) -> Path:
    """Write RGB (or grey) uint8 frames to ``path`` with ``cv2.VideoWriter`` (FFV1 is lossless)."""
    import cv2

    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (w, h), True)
    assert writer.isOpened(), f"OpenCV cannot write {fourcc} to {path}"
    if fourcc == "MJPG":
        writer.set(cv2.VIDEOWRITER_PROP_QUALITY, quality)
    for f in frames:
        bgr = cv2.cvtColor(f, cv2.COLOR_GRAY2BGR) if f.ndim == 2 else cv2.cvtColor(f, cv2.COLOR_RGB2BGR)
        writer.write(bgr)
    writer.release()
    return path


def record_d405(path: Path, frames: list[np.ndarray], intr: Intrinsics, *, stream: str = "color",
                fps: int = 30, serial: str = D405_SERIAL, t0_ms: float = 1.7e12) -> Path:
    """A RealSense recording of ``frames`` made by the SDK: a software D405 whose ``stream``
    (``color`` rgb8 or ``infrared`` y8, index 1) is fed the frames while ``rs.recorder`` writes it."""
    import pyrealsense2 as rs

    h, w = frames[0].shape[:2]
    dev = rs.software_device()
    dev.register_info(rs.camera_info.name, "Intel RealSense D405")
    dev.register_info(rs.camera_info.serial_number, serial)
    dev.register_info(rs.camera_info.firmware_version, "5.16.0.1")
    sensor = dev.add_sensor("Stereo Module" if stream != "color" else "RGB Camera")
    ri = rs.intrinsics()
    ri.width, ri.height, ri.fx, ri.fy, ri.ppx, ri.ppy = w, h, intr.fx_px, intr.fy_px, intr.cx_px, intr.cy_px
    ri.model, ri.coeffs = rs.distortion.brown_conrady, [0.0] * 5
    vs = rs.video_stream()
    vs.type = rs.stream.color if stream == "color" else rs.stream.infrared
    vs.index = 0 if stream == "color" else 1
    vs.uid, vs.width, vs.height, vs.fps, vs.intrinsics = 0, w, h, fps, ri
    vs.bpp, vs.fmt = (3, rs.format.rgb8) if stream == "color" else (1, rs.format.y8)
    profile = sensor.add_video_stream(vs).as_video_stream_profile()
    sensor.add_read_only_option(rs.option.exposure, 8500.0)
    recorder = rs.recorder(str(path), dev)
    rec_sensor = recorder.query_sensors()[0]
    rec_sensor.open(rec_sensor.get_stream_profiles()[0])
    got = threading.Semaphore(0)
    rec_sensor.start(lambda f: got.release())
    for i, img in enumerate(frames):
        f = rs.software_video_frame()
        f.pixels = np.ascontiguousarray(img)
        f.bpp, f.stride = vs.bpp, w * vs.bpp
        f.timestamp, f.domain, f.frame_number = t0_ms + i * 1000.0 / fps, rs.timestamp_domain.global_time, i
        f.profile = profile
        sensor.on_video_frame(f)
        assert got.acquire(timeout=5.0), "the recorder did not receive the frame"
    rec_sensor.stop()
    rec_sensor.close()
    del rec_sensor, recorder
    gc.collect()  # the recorder writes the file when it is destroyed
    return path


def write_recording(path: Path, frames: list[np.ndarray], camera: str, *, stamps_ns: list[int]) -> Path:
    """An MCAP recording of ``frames`` as drs.Image messages on ``drs/camera/<camera>``."""
    with McapLog(path) as log:
        for i, (f, t) in enumerate(zip(frames, stamps_ns, strict=True)):
            log.write_message(f"drs/camera/{camera}", Image.from_array(f, stamp_ns=t, seq=i, camera=camera),
                              log_time_ns=t)
    return path
