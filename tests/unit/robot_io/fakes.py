"""Fakes for robot_io unit tests: a kinematic iiwa (DH forward kinematics, integrated joint
velocities, no physics) dressed up as a twin with tiny cameras and a truth snapshot."""

from __future__ import annotations

from concurrent.futures import Future

import numpy as np

from services.robot_io.arm import TruthSnapshot
from services.robot_io.backends import KinematicArm, KinematicConfig


class FakeCamera:
    """A camera whose frame encodes the robot time of the grab (first pixel = grab count)."""

    def __init__(self, name: str, width: int, height: int, channels: int, arm: KinematicArm) -> None:
        self.name, self.width, self.height = name, width, height
        self.channels = channels
        self.grabs: list[int] = []
        self._arm = arm

    def grab(self) -> np.ndarray:
        self.grabs.append(self._arm.time_ns())
        shape = (self.height, self.width, self.channels) if self.channels > 1 else (self.height, self.width)
        frame = np.zeros(shape, np.uint8)
        frame[..., 0] = np.uint8(len(self.grabs) % 256)
        frame[0, 0] = 255
        return frame


class FakeTwin(KinematicArm):
    """:class:`KinematicArm` plus the Twin extras (cameras are RGB; the wrist one too, so the
    service's grey conversion is exercised)."""

    sample_ids = ("liver_phantom", "steak")

    def __init__(self, cfg: KinematicConfig | None = None) -> None:
        super().__init__(cfg or KinematicConfig())
        self.cameras = {"scene": FakeCamera("scene", 64, 48, 3, self), "wrist": FakeCamera("wrist", 32, 24, 3, self)}
        self.sample = self.sample_ids[0]
        self.resets: list[int | None] = []

    def reset(self, seed: int | None = None) -> None:
        self.resets.append(seed)
        self.reset_pose()

    def set_sample(self, sample_id: str) -> None:
        if sample_id not in self.sample_ids:
            raise ValueError(sample_id)
        self.sample = sample_id

    def project_scene_px(self, points_m: np.ndarray) -> np.ndarray:
        pts = np.atleast_2d(points_m)
        return np.column_stack([320 + 1000 * pts[:, 1], 240 + 1000 * pts[:, 0]])

    def truth(self) -> TruthSnapshot:
        pos = self.tip_pose()[0]
        px = self.project_scene_px(pos)[0]
        height_mm = (pos[2] - self.cfg.surface_z_m) * 1000.0
        return TruthSnapshot(tip_px=(float(px[0]), float(px[1])), light_px=(float(px[0]), float(px[1])),
                             tip_pos_m=tuple(map(float, pos)), light_pos_m=(float(pos[0]), float(pos[1]),
                                                                           self.cfg.surface_z_m),
                             contact_height_mm=height_mm, contact_force_n=self.external_force_n(),
                             in_contact=height_mm <= 0, sample_id=self.sample)


class LazyFuture(Future):
    """A render in flight: ``done()`` only after the camera ``finish()``-es it; ``result()``
    waits for it (here: completes it at once, as a render would eventually)."""

    def __init__(self, frame: np.ndarray) -> None:
        super().__init__()
        self._frame = frame

    def finish(self) -> None:
        if not self.done():
            self.set_result(Frame(self._frame))

    def result(self, timeout: float | None = None) -> Frame:
        self.finish()
        return super().result(timeout)


class Frame:
    def __init__(self, image: np.ndarray) -> None:
        self.image = image


class FakeAsyncCamera(FakeCamera):
    """A camera that renders in the background like the twin's (``submit`` returns a future)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.in_flight: list[LazyFuture] = []
        self.forced = 0

    def submit(self) -> LazyFuture:
        fut = LazyFuture(self.grab())
        self.in_flight.append(fut)
        return fut

    def finish_all(self) -> None:
        for fut in self.in_flight:
            fut.finish()
