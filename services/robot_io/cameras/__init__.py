"""robot_io's cameras, behind their own seam (separate from the arm).

One config per camera (:class:`CameraConfig`, with a section per source), one factory
(:func:`make_source`): ``twin`` (the MuJoCo twin's renders), ``uvc`` (OpenCV VideoCapture),
``realsense`` (pyrealsense2) and ``replay`` (an MCAP recording). Each library is imported when
its camera is opened. Frames are stamped on the robot clock (:class:`ClockMap`), intrinsics go
out as :class:`common.schemas.CameraInfo`. ``backend: cameras`` runs robot_io as a camera-only
process (:mod:`.node`) on whichever host a camera's cable reaches.
"""

from .base import CameraFrame, CameraProbe, ClockMap, FrameSource, Intrinsics, host_ns
from .config import SOURCES, CameraConfig, IntrinsicsConfig, RealsenseConfig, ReplayConfig, UvcConfig
from .errors import BackendUnavailableError
from .factory import make_source, probe_camera, twin_camera, twin_intrinsics
from .stream import SourceStream, camera_info

__all__ = [
    "SOURCES", "BackendUnavailableError", "CameraConfig", "CameraFrame", "CameraProbe", "ClockMap",
    "FrameSource", "Intrinsics", "IntrinsicsConfig", "RealsenseConfig", "ReplayConfig", "SourceStream",
    "UvcConfig", "camera_info", "host_ns", "make_source", "probe_camera", "twin_camera", "twin_intrinsics",
]
