"""Key expressions of drs-scan, in one place. The prefix (default ``drs``) is configurable so
several systems can share one Zenoh network.

| key | from → to | payload |
|---|---|---|
| robot/state | robot_io → servo, spectro, eval | RobotState |
| camera/scene | robot_io → perception | Image (rgb8 or jpeg) |
| camera/wrist | robot_io → perception | Image (mono8) |
| robot/camera_info/<camera> | robot_io → perception, tools | CameraInfo (intrinsics, clock offset; 1 Hz) |
| perception/features | perception → servo | Features |
| perception/height | perception → servo | Height |
| servo/target | CLI, console → servo (console shows all) | Target or AreaTarget (msgpack or JSON) |
| servo/status | servo → all | ServoStatus |
| servo/plan | servo → all | AreaPlan (an area scan's raster plan) |
| robot/cmd/twist | servo → robot_io | Twist |
| robot/estop | anyone (CLI, console) → robot_io | EStop |
| spectro/spectrum | spectro → all | Spectrum |
| sim/truth | robot_io sim → spectro sim, eval | SimTruth |
| alive/<service> | every service | liveliness token |
| robot/cmd/{reset,sample,place,seed,handheld,clear,status} | queryables of robot_io | Request → Reply |
| spectro/cmd/{calibrate,integration,status} | queryables of spectro | Request → Reply |
| servo/cmd/{status,abort} | queryables of servo | Request → Reply |
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Keys:
    """All key expressions under one prefix."""

    prefix: str = "drs"

    def _k(self, suffix: str) -> str:
        return f"{self.prefix}/{suffix}"

    @property
    def robot_state(self) -> str:
        return self._k("robot/state")

    @property
    def camera_scene(self) -> str:
        return self._k("camera/scene")

    @property
    def camera_wrist(self) -> str:
        return self._k("camera/wrist")

    @property
    def features(self) -> str:
        return self._k("perception/features")

    @property
    def height(self) -> str:
        return self._k("perception/height")

    @property
    def target(self) -> str:
        return self._k("servo/target")

    @property
    def servo_status(self) -> str:
        return self._k("servo/status")

    @property
    def servo_plan(self) -> str:
        return self._k("servo/plan")

    @property
    def twist(self) -> str:
        return self._k("robot/cmd/twist")

    @property
    def estop(self) -> str:
        return self._k("robot/estop")

    @property
    def spectrum(self) -> str:
        return self._k("spectro/spectrum")

    @property
    def sim_truth(self) -> str:
        return self._k("sim/truth")

    @property
    def all(self) -> str:
        return self._k("**")

    def alive(self, service: str) -> str:
        """Liveliness token key of ``service``."""
        return self._k(f"alive/{service}")

    def camera_info(self, camera: str) -> str:
        """CameraInfo key of ``camera`` (``scene``, ``wrist``)."""
        return self._k(f"robot/camera_info/{camera}")

    def camera(self, camera: str) -> str:
        """Image key of ``camera``: ``camera/scene``, ``camera/wrist`` or ``camera/<name>``."""
        return self._k(f"camera/{camera}")

    def robot_cmd(self, command: str) -> str:
        """Queryable key of a robot_io command (reset, sample, place, seed, handheld, clear, status)."""
        return self._k(f"robot/cmd/{command}")

    def spectro_cmd(self, command: str) -> str:
        """Queryable key of a spectro command (calibrate, integration, status)."""
        return self._k(f"spectro/cmd/{command}")

    def servo_cmd(self, command: str) -> str:
        """Queryable key of a servo command (status, abort)."""
        return self._k(f"servo/cmd/{command}")
