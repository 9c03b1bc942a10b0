"""robot_io's ``sim`` backend: the MuJoCo digital twin of the DRS scanning cell.

``MujocoTwin(TwinConfig(...))`` implements :class:`services.robot_io.arm.Twin`; ``make_twin(**kw)``
builds one from a mapping (robot_io's ``sim:`` config section). See ``docs/twin.md``.

MuJoCo is imported lazily, when a name that needs it (the twin, its renderer) is first used, so
the package's MuJoCo-free parts (its configuration, :mod:`.fri_standin`) import on a host without
it. The twin renders headless: unless the process chose another OpenGL platform, ``MUJOCO_GL``
defaults to ``egl`` here, before MuJoCo is first imported (MuJoCo reads it at import).
"""

import importlib
import os
from typing import TYPE_CHECKING, Any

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

if TYPE_CHECKING:
    from .render import Frame, RenderSnapshot, SimCamera
    from .twin import DOWN_ROT, LightSpot, MujocoTwin, SceneLabels, make_twin

_LAZY = {"Frame": ".render", "RenderSnapshot": ".render", "SimCamera": ".render", "DOWN_ROT": ".twin",
         "LightSpot": ".twin", "MujocoTwin": ".twin", "SceneLabels": ".twin", "make_twin": ".twin"}


def __getattr__(name: str) -> Any:
    """The MuJoCo-backed names, imported on first use."""
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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
