"""``realsense``: an Intel RealSense (the D405 on the wrist) through pyrealsense2's pipeline.

pyrealsense2 is imported when the camera is opened; a missing library is a
:class:`BackendUnavailableError` naming ``pip install pyrealsense2``, a missing device one
naming the serial and the udev rules. The same code opens a device by serial number
(``config.enable_device``) or plays a recording (``config.enable_device_from_file``; the tests
record a ``rs.software_device`` with ``rs.recorder`` and play it back through this class).

Streams: ``color`` (rgb8), ``infrared`` (y8) or ``depth`` (z16, published as mono8 scaled over
``depth_max_mm``). Exposure: auto, or manual ``exposure_us`` and ``gain`` on the stream's sensor.
Stamps: a frame in the ``global_time`` or ``system_time`` domain carries host wall time (ms), turned
into the host monotonic clock; a ``hardware_clock`` frame is stamped with its host arrival time.
"""

from __future__ import annotations

import importlib
import logging
import time
from typing import Any

import numpy as np

from .base import CameraFrame, Intrinsics, host_ns
from .config import RealsenseConfig
from .errors import BackendUnavailableError

log = logging.getLogger(__name__)

UDEV_FIX = ("install librealsense's udev rules (99-realsense-libusb.rules from "
            "https://github.com/IntelRealSense/librealsense/blob/master/config/, then "
            "sudo udevadm control --reload-rules && sudo udevadm trigger) and plug the camera into a USB 3 port")


def import_rs() -> Any:
    """pyrealsense2, or BackendUnavailableError naming the fix."""
    try:
        return importlib.import_module("pyrealsense2")
    except ImportError as exc:
        raise BackendUnavailableError(
            f"realsense camera needs pyrealsense2: pip install pyrealsense2 (or drs-scan[realsense]) ({exc})"
        ) from exc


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
        if self.live:
            serials = connected_serials(rs)
            if not serials or (cfg.serial and cfg.serial not in serials):
                want = f"serial {cfg.serial}" if cfg.serial else "any serial"
                raise BackendUnavailableError(
                    f"camera {name}: no RealSense with {want} (connected: {serials or 'none'}); {UDEV_FIX}")
        self._pipe = rs.pipeline()
        config = rs.config()
        if self.live:
            if cfg.serial:
                config.enable_device(cfg.serial)
        else:
            config.enable_device_from_file(cfg.bag_file, repeat_playback=False)
        kind, fmt, index = {"color": (rs.stream.color, rs.format.rgb8, -1),
                            "infrared": (rs.stream.infrared, rs.format.y8, cfg.infrared_index),
                            "depth": (rs.stream.depth, rs.format.z16, -1)}[cfg.stream]
        if index >= 0:
            config.enable_stream(kind, index, cfg.width_px, cfg.height_px, fmt, cfg.fps)
        else:
            config.enable_stream(kind, cfg.width_px, cfg.height_px, fmt, cfg.fps)
        try:
            profile = self._pipe.start(config)
        except RuntimeError as exc:
            raise BackendUnavailableError(f"camera {name}: RealSense pipeline did not start ({exc}); {UDEV_FIX}") from exc
        self._device = profile.get_device()
        self.serial = self._device.get_info(rs.camera_info.serial_number)
        if cfg.serial and self.serial != cfg.serial:
            self._pipe.stop()
            raise BackendUnavailableError(f"camera {name}: opened serial {self.serial}, configured {cfg.serial}")
        if not self.live:
            self._device.as_playback().set_real_time(False)  # every recorded frame, in order
        stream = profile.get_stream(kind, index) if index >= 0 else profile.get_stream(kind)
        self._video = stream.as_video_stream_profile()
        self._intr = self._video.get_intrinsics()
        self.width, self.height = self._intr.width, self._intr.height
        self._depth_scale_m = self._depth_scale() if cfg.stream == "depth" else 0.0
        if self.live:
            self._apply_exposure()

    def _sensor(self) -> Any:
        for s in self._device.query_sensors():
            if self.cfg.stream == "color" and s.is_color_sensor():
                return s
            if self.cfg.stream != "color" and s.is_depth_sensor():
                return s
        return self._device.query_sensors()[0]  # the D405 has one sensor for everything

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
        ok, frames = self._pipe.try_wait_for_frames(self.cfg.timeout_ms)
        if not ok:
            return None
        cfg = self.cfg
        frame = {"color": lambda: frames.get_color_frame(),
                 "infrared": lambda: frames.get_infrared_frame(cfg.infrared_index),
                 "depth": lambda: frames.get_depth_frame()}[cfg.stream]()
        if not frame:
            return None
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
        """Stop the pipeline."""
        self._pipe.stop()
