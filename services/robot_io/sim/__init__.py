"""robot_io's ``sim`` backend: the MuJoCo digital twin of the DRS scanning cell.

``MujocoTwin(TwinConfig(...))`` implements :class:`services.robot_io.arm.Twin`; ``make_twin(**kw)``
builds one from a mapping (robot_io's ``sim:`` config section). See ``docs/twin.md``.

The twin renders headless: unless the process chose another OpenGL platform, ``MUJOCO_GL``
defaults to ``egl`` here, before MuJoCo is first imported (MuJoCo reads it at import).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from .config import (  # noqa: E402 - after choosing the OpenGL platform
    LightConfig,
    LightingConfig,
    ProbeConfig,
    SampleConfig,
    SceneCameraConfig,
    TwinConfig,
    WristCameraConfig,
)
from .render import Frame, RenderSnapshot, SimCamera  # noqa: E402
from .twin import DOWN_ROT, LightSpot, MujocoTwin, SceneLabels, make_twin  # noqa: E402

__all__ = [
    "DOWN_ROT",
    "Frame",
    "LightConfig",
    "LightSpot",
    "LightingConfig",
    "MujocoTwin",
    "ProbeConfig",
    "RenderSnapshot",
    "SampleConfig",
    "SceneCameraConfig",
    "SceneLabels",
    "SimCamera",
    "TwinConfig",
    "WristCameraConfig",
    "make_twin",
]
