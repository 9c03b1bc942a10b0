"""Configuration of robot_io's cameras: one dataclass per camera source, one per published camera.

A published camera (:class:`CameraConfig`, ``scene`` and ``wrist`` of
:class:`~services.robot_io.config.RobotIoConfig`) names its ``source`` and carries that
source's section; :func:`services.robot_io.cameras.make_camera` builds it (lerobot style: a
config per camera, one factory). Units are in the field names; pixels are (u right, v down).
"""

from __future__ import annotations

from dataclasses import dataclass, field

SOURCES = ("twin", "uvc", "realsense", "replay")
"""Camera sources: the twin's renders, OpenCV VideoCapture, a RealSense (pyrealsense2), a recording."""


@dataclass
class IntrinsicsConfig:
    """Pinhole intrinsics of a camera whose driver does not report them (``uvc``, ``replay``);
    all zero = unknown (published as zeros). Measure them with a checkerboard calibration."""

    fx_px: float = 0.0
    fy_px: float = 0.0
    cx_px: float = 0.0
    cy_px: float = 0.0
    distortion_model: str = "none"
    """``none``, ``plumb_bob`` (OpenCV k1 k2 p1 p2 k3) or ``brown_conrady`` (RealSense)."""
    distortion: list[float] = field(default_factory=list)


@dataclass
class UvcConfig:
    """A camera through OpenCV's ``cv2.VideoCapture``: a V4L2 device, a video file or a stream URL."""

    device: str = ""
    """``/dev/video0`` or ``0`` (a V4L2 device), a video file path, or a URL (``rtsp://...``)."""
    api: str = "any"
    """OpenCV capture API: ``any``, ``v4l2``, ``ffmpeg`` or ``gstreamer``."""
    width_px: int = 0
    """Requested frame width (0 = the device's default); the frame actually delivered is used."""
    height_px: int = 0
    fps: float = 0.0
    """Requested frame rate (0 = the device's default)."""
    fourcc: str = ""
    """Requested pixel format of a device (e.g. ``MJPG`` for 30 fps at 640x480 over USB 2)."""
    auto_exposure: bool = True
    """Leave exposure to the camera; false applies ``exposure`` (V4L2 manual mode)."""
    exposure: float = 0.0
    """``CAP_PROP_EXPOSURE`` in the driver's units (V4L2: 100 us steps) when ``auto_exposure`` is false."""
    loop: bool = False
    """A video file starts again at its end (else the camera stops delivering)."""
    latency_ms: float = 0.0
    """Exposure-to-read latency of a live device, subtracted from the host read time to stamp a
    frame (measure it by filming a clock; 0 = stamp at read)."""
    intrinsics: IntrinsicsConfig = field(default_factory=IntrinsicsConfig)


@dataclass
class RealsenseConfig:
    """A Intel RealSense (the D405 on the wrist) through pyrealsense2."""

    serial: str = ""
    """Serial number of the device (``rs-enumerate-devices -s``); empty = the only one connected."""
    stream: str = "color"
    """``color`` (rgb8), ``infrared`` (y8 of imager ``infrared_index``) or ``depth`` (z16 scaled to
    mono8 over ``depth_max_mm``)."""
    infrared_index: int = 1
    width_px: int = 640
    height_px: int = 480
    fps: int = 30
    auto_exposure: bool = True
    """Leave exposure to the camera; false applies ``exposure_us`` and ``gain``."""
    exposure_us: float = 8500.0
    """Manual exposure (us) when ``auto_exposure`` is false."""
    gain: float = 16.0
    """Manual gain when ``auto_exposure`` is false."""
    depth_max_mm: float = 500.0
    """Depth mapped to 255 in the mono8 depth image (the D405 works at 70-500 mm)."""
    bag_file: str = ""
    """Play a ``.bag`` recording (``realsense-viewer``, ``rs.recorder``) instead of a device."""
    timeout_ms: int = 1000
    """Longest wait for a frame set before the camera counts as stalled."""


@dataclass
class ReplayConfig:
    """Frames of a session recording (MCAP from ``drs record``/the recorder)."""

    file: str = ""
    """The MCAP file."""
    topic: str = ""
    """Recorded key of the frames (empty: ``drs/camera/<camera name>``)."""
    loop: bool = False
    """Start again at the end of the recording (else the camera stops delivering)."""
    intrinsics: IntrinsicsConfig = field(default_factory=IntrinsicsConfig)


@dataclass
class CameraConfig:
    """One published camera: where its frames come from and how they are published."""

    enabled: bool = True
    """Publish this camera (false: another robot_io process, on the host its cable reaches, does)."""
    source: str = "twin"
    """``twin`` (the MuJoCo twin's renders; needs backend sim), ``uvc``, ``realsense`` or ``replay``."""
    hz: float = 30.0
    """Frame rate in robot time (a live camera publishes its newest frame at most this often)."""
    encoding: str = "raw"
    """``raw`` (rgb8 / mono8) for one host, ``jpeg`` across hosts."""
    jpeg_quality: int = 85
    """JPEG quality (1-100) when ``encoding`` is ``jpeg``."""
    mono: bool = False
    """Convert a colour frame to grey (mono8) before publishing."""
    info_hz: float = 1.0
    """CameraInfo (intrinsics, clock offset) rate in robot time, on ``drs/robot/camera_info/<name>``."""
    uvc: UvcConfig = field(default_factory=UvcConfig)
    realsense: RealsenseConfig = field(default_factory=RealsenseConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
