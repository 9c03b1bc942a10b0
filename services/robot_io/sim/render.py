"""Rendering of the twin's cameras, off the simulation thread.

The twin takes a :class:`RenderSnapshot` (a few small arrays: joint and mocap state, the decal's
discs, a versioned set of visual parameters: cameras, lights, materials) whenever a frame is
wanted; a :class:`RenderWorker` per camera owns its own copy of the MuJoCo model and data, its
OpenGL (EGL) context and a thread, applies the snapshot and renders. Physics can go on stepping while a frame renders
(MuJoCo releases the GIL in ``mjr_render``), and the frame shows exactly the snapshot's
instant, stamped with its robot time.

:class:`SimCamera` implements :class:`services.robot_io.arm.Camera` on top of a worker:
``grab()`` renders the current state and waits; ``submit()`` returns a future.
"""

from __future__ import annotations

import copy
import logging
import queue
import threading
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass

import mujoco
import numpy as np

from common.errors import SimulationError

log = logging.getLogger(__name__)

GREY_WEIGHTS = np.array([0.299, 0.587, 0.114])

_GL_LOCK = threading.Lock()
"""Held by every worker of the process while it makes, uses or frees its OpenGL context: one
render at a time. With the two cameras' ``mjr_render`` running at once in two threads (each
with its own context, on Mesa's EGL), robot_io died of SIGSEGV about once in one or two 55-min
campaigns; faulthandler's dump of the one on 2026-12-20 showed both render threads inside
``mjr_render`` (docs/twin.md, Rendering)."""


@dataclass(frozen=True)
class VisualParams:
    """Model-level visual parameters that randomisation changes (cameras, lights, materials,
    texture repeats). ``version`` changes whenever any of them does."""

    version: int
    cam_pos: np.ndarray
    cam_quat: np.ndarray
    light_pos: np.ndarray
    light_dir: np.ndarray
    light_diffuse: np.ndarray
    light_ambient: np.ndarray
    light_specular: np.ndarray
    headlight_diffuse: np.ndarray
    headlight_ambient: np.ndarray
    mat_rgba: np.ndarray
    mat_texrepeat: np.ndarray

    @staticmethod
    def from_model(model: mujoco.MjModel, version: int) -> VisualParams:
        """Capture the current visual parameters of ``model``."""
        return VisualParams(
            version, model.cam_pos.copy(), model.cam_quat.copy(), model.light_pos.copy(),
            model.light_dir.copy(), model.light_diffuse.copy(), model.light_ambient.copy(),
            model.light_specular.copy(), model.vis.headlight.diffuse.copy(),
            model.vis.headlight.ambient.copy(), model.mat_rgba.copy(), model.mat_texrepeat.copy())

    def apply_to(self, model: mujoco.MjModel, light_gain: float = 1.0) -> None:
        """Write these parameters into ``model``, scaling every light by ``light_gain``."""
        model.cam_pos[:], model.cam_quat[:] = self.cam_pos, self.cam_quat
        model.light_pos[:], model.light_dir[:] = self.light_pos, self.light_dir
        model.light_diffuse[:] = self.light_diffuse * light_gain
        model.light_ambient[:] = self.light_ambient * light_gain
        model.light_specular[:] = self.light_specular * light_gain
        model.vis.headlight.diffuse[:] = self.headlight_diffuse * light_gain
        model.vis.headlight.ambient[:] = self.headlight_ambient * light_gain
        model.mat_rgba[:], model.mat_texrepeat[:] = self.mat_rgba, self.mat_texrepeat


@dataclass(frozen=True)
class RenderSnapshot:
    """Everything a render worker needs to draw one instant (robot time ``stamp_ns``)."""

    stamp_ns: int
    qpos: np.ndarray
    mocap_pos: np.ndarray
    mocap_quat: np.ndarray
    decal_geom_ids: np.ndarray
    decal_pos: np.ndarray
    decal_size: np.ndarray
    decal_rgba: np.ndarray
    lit_geom_ids: np.ndarray
    """Decal geoms that form the labelled illuminated area at this instant."""
    visual: VisualParams


@dataclass(frozen=True)
class Frame:
    """A rendered frame: RGB uint8 (H, W, 3), grey uint8 (H, W) or segmentation int32
    (H, W, 2) = (object id, object type; -1 for background), with its robot time."""

    stamp_ns: int
    image: np.ndarray


