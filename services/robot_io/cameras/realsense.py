"""``realsense``: an Intel RealSense (the D405 on the wrist) through pyrealsense2's pipeline.

pyrealsense2 is imported when the camera is opened; a missing library is a
:class:`BackendUnavailableError` naming ``pip install pyrealsense2``, a missing device one
naming the serial and the udev rules. The same code opens a device by serial number among the
context's devices, whether a connected camera or a recording loaded into the context
(``context.load_device``, played back at its recorded pace into a deep frame queue); the tests record a
``rs.software_device`` with ``rs.recorder`` and play it back through this class. The stream's
sensor is opened on the matching profile and delivers into a ``rs.frame_queue``.

Streams: ``color`` (rgb8), ``infrared`` (y8) or ``depth`` (z16, published as mono8 scaled over
``depth_max_mm``). Exposure: auto, or manual ``exposure_us`` and ``gain`` on the stream's sensor.
Stamps: a frame in the ``global_time`` or ``system_time`` domain carries host wall time (ms), turned
into the host monotonic clock; a ``hardware_clock`` frame is stamped with its host arrival time.
"""

from __future__ import annotations

import logging
import os
import time
from typing import Any

import numpy as np

from .base import CameraFrame, Intrinsics, host_ns
from .config import RealsenseConfig
from .errors import BackendUnavailableError, import_library

log = logging.getLogger(__name__)

PLAYBACK_QUEUE = 64
"""Frames of a recording held for robot_io to take in order (a live camera keeps only the newest)."""

UDEV_FIX = ("install librealsense's udev rules (99-realsense-libusb.rules from "
            "https://github.com/IntelRealSense/librealsense/blob/master/config/, then "
            "sudo udevadm control --reload-rules && sudo udevadm trigger) and plug the camera into a USB 3 port")


def import_rs() -> Any:
    """pyrealsense2, or BackendUnavailableError naming the fix."""
    return import_library("pyrealsense2", "realsense camera", "pip install pyrealsense2 (or 'drs-scan[realsense]')")


def connected_serials(rs: Any) -> list[str]:
    """Serial numbers of the RealSense devices connected here."""
    return [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]


