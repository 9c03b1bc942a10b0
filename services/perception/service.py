"""The perception service: camera images in, :class:`Features` and :class:`Height` out.

Threads (the bus keeps one frame per camera in Zenoh's native ring, latest frame wins):

- the bus's two delivery threads (scene, wrist) decode and check each frame (:meth:`handle_frame`),
  advance the robot clock, and put it in a one-frame slot for inference. A frame replaced in its
  slot before inference took it is one the networks could not keep up with: the delivery thread
  publishes the filter's prediction for its stamp
  instead (``predicted=True``), so outputs keep the camera's 30 Hz of robot time;
- one *inference* thread runs the networks on the newest frames, updates the Kalman filters and
  publishes the filtered estimate with the source image's stamp.

Outputs never go back in time: a measurement older than an output already published updates the
filters silently. A feature with no accepted detection for ``lost_timeout_s`` of robot time is
published invalid with its last estimate. Malformed images are logged and counted.

Near the contact plane the tip's measurement is fused with the light centre's before it enters
its filter (``contact_fusion``): in contact both are the same point of the surface.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any, TypedDict

import cv2
import numpy as np

from common.bus import Bus, BusConfig, QoS, Received, ZenohBus
from common.clock import NS_PER_S
from common.codec import DecodeCounter
from common.keys import Keys
from common.rate import StampRate
from common.schemas import Features, Height, Image
from common.service import stop_event_on_signals

from .config import PerceptionConfig
from .pipeline import Estimator, Pipeline, SceneResult
from .tracking import Estimate, Track

log = logging.getLogger(__name__)

NO_ESTIMATE = (0.0, 0.0)
RESET_BACKWARDS_S = 1.0


class _TrackOptions(TypedDict):
    """The :class:`Track` keyword arguments the three tracks share."""

    gate_sigma: float
    reinit_after: int
    timeout_s: float
    max_extrapolation_s: float


@dataclass
class Frame:
    """A decoded camera frame: robot-clock stamp, sequence number and pixels."""

    stamp_ns: int
    seq: int
    pixels: np.ndarray


class Slot:
    """Holds the newest unprocessed frame of one camera (thread-safe)."""

    def __init__(self, cv: threading.Condition) -> None:
        self._cv = cv
        self._frame: Frame | None = None

    def put(self, frame: Frame) -> Frame | None:
        """Store ``frame``; return the unprocessed frame it replaced, if any."""
        with self._cv:
            old, self._frame = self._frame, frame
            self._cv.notify_all()
            return old

    def take(self) -> Frame | None:
        """Remove and return the frame (call with the condition held or not)."""
        with self._cv:
            f, self._frame = self._frame, None
            return f

    def ready(self) -> bool:
        """True while a frame waits."""
        return self._frame is not None

    def stamp(self) -> int | None:
        """The waiting frame's stamp (ns), or None."""
        f = self._frame
        return None if f is None else f.stamp_ns


class Emitter:
    """Sequence numbers and monotonic stamps of one output stream."""

    def __init__(self, bus: Bus, key: str, min_gap_ns: int) -> None:
        self.bus, self.key, self.min_gap_ns = bus, key, min_gap_ns
        self.seq = 0
        self.last_stamp_ns: int | None = None
        self.lock = threading.Lock()
        self.late = 0

    def reset(self) -> None:
        """Forget the last stamp (robot clock restarted)."""
        with self.lock:
            self.last_stamp_ns = None

    def emit(self, stamp_ns: int, build: Callable[[int], Any], *, predicted: bool) -> bool:
        """Publish ``build(seq)`` for ``stamp_ns`` unless it is not newer than the last output
        (or, for a prediction, less than ``min_gap_ns`` newer). True if published."""
        with self.lock:
            last = self.last_stamp_ns
            if last is not None and (stamp_ns <= last or (predicted and stamp_ns - last < self.min_gap_ns)):
                self.late += not predicted
                return False
            self.bus.publish(self.key, build(self.seq), QoS.DATA)
            self.seq += 1
            self.last_stamp_ns = stamp_ns
            return True