class RenderWorker:
    """Renders snapshots for one camera of ``model`` on a private model copy.

    With ``threaded`` the renderer lives in its own thread (an EGL context is bound to the
    thread that made it current); otherwise it renders in the caller's thread, which must then
    always be the same thread.
    """

    def __init__(self, model: mujoco.MjModel, camera: str, width: int, height: int, *,
                 exposure: float = 1.0, msaa_samples: int = 4, threaded: bool = True) -> None:
        self.camera = camera
        self.width, self.height = width, height
        self._model = copy.deepcopy(model)
        self._model.vis.quality.offsamples = msaa_samples
        self._data = mujoco.MjData(self._model)
        self._cam_id = mujoco.mj_name2id(self._model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if self._cam_id < 0:
            raise SimulationError(f"no camera {camera!r} in the model")
        self._exposure = exposure
        self._version = -1
        self._renderer: mujoco.Renderer | None = None
        self._queue: queue.Queue[tuple[RenderSnapshot, bool, tuple[int, ...], Future] | None] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._closed = False
        if threaded:
            self._thread = threading.Thread(target=self._serve, name=f"render-{camera}", daemon=True)
            self._thread.start()

    def submit(self, snapshot: RenderSnapshot, segmentation: bool = False,
               hidden_groups: tuple[int, ...] = ()) -> Future:
        """Queue ``snapshot`` for rendering, leaving out the geoms of ``hidden_groups`` (MJCF geom
        groups, :mod:`services.robot_io.sim.mjcf`); the future's result is a :class:`Frame`."""
        if self._closed:
            raise SimulationError(f"render worker {self.camera!r} is closed")
        fut: Future = Future()
        if self._thread is None:
            self._run_one(snapshot, segmentation, hidden_groups, fut)
        else:
            self._queue.put((snapshot, segmentation, tuple(hidden_groups), fut))
        return fut

    def close(self) -> None:
        """Stop the thread and free the OpenGL context."""
        if self._closed:
            return
        self._closed = True
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join(timeout=10.0)
        else:
            self._free_renderer()

    # -- worker side

    def _serve(self) -> None:
        try:
            while True:
                item = self._queue.get()
                if item is None:
                    return
                self._run_one(*item)
        finally:
            self._free_renderer()

    def _run_one(self, snapshot: RenderSnapshot, segmentation: bool, hidden_groups: tuple[int, ...],
                 fut: Future) -> None:
        if not fut.set_running_or_notify_cancel():
            return
        try:
            fut.set_result(Frame(snapshot.stamp_ns, self._render(snapshot, segmentation, hidden_groups)))
        except Exception as exc:  # handed to the waiting caller, not swallowed
            log.exception("rendering camera %s failed", self.camera)
            fut.set_exception(exc)

    def _ensure_renderer(self) -> mujoco.Renderer:
        if self._renderer is None:
            with _GL_LOCK:
                self._renderer = mujoco.Renderer(self._model, self.height, self.width)
        return self._renderer

    def _free_renderer(self) -> None:
        if self._renderer is not None:
            with _GL_LOCK:
                self._renderer.close()
            self._renderer = None

    def _render(self, snap: RenderSnapshot, segmentation: bool, hidden_groups: tuple[int, ...] = ()) -> np.ndarray:
        if snap.visual.version != self._version:
            snap.visual.apply_to(self._model, self._exposure)
            self._version = snap.visual.version
        m, d = self._model, self._data
        d.qpos[:] = snap.qpos
        d.mocap_pos[:], d.mocap_quat[:] = snap.mocap_pos, snap.mocap_quat
        ids = snap.decal_geom_ids
        m.geom_pos[ids], m.geom_size[ids], m.geom_rgba[ids] = snap.decal_pos, snap.decal_size, snap.decal_rgba
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        option = None
        if hidden_groups:
            option = mujoco.MjvOption()
            for g in hidden_groups:
                option.geomgroup[g] = 0
        renderer = self._ensure_renderer()
        renderer.update_scene(d, camera=self._cam_id, scene_option=option)  # CPU only: no GL call
        if segmentation:
            renderer.enable_segmentation_rendering()
        try:
            with _GL_LOCK:
                pixels = renderer.render()
        finally:
            if segmentation:
                renderer.disable_segmentation_rendering()
        return pixels.astype(np.int32) if segmentation else pixels


class SimCamera:
    """A twin camera (:class:`services.robot_io.arm.Camera`): RGB, or grey when ``grey``."""

    def __init__(self, name: str, worker: RenderWorker, snapshot: Callable[[], RenderSnapshot],
                 grey: bool = False) -> None:
        self.name = name
        self.width, self.height = worker.width, worker.height
        self.grey = grey
        self._worker = worker
        self._snapshot = snapshot

    def submit(self, snapshot: RenderSnapshot | None = None) -> Future:
        """Render ``snapshot`` (default: the twin's current state); future of a :class:`Frame`
        whose image is uint8 (H, W, 3) RGB or (H, W) grey."""
        snap = snapshot if snapshot is not None else self._snapshot()
        raw = self._worker.submit(snap)
        if not self.grey:
            return raw
        out: Future = Future()

        def _to_grey(f: Future) -> None:
            if f.cancelled():
                out.cancel()
                return
            if not out.set_running_or_notify_cancel():
                return  # the consumer cancelled the grey frame: nothing to deliver
            exc = f.exception()
            if exc is not None:
                out.set_exception(exc)
                return
            frame: Frame = f.result()
            out.set_result(Frame(frame.stamp_ns, to_grey(frame.image)))

        raw.add_done_callback(_to_grey)
        return out

    def grab(self) -> np.ndarray:
        """The current frame (renders now and waits): uint8 (H, W, 3) RGB or (H, W) grey."""
        return self.submit().result().image

    def segment(self, snapshot: RenderSnapshot | None = None, hidden_groups: tuple[int, ...] = ()) -> Frame:
        """Segmentation frame of ``snapshot`` (default: now) without the geoms of
        ``hidden_groups``: int32 (H, W, 2) = (object id, object type), -1 where nothing is drawn."""
        snap = snapshot if snapshot is not None else self._snapshot()
        return self._worker.submit(snap, segmentation=True, hidden_groups=hidden_groups).result()


def to_grey(rgb: np.ndarray) -> np.ndarray:
    """Luma of an RGB uint8 image, uint8 (H, W)."""
    return np.clip(rgb.astype(np.float32) @ GREY_WEIGHTS.astype(np.float32) + 0.5, 0, 255).astype(np.uint8)