class RealsenseCamera:
    """:class:`~services.robot_io.cameras.base.FrameSource` on a pyrealsense2 pipeline."""

    def __init__(self, name: str, cfg: RealsenseConfig) -> None:
        if cfg.stream not in ("color", "infrared", "depth"):
            raise BackendUnavailableError(f"camera {name}: realsense.stream must be color, infrared or depth")
        self.name, self.cfg = name, cfg
        self._rs = rs = import_rs()
        self.live = not cfg.bag_file
        self._ctx = rs.context()
        if not self.live:
            if not os.path.exists(cfg.bag_file):
                raise BackendUnavailableError(f"camera {name}: RealSense recording {cfg.bag_file!r} not found")
            loaded = self._ctx.load_device(cfg.bag_file)
            playback = loaded.as_playback()
            playback.set_real_time(True)  # recorded pace, into a deep queue: fewer skipped frames than not
        self._device = self._find_device()
        self.serial = self._device.get_info(rs.camera_info.serial_number)
        kind, fmt, index = {"color": (rs.stream.color, rs.format.rgb8, 0),
                            "infrared": (rs.stream.infrared, rs.format.y8, cfg.infrared_index),
                            "depth": (rs.stream.depth, rs.format.z16, 0)}[cfg.stream]
        self._sensor_, self._video = self._find_profile(kind, fmt, index)
        if self.live:
            self._apply_exposure()
        # a live camera: only the newest frame; a recording: every frame, read at robot_io's pace
        self._queue = rs.frame_queue(2 if self.live else PLAYBACK_QUEUE, keep_frames=not self.live)
        try:
            self._sensor_.open(self._video)
            self._sensor_.start(self._queue)
        except RuntimeError as exc:
            raise BackendUnavailableError(f"camera {name}: RealSense stream did not start ({exc}); {UDEV_FIX}") from exc
        self._intr = self._video.get_intrinsics()
        self.width, self.height = self._intr.width, self._intr.height
        self._depth_scale_m = self._depth_scale() if cfg.stream == "depth" else 0.0

    def _find_device(self) -> Any:
        """The device of the configured serial (a connected camera, or the loaded recording)."""
        rs, cfg = self._rs, self.cfg
        devices = {d.get_info(rs.camera_info.serial_number): d for d in self._ctx.query_devices()}
        if cfg.serial in devices:
            return devices[cfg.serial]
        if not cfg.serial and len(devices) == 1:
            return next(iter(devices.values()))
        want = f"serial {cfg.serial}" if cfg.serial else "exactly one device (set realsense.serial)"
        where = f"in {cfg.bag_file}" if not self.live else "connected"
        raise BackendUnavailableError(f"camera {self.name}: no RealSense with {want} ({where}: "
                                      f"{sorted(devices) or 'none'}); {UDEV_FIX}")

    def _find_profile(self, kind: Any, fmt: Any, index: int) -> tuple[Any, Any]:
        """(sensor, video stream profile) of the configured stream, size and rate."""
        cfg = self.cfg
        offered = []
        for sensor in self._device.query_sensors():
            for prof in sensor.get_stream_profiles():
                if prof.stream_type() != kind or not prof.is_video_stream_profile():
                    continue
                video = prof.as_video_stream_profile()
                offered.append(f"{video.width()}x{video.height()}@{video.fps()} {prof.format()}")
                if (prof.format() == fmt and (index == 0 or prof.stream_index() == index)
                        and (video.width(), video.height()) == (cfg.width_px, cfg.height_px)
                        and video.fps() == cfg.fps):
                    return sensor, video
        raise BackendUnavailableError(
            f"camera {self.name}: {cfg.stream} {cfg.width_px}x{cfg.height_px}@{cfg.fps} not offered by "
            f"S/N {self.serial} (offers {offered or 'no ' + cfg.stream + ' stream'})")

    def _sensor(self) -> Any:
        return self._sensor_

    def _depth_scale(self) -> float:
        sensor = self._sensor()
        return float(sensor.as_depth_sensor().get_depth_scale()) if sensor.is_depth_sensor() else 1e-4

    def _apply_exposure(self) -> None:
        rs, cfg, sensor = self._rs, self.cfg, self._sensor()
        settings = [(rs.option.enable_auto_exposure, 1.0 if cfg.auto_exposure else 0.0)]
        if not cfg.auto_exposure:
            settings += [(rs.option.exposure, cfg.exposure_us), (rs.option.gain, cfg.gain)]
        for option, value in settings:
            if not sensor.supports(option) or sensor.is_option_read_only(option):
                log.warning("camera %s: %s not settable on this sensor", self.name, option)
                continue
            sensor.set_option(option, value)

    def option(self, name: str) -> float | None:
        """Current value of sensor option ``name`` (``exposure``, ``gain``, ...), None if unsupported."""
        option = getattr(self._rs.option, name)
        sensor = self._sensor()
        return float(sensor.get_option(option)) if sensor.supports(option) else None

    def _host_ns(self, frame: Any) -> int:
        domain = frame.get_frame_timestamp_domain()
        rs = self._rs
        if domain in (rs.timestamp_domain.global_time, rs.timestamp_domain.system_time):
            wall_minus_mono = time.time_ns() - time.monotonic_ns()
            return int(frame.get_timestamp() * 1e6) - wall_minus_mono
        return host_ns()

    def read(self) -> CameraFrame | None:
        """The next frame of the stream; None when none came within ``timeout_ms`` (or the
        recording ended)."""
        ok, frame = self._queue.try_wait_for_frame(self.cfg.timeout_ms)
        if not ok or not frame:
            return None
        cfg = self.cfg
        self.frame_number = int(frame.get_frame_number())
        data = np.asanyarray(frame.get_data())
        if cfg.stream == "depth":
            mm = data.astype(np.float32) * (self._depth_scale_m * 1000.0)
            data = np.clip(mm * (255.0 / cfg.depth_max_mm), 0, 255).astype(np.uint8)
        return CameraFrame(np.ascontiguousarray(data, dtype=np.uint8), self._host_ns(frame))

    def intrinsics(self) -> Intrinsics:
        """Intrinsics reported by the device for the stream (Brown-Conrady distortion on a D405)."""
        i = self._intr
        return Intrinsics(i.width, i.height, float(i.fx), float(i.fy), float(i.ppx), float(i.ppy),
                          str(i.model).split(".")[-1], tuple(float(c) for c in i.coeffs))

    def describe(self) -> dict[str, Any]:
        """Device name, serial, firmware, library version, stream and rate."""
        rs, d = self._rs, self._device

        def info(key: Any) -> str:
            return str(d.get_info(key)) if d.supports(key) else ""

        return {"backend": "realsense", "device": f"{info(rs.camera_info.name)} S/N {self.serial}",
                "version": f"pyrealsense2 {getattr(rs, '__version__', '?')}, firmware "
                           f"{info(rs.camera_info.firmware_version) or '?'}",
                "stream": self.cfg.stream, "width": self.width, "height": self.height,
                "fps": float(self._video.fps())}

    def close(self) -> None:
        """Stop the stream and release the device (unload a recording)."""
        self._sensor_.stop()
        self._sensor_.close()
        if not self.live:
            self._ctx.unload_device(self.cfg.bag_file)