class PerceptionService:
    """Wires inboxes, estimator, filters and publishers (see the module docstring)."""

    def __init__(self, cfg: PerceptionConfig, bus: Bus, estimator: Estimator, keys: Keys) -> None:
        self.cfg, self.bus, self.estimator, self.keys = cfg, bus, estimator, keys
        self.token = bus.declare_token(keys.alive("perception"))
        self.decoder = DecodeCounter(log)
        self.counts: Counter[str] = Counter()
        self._cv = threading.Condition()
        self.scene_slot, self.wrist_slot = Slot(self._cv), Slot(self._cv)
        self._state = threading.Lock()
        k = cfg.kalman
        track_kw: _TrackOptions = dict(
            gate_sigma=k.gate_sigma,
            reinit_after=k.reinit_after,
            timeout_s=cfg.lost_timeout_s,
            max_extrapolation_s=k.max_extrapolation_s,
        )
        self.tip = Track(
            2,
            accel=k.accel_px_s2,
            meas_sigma=k.meas_sigma_tip_px,
            init_vel_sigma=k.init_vel_sigma_px_s,
            **track_kw,
        )
        self.light = Track(
            2,
            accel=k.accel_px_s2,
            meas_sigma=k.meas_sigma_light_px,
            init_vel_sigma=k.init_vel_sigma_px_s,
            **track_kw,
        )
        self.height = Track(
            1,
            accel=k.accel_mm_s2,
            meas_sigma=k.meas_sigma_height_mm,
            init_vel_sigma=k.init_vel_sigma_mm_s,
            **track_kw,
        )
        gap = int(0.9 * NS_PER_S / cfg.publish_hz)
        self.features_out = Emitter(bus, keys.features, gap)
        self.height_out = Emitter(bus, keys.height, gap)
        self._last_stamp: dict[str, int] = {}
        self._tip_conf = 0.0
        self._light_area = 0.0
        self._tip_hint: tuple[int, tuple[float, float]] | None = None
        """(stamp ns, raw tip px) of the last accepted tip measurement, before contact fusion."""
        self._tracked_in_row = 0
        self._scene_done_ns = -1
        """Stamp of the newest scene frame the networks have processed."""
        self._wrist_hold_ns = int(1.5 * NS_PER_S / cfg.publish_hz)
        self._stats_rate = StampRate(1.0 / cfg.stats_period_s)
        self._stop = threading.Event()
        self._taking = threading.Event()
        """Set between :meth:`start` and :meth:`stop`: frames delivered outside are ignored."""
        self._threads: list[threading.Thread] = []
        # frames are decoded in the bus's delivery thread, straight into their slots (a thread of
        # perception's own to move them on would be one more wake-up per frame)
        self.scene_in = bus.subscribe(keys.camera_scene, capacity=1, handler=partial(self._on_frame, "scene"))
        self.wrist_in = bus.subscribe(keys.camera_wrist, capacity=1, handler=partial(self._on_frame, "wrist"))

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> PerceptionService:
        """Start taking frames and the inference thread."""
        self._taking.set()
        t = threading.Thread(target=self._infer_loop, name="perception-inference", daemon=True)
        t.start()
        self._threads.append(t)
        log.info("perception running (device %s, %d threads)", self.cfg.device, self.cfg.num_threads)
        return self

    def stop(self) -> None:
        """Stop taking frames, stop and join the inference thread."""
        self._taking.clear()
        self._stop.set()
        self.scene_in.close()
        self.wrist_in.close()
        with self._cv:
            self._cv.notify_all()
        for t in self._threads:
            t.join(timeout=5.0)
        self._threads.clear()

    def __enter__(self) -> PerceptionService:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stats(self) -> dict[str, Any]:
        """Counters: frames, outputs, rejects (for logs and tests)."""
        return {
            **self.counts,
            "rejected": self.decoder.total,
            "late": self.features_out.late + self.height_out.late,
            "missed_messages": dict(self.decoder.missed),
        }

    # ------------------------------------------------------------------ frames in

    def _on_frame(self, camera: str, item: Received) -> None:
        if self._taking.is_set():
            self.handle_frame(camera, item)

    def handle_frame(self, camera: str, item: Received) -> None:
        """Decode, check and queue one received frame (in the bus's delivery thread)."""
        frame = self._decode(camera, item)
        if frame is None:
            return
        self.counts[f"{camera}_frames"] += 1
        slot = self.scene_slot if camera == "scene" else self.wrist_slot
        replaced = slot.put(frame)
        if replaced is not None:
            self.counts[f"{camera}_skipped"] += 1
            self._publish(camera, replaced.stamp_ns, predicted=True)

    def _decode(self, camera: str, item: Received) -> Frame | None:
        img = self.decoder.decode(item.key, item.payload, Image)
        if img is None:
            return None
        try:
            pixels = img.to_array()
        except ValueError as exc:
            self.decoder.reject(item.key, f"bad image data: {exc}")
            return None
        problem = self._check_pixels(camera, pixels)
        if problem:
            self.decoder.reject(item.key, problem)
            return None
        if not self._observe(camera, img.stamp_ns):
            self.decoder.reject(item.key, f"stamp {img.stamp_ns} older than the previous {camera} frame")
            return None
        return Frame(img.stamp_ns, img.seq, pixels)

    def _check_pixels(self, camera: str, pixels: np.ndarray) -> str:
        if camera == "scene":
            want = (self.cfg.scene_height, self.cfg.scene_width, 3)
            return "" if pixels.shape == want else f"scene frame shape {pixels.shape}, want {want}"
        if pixels.ndim not in (2, 3) or min(pixels.shape[:2]) < 8:
            return f"wrist frame shape {pixels.shape} is not an image"
        return ""

    def _observe(self, camera: str, stamp_ns: int) -> bool:
        """Track each camera's stamps; a jump back by more than a second is a clock restart."""
        with self._state:
            last = self._last_stamp.get(camera)
            if last is not None and stamp_ns < last:
                if last - stamp_ns < RESET_BACKWARDS_S * NS_PER_S:
                    return False
                log.info("robot clock restarted (%s stamp %d after %d): resetting filters", camera, stamp_ns, last)
                self._reset_locked()
            self._last_stamp[camera] = stamp_ns
            return True

    def _reset_locked(self) -> None:
        for t in (self.tip, self.light, self.height):
            t.reset()
        self._tip_hint, self._tracked_in_row, self._scene_done_ns = None, 0, -1
        self.features_out.reset()
        self.height_out.reset()
        self._last_stamp.clear()
        self.counts["clock_resets"] += 1

    # ------------------------------------------------------------------ inference

    def _infer_loop(self) -> None:
        while not self._stop.is_set():
            with self._cv:
                self._cv.wait_for(
                    lambda: self._stop.is_set() or self.scene_slot.ready() or self._wrist_due(),
                    timeout=0.1,
                )
            self.infer_once()

    def _wrist_due(self) -> bool:
        """Whether the waiting wrist frame goes to the networks now: once the scene frame of its
        stamp has been processed, or when none is coming (the scene camera's newest frame is more
        than 1.5 frame periods older; robot time). Both cameras shoot at the same stamps and the
        smaller wrist frame tends to arrive first: taken at once, it would hold its scene frame,
        whose features servo's next command waits for, up by the height network's run."""
        stamp = self.wrist_slot.stamp()
        if stamp is None:
            return False
        if not self.cfg.wrist_after_scene or stamp <= self._scene_done_ns:
            return True
        seen = self._last_stamp.get("scene")
        return seen is None or stamp - seen > self._wrist_hold_ns

    def infer_once(self) -> bool:
        """Process the waiting scene frame then the waiting wrist frame if it is due
        (:meth:`_wrist_due`); True if any. The scene first: its features are what servo's next
        command waits for (the height changes slowly and servo carries it forward by the tip's
        own z)."""
        did = False
        for camera, slot in (("scene", self.scene_slot), ("wrist", self.wrist_slot)):
            if camera == "wrist" and not self._wrist_due():
                continue
            frame = slot.take()
            if frame is None:
                continue
            did = True
            try:
                if camera == "scene":
                    self._process_scene(frame)
                else:
                    self._process_wrist(frame)
            except (ValueError, RuntimeError, cv2.error) as exc:
                self.counts["inference_errors"] += 1
                log.exception("%s frame %d: inference failed: %s", camera, frame.seq, exc)
        return did

    def _process_scene(self, frame: Frame) -> None:
        with self._state:
            hint = self.light.estimate(frame.stamp_ns)
            tip_hint = self._tip_hint_for(frame.stamp_ns)
        hint_px = tuple(hint.pos) if hint is not None and hint.valid else None
        result: SceneResult = self.estimator.scene(frame.pixels, hint_px, tip_hint)  # type: ignore[arg-type]
        self.counts["scene_processed"] += 1
        with self._state:
            self._scene_done_ns = max(self._scene_done_ns, frame.stamp_ns)
            light_ok = result.light_px is not None and self.light.update(frame.stamp_ns, result.light_px)
            tip_px = self._fused_tip(frame.stamp_ns, result) if light_ok else result.tip_px
            tip_ok = tip_px is not None and self.tip.update(frame.stamp_ns, tip_px)
            self._tip_hint = (frame.stamp_ns, result.tip_px) if tip_ok and result.tip_px is not None else None
            self._tip_conf = result.tip_conf
            if light_ok:
                self._light_area = result.light_area_px
        self.counts["tip_detections"] += tip_ok
        self.counts["light_detections"] += light_ok
        self._publish("scene", frame.stamp_ns, predicted=not (tip_ok or light_ok))

    def _tip_hint_for(self, stamp_ns: int) -> tuple[float, float] | None:
        """The last accepted raw tip measurement as the hint for the frame at ``stamp_ns``, or None
        (a full detection) when there is none, it is older than ``tip_hint_max_age_s`` or
        ``tip_track_frames`` frames in a row already had a hint; call with ``_state`` held."""
        last = self._tip_hint
        fresh = last is not None and 0 <= stamp_ns - last[0] <= self.cfg.tip_hint_max_age_s * NS_PER_S
        if last is None or not fresh or self._tracked_in_row >= self.cfg.tip_track_frames:
            self._tracked_in_row = 0
            self.counts["tip_full_detections"] += 1
            return None
        self._tracked_in_row += 1
        self.counts["tip_hinted"] += 1
        return last[1]

    def _fused_tip(self, stamp_ns: int, result: SceneResult) -> tuple[float, float] | None:
        """The tip measurement, fused with the light centre near the contact plane
        (:class:`~.config.ContactFusionConfig`); call with ``_state`` held, and only with a light
        measurement its track accepted (an outlier the light's gate rejected must not pull the tip)."""
        fc = self.cfg.contact_fusion
        if result.tip_px is None or result.light_px is None or not fc.enabled:
            return result.tip_px
        h = self.height.estimate(stamp_ns)
        if h is None or not h.valid:
            return result.tip_px
        w = fc.light_weight * max(0.0, 1.0 - max(float(h.pos[0]), 0.0) / fc.band_mm)
        if w <= 0.0:
            return result.tip_px
        self.counts["tip_fused"] += 1
        tip, light = np.asarray(result.tip_px, float), np.asarray(result.light_px, float)
        u, v = (1.0 - w) * tip + w * light
        return float(u), float(v)

    def _process_wrist(self, frame: Frame) -> None:
        h = self.estimator.wrist(frame.pixels)
        self.counts["wrist_processed"] += 1
        with self._state:
            ok = bool(np.isfinite(h)) and self.height.update(frame.stamp_ns, (h,))
        self.counts["height_measurements"] += ok
        self._publish("wrist", frame.stamp_ns, predicted=not ok)

    # ------------------------------------------------------------------ outputs

    def _publish(self, camera: str, stamp_ns: int, *, predicted: bool) -> None:
        if camera == "scene":
            if self.features_out.emit(
                stamp_ns, lambda seq: self._features(stamp_ns, seq, predicted), predicted=predicted
            ):
                self.counts["features_predicted" if predicted else "features_measured"] += 1
        elif self.height_out.emit(stamp_ns, lambda seq: self._height(stamp_ns, seq, predicted), predicted=predicted):
            self.counts["height_predicted" if predicted else "height_measured"] += 1
        if self._stats_rate.due(stamp_ns) and self.counts["scene_frames"] > 1:
            log.info("perception stats: %s", self.stats())

    def _features(self, stamp_ns: int, seq: int, predicted: bool) -> Features:
        with self._state:
            tip, light = self.tip.estimate(stamp_ns), self.light.estimate(stamp_ns)
            conf, area = self._tip_conf, self._light_area
        tip_px, tip_cov, tip_valid = _unpack2(tip)
        light_px, light_cov, light_valid = _unpack2(light)
        return Features(
            stamp_ns=stamp_ns,
            seq=seq,
            tip_px=tip_px,
            light_px=light_px,
            tip_cov_px2=tip_cov,
            light_cov_px2=light_cov,
            tip_valid=tip_valid,
            light_valid=light_valid,
            predicted=predicted,
            tip_conf=conf if tip_valid else 0.0,
            light_area_px=area if light_valid else 0.0,
        )

    def _height(self, stamp_ns: int, seq: int, predicted: bool) -> Height:
        with self._state:
            est = self.height.estimate(stamp_ns)
        if est is None:
            return Height(stamp_ns, seq, 0.0, 0.0, False, predicted)
        return Height(stamp_ns, seq, float(est.pos[0]), float(np.sqrt(max(est.cov[0, 0], 0.0))), est.valid,
                      predicted)


