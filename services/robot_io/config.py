"""Configuration of the robot_io service (defaults mirrored in ``deploy/robot_io.yaml``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from .backends import KinematicConfig
from .cameras.config import CameraConfig
from .control import ControlConfig
from .handheld import HandheldParams
from .iiwa import IiwaConfig
from .safety import SafetyConfig


@dataclass
class RobotIoConfig:
    """robot_io: backend, loop timing, publication rates, controller, safety, hand-held model."""

    backend: str = "sim"
    """``sim`` (MuJoCo twin), ``kinematic`` (no physics), ``iiwa`` (real arm, FRI), ``iiwa-twin``
    (the FRI backend on a stand-in of the FRI client API driving the twin) or ``cameras`` (no arm:
    this process only publishes its cameras whose source is not ``twin``, stamped on the robot
    clock of the RobotState another robot_io publishes)."""
    real_time_factor: float = 1.0
    """Robot time per wall time the loop is paced to; 0 = as fast as possible."""
    state_hz: float = 200.0
    """RobotState rate in robot time (>= 100)."""
    truth_hz: float = 30.0
    """SimTruth rate in robot time (sim only)."""
    scene: CameraConfig = field(default_factory=CameraConfig)
    """Third-person camera (rgb8) -> ``drs/camera/scene``."""
    wrist: CameraConfig = field(default_factory=lambda: CameraConfig(mono=True))
    """Wrist camera (grey) -> ``drs/camera/wrist``."""
    control: ControlConfig = field(default_factory=ControlConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    handheld: HandheldParams = field(default_factory=HandheldParams)
    kinematic: KinematicConfig = field(default_factory=KinematicConfig)
    iiwa: IiwaConfig = field(default_factory=IiwaConfig)
    sim: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments of the MuJoCo twin's constructor."""
    seed: int = 0
    """Default seed for reset and the hand-held model (changed by the ``seed`` command)."""
    threads: int = 2
    """Size of numeric thread pools (OpenBLAS/OpenMP, OpenCV): the service is pinned to 2 cores."""
    max_queries_per_step: int = 4
    """Queries answered per control step at most (the rest wait for the next steps)."""
    status_rtf_window_s: float = 1.0
    """Wall-time window over which the achieved real-time factor is measured."""