def _unpack2(est: Estimate | None) -> tuple[list[float], list[float], bool]:
    if est is None:
        return list(NO_ESTIMATE), [0.0, 0.0, 0.0, 0.0], False
    return [float(v) for v in est.pos], [float(v) for v in est.cov.reshape(-1)], est.valid


def bootstrap(
    cfg: PerceptionConfig, *, bus: Bus, models: Estimator | None = None, keys: Keys | None = None
) -> PerceptionService:
    """Build the service on ``bus`` (not started). ``models`` defaults to the :class:`Pipeline`
    of ``cfg.models_dir`` in the runtime ``cfg.runtime`` selects (ONNX Runtime: no torch)."""
    estimator = models if models is not None else Pipeline.from_config(cfg)
    return PerceptionService(cfg, bus, estimator, keys or Keys())


def run(cfg: PerceptionConfig, bus_cfg: BusConfig) -> int:
    """Run the service until SIGINT/SIGTERM; returns the exit code."""
    stop = stop_event_on_signals()
    estimator = Pipeline.from_config(cfg)
    with ZenohBus(bus_cfg) as bus:
        svc = bootstrap(cfg, bus=bus, models=estimator, keys=Keys(bus_cfg.key_prefix))
        with svc:
            stop.wait()
        log.info("perception stopped: %s", svc.stats())
    return 0
