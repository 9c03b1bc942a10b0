"""The spectro service: spectra on the robot clock, calibration queryables, recording.

Inputs: ``drs/robot/state`` (robot clock, tip pose, hand-held mode), ``drs/servo/status``
(stage, line id), and, for the sim backend only, ``drs/sim/truth`` (contact state for the
forward model). Output: ``drs/spectro/spectrum`` (:class:`~common.schemas.Spectrum`) at
``rate_hz`` of robot time, each spectrum written and flushed to the session recording before it
is published. Queryables under ``drs/spectro/cmd/``:

- ``calibrate`` ``{"kind": "dark"|"white", "averages": int?}``: take, check and store a reference;
- ``integration`` ``{"integration_time_us": int}``: change the integration time (drops the
  references: take both again);
- ``status``: device, calibration, counters, recording path.

Bad requests get a Reply with a clear error; malformed payloads are logged and counted.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from common.bus import Bus, BusConfig, IncomingQuery, open_bus
from common.clock import RobotClock, s_to_ns
from common.codec import DecodeCounter
from common.config import to_dict
from common.errors import CalibrationError, ConfigError, DecodeError, ValidationError
from common.keys import Keys
from common.rate import StampRate
from common.schemas import Reply, RobotMode, RobotState, ServoStatus, SimTruth, Spectrum
from common.service import stop_event_on_signals

from .calibration import Band, CalibrationStore, Reference, acquire_reference
from .config import SpectroConfig
from .device import REFERENCE_KINDS, Spectrometer, SpectrometerError, TruthConsumer
from .processing import SpectralProcessor
from .recording import RecordingError, SessionRecorder
from .registration import Registrar

log = logging.getLogger(__name__)

MAX_SURFACE_XY_M = 1.0
"""A SimTruth surface point farther than this from its sample centre (m) is malformed."""

#: Stage tag of spectra taken while robot_io reports the hand-held mode (manual scans).
MANUAL_STAGE = "manual"
#: Stage tag while the hand moves the probe to or away from the tissue (hand-held ``lead_in`` and
#: ``lift``): the operator records only while scanning, so these are not manual-scan spectra.
MANUAL_MOVE_STAGE = "manual_move"
#: Hand-held phases that are not the operator's scan.
HANDHELD_MOVE_PHASES = ("lead_in", "lift")
#: Stage tag when no fresh servo status is known.
UNKNOWN_STAGE = "unknown"


@dataclass
class Counters:
    """What happened to acquisitions and inputs since start."""

    published: int = 0
    uncalibrated: int = 0
    read_errors: int = 0
    record_errors: int = 0
    nonfinite: int = 0
    discarded_stale: int = 0
    invalid_inputs: int = 0
    clock_resets: int = 0
    queries: int = 0


def make_spectrometer(cfg: SpectroConfig) -> Spectrometer:
    """The backend named by ``cfg.backend`` (seabreeze imported only when chosen)."""
    if cfg.backend == "sim":
        from .sim import SimSpectrometer

        return SimSpectrometer(cfg.sim, integration_time_us=cfg.integration_time_us)
    if cfg.backend == "seabreeze":
        from .seabreeze_backend import SeabreezeSpectrometer

        return SeabreezeSpectrometer(cfg.seabreeze, integration_time_us=cfg.integration_time_us)
    raise ConfigError(f"unknown spectrometer backend {cfg.backend!r}")


def session_path(cfg: SpectroConfig) -> Path:
    """The recording file: ``recording.path``, or a new name in ``recording.dir``."""
    if cfg.recording.path:
        return Path(cfg.recording.path)
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    return Path(cfg.recording.dir) / f"spectro_{stamp}_{os.getpid()}.mcap"


def _finite(values: list[float]) -> bool:
    return all(math.isfinite(v) for v in values)


class SpectroService:
    """The service's loop and handlers (built by :func:`bootstrap`)."""

    def __init__(self, cfg: SpectroConfig, *, bus: Bus, spectrometer: Spectrometer, keys: Keys,
                 recorder: SessionRecorder | None = None) -> None:
        self.cfg = cfg
        self.bus = bus
        self.keys = keys
        self.spectrometer = spectrometer
        info = spectrometer.info
        self.processor = SpectralProcessor(info.wavelength_nm, cfg.processing, info.max_counts)
        self.band = Band(self.processor.band.start, self.processor.band.stop)
        self.store = CalibrationStore(cfg.calibration, info, self.band)
        self.recorder = recorder
        self.registrar = Registrar(cfg.registration)
        self.counters = Counters()
        self.decoder = DecodeCounter(log)
        self.clock = RobotClock()
        self._rate = StampRate(cfg.rate_hz)
        self._stale_ns = s_to_ns(cfg.status_stale_s)
        self._reset_ns = s_to_ns(cfg.clock_reset_s)
        self._state: RobotState | None = None
        self._status: ServoStatus | None = None
        self._truth: SimTruth | None = None
        self._seq = 0
        self._started = False
        self._sim = spectrometer if isinstance(spectrometer, TruthConsumer) else None
        self._state_in = bus.subscribe(keys.robot_state, capacity=32)
        self._status_in = bus.subscribe(keys.servo_status, capacity=8)
        self._truth_in = bus.subscribe(keys.sim_truth, capacity=64) if self._sim is not None else None
        self._queries = bus.queryable(keys.spectro_cmd("*"))
        self._token: Any = None

    # ----------------------------------------------------------------- life cycle

    def start(self) -> None:
        """Set the integration time, load stored references, open the recording, go alive."""
        if self._started:
            return
        self._started = True
        self._set_integration(self.cfg.integration_time_us)
        if self.cfg.calibration.load_on_start:
            self.store.load(self.spectrometer.integration_time_us())
        if self.recorder is None and self.cfg.recording.enabled:
            self.recorder = SessionRecorder(session_path(self.cfg), fsync=self.cfg.recording.fsync,
                                            metadata=self._session_metadata())
        if self.recorder is not None:
            for ref in self.store.refs.values():
                self.recorder.write_reference(ref)
            log.info("recording to %s", self.recorder.path)
        self._token = self.bus.declare_token(self.keys.alive("spectro"))
        log.info("spectro up: %s, %d us, %.1f Hz of robot time, calibrated=%s", self.spectrometer.info.device_id,
                 self.spectrometer.integration_time_us(), self.cfg.rate_hz, self.calibrated)

    def run(self, stop: threading.Event) -> None:
        """Serve until ``stop`` is set."""
        self.start()
        while not stop.is_set():
            self.poll_once(self.cfg.poll_s)

    def close(self) -> None:
        """Close the recording (clean end) and the device."""
        if self.recorder is not None:
            self.recorder.close()
        self.spectrometer.close()

    def _session_metadata(self) -> dict[str, str]:
        info = self.spectrometer.info
        return {
            "started_utc": datetime.now(UTC).isoformat(timespec="seconds"),
            "device": info.device_id, "backend": self.cfg.backend,
            "integration_time_us": str(self.cfg.integration_time_us), "rate_hz": str(self.cfg.rate_hz),
            "key_prefix": self.keys.prefix, "config": json.dumps(to_dict(self.cfg)),
        }

    @property
    def calibrated(self) -> bool:
        """True while a valid dark/white pair exists for the current integration time."""
        return self.store.pair(self.spectrometer.integration_time_us()) is not None

    # ----------------------------------------------------------------- loop

    def poll_once(self, timeout_s: float | None = 0.0) -> Spectrum | None:
        """Take what arrived (waiting up to ``timeout_s`` for robot state), answer queries,
        and acquire a spectrum if one is due on the robot clock; returns it if published."""
        first = self._state_in.recv(timeout_s) if timeout_s else self._state_in.try_recv()
        received = ([first] if first is not None else []) + self._state_in.drain()
        if self._truth_in is not None:
            for item in self._truth_in.drain():
                self._on_truth(item.key, item.payload)
        for item in received:
            self._on_state(item.key, item.payload)
        for item in self._status_in.drain():
            self._on_status(item.key, item.payload)
        for query in self._queries.drain():
            self._answer(query)
        if self.clock.started and self._rate.due(self.clock.now_ns()):
            return self.acquire(self.clock.now_ns())
        return None

    def _observe(self, stamp_ns: int) -> None:
        now = self.clock.now_ns()
        if self.clock.started and stamp_ns < now - self._reset_ns:
            log.info("robot clock went back from %d to %d ns: simulation reset", now, stamp_ns)
            self.counters.clock_resets += 1
            self.clock.reset()
            self._rate = StampRate(self.cfg.rate_hz)
        self.clock.observe(stamp_ns)

    def _invalid(self, key: str, reason: str) -> None:
        self.counters.invalid_inputs += 1
        self.decoder.reject(key, reason)

    def _on_state(self, key: str, payload: bytes) -> None:
        st = self.decoder.decode(key, payload, RobotState)
        if st is None:
            return
        if st.stamp_ns < 0 or len(st.tip_pos_m) != 3 or not _finite(st.tip_pos_m):
            self._invalid(key, "robot state with negative stamp or a non-finite / malformed tip position")
            return
        self._observe(st.stamp_ns)
        self._state = st

    def _on_status(self, key: str, payload: bytes) -> None:
        ss = self.decoder.decode(key, payload, ServoStatus)
        if ss is not None:
            self._status = ss

    def _on_truth(self, key: str, payload: bytes) -> None:
        tr = self.decoder.decode(key, payload, SimTruth)
        if tr is None:
            return
        # surface_xy_m may be NaN over nothing (no sample frame): the sim then ignores it
        if tr.stamp_ns < 0 or not _finite([tr.contact_height_mm, tr.contact_force_n]):
            self._invalid(key, "sim truth with negative stamp or non-finite contact values")
            return
        if any(abs(v) > MAX_SURFACE_XY_M for v in tr.surface_xy_m if v == v):  # v == v: not NaN
            self._invalid(key, f"sim truth surface point {tr.surface_xy_m} is off the sample platform")
            return
        self._observe(tr.stamp_ns)
        self._truth = tr
        if self._sim is not None:
            self._sim.update_truth(tr)

    # ----------------------------------------------------------------- acquisition

    def _context(self, now_ns: int) -> tuple[str, str, list[float], str]:
        """(stage, line id, tip position, sample id) for a spectrum at ``now_ns``."""
        st, ss, tr = self._state, self._status, self._truth
        fresh = ss is not None and abs(now_ns - ss.stamp_ns) <= self._stale_ns
        line_id = ss.line_id if fresh and ss is not None else ""
        if st is not None and st.mode == RobotMode.HANDHELD:
            stage = MANUAL_MOVE_STAGE if st.handheld_phase in HANDHELD_MOVE_PHASES else MANUAL_STAGE
        elif fresh and ss is not None:
            stage = ss.stage
        else:
            stage = UNKNOWN_STAGE
        tip = list(st.tip_pos_m) if st is not None else []
        if tr is not None and abs(now_ns - tr.stamp_ns) <= self._stale_ns:
            sample = tr.sample_id
        else:
            sample = st.sample_id if st is not None else ""
        return stage, line_id, tip, sample

    def acquire(self, now_ns: int) -> Spectrum | None:
        """Read, process, record (flushed), then publish one spectrum stamped ``now_ns``.

        Nothing is published without a valid dark/white pair, or if recording failed.
        """
        pair = self.store.pair(self.spectrometer.integration_time_us())
        if pair is None:
            self.counters.uncalibrated += 1
            n = self.counters.uncalibrated
            if n == 1 or n % 200 == 0:
                log.warning("no valid dark/white references: %d acquisitions skipped (drs calibrate dark|white)", n)
            return None
        try:
            raw = self.spectrometer.read_counts()
        except SpectrometerError as exc:
            self.counters.read_errors += 1
            log.error("spectrometer read failed (%d so far): %s", self.counters.read_errors, exc)
            return None
        dark, white = pair
        proc = self.processor.process(raw, dark.counts, white.counts)
        mu = proc.mu_drs[0]
        if not np.all(np.isfinite(mu)):
            self.counters.nonfinite += 1
            log.warning("non-finite calibrated spectrum dropped (%d so far)", self.counters.nonfinite)
            return None
        stage, line_id, tip, sample = self._context(now_ns)
        info = self.spectrometer.info
        reg = self.registrar.register(tip)
        spec = Spectrum(
            stamp_ns=now_ns, seq=self._seq, wavelength_nm=proc.wavelength_nm, mu_drs=mu,
            intensity=float(proc.intensity[0]), stage=stage, line_id=line_id, tip_pos_m=tip,
            integration_time_us=self.spectrometer.integration_time_us(), device=info.device_id,
            saturated=bool(proc.saturated[0]), sample_id=sample, tip_px=reg.tip_px,
            tip_px_sigma=reg.tip_px_sigma, sample_frame=reg.sample_frame, surface_xy_mm=reg.surface_xy_mm,
            surface_sigma_mm=reg.surface_sigma_mm,
        )
        if not self._record(spec, raw):
            return None
        self.bus.publish(self.keys.spectrum, spec)
        self._seq += 1
        self.counters.published += 1
        return spec

    def _record(self, spec: Spectrum, raw: np.ndarray) -> bool:
        """Write before acknowledge: True once the spectrum is in the file (or not recording)."""
        if self.recorder is None:
            return True
        try:
            if self.cfg.recording.record_raw:
                self.recorder.write_raw(spec.stamp_ns, spec.seq, raw, spec.integration_time_us)
            self.recorder.write_spectrum(spec)
        except RecordingError as exc:
            self.counters.record_errors += 1
            log.error("recording failed, spectrum not published (%d so far): %s", self.counters.record_errors, exc)
            return False
        return True

    def _set_integration(self, integration_time_us: int) -> None:
        self.spectrometer.set_integration_time_us(integration_time_us)
        for _ in range(self.cfg.discard_after_change):
            self.spectrometer.read_counts()
            self.counters.discarded_stale += 1

    # ----------------------------------------------------------------- queries

    def _answer(self, query: IncomingQuery) -> None:
        self.counters.queries += 1
        command = query.key.rsplit("/", 1)[-1]
        handlers = {"calibrate": self._cmd_calibrate, "integration": self._cmd_integration,
                    "status": self._cmd_status}
        try:
            request = query.request()
            handler = handlers.get(command)
            if handler is None:
                raise ValidationError(f"unknown spectro command {command!r}; known: {sorted(handlers)}")
            reply = handler(request.args)
        except DecodeError as exc:
            self.decoder.reject(query.key, str(exc))
            reply = Reply(ok=False, error=f"malformed request: {exc}")
        except (CalibrationError, ConfigError, RecordingError, SpectrometerError, ValidationError) as exc:
            reply = Reply(ok=False, error=str(exc))
        try:
            query.reply(reply)
        except Exception as exc:  # zenoh raises ZError when the querier has gone
            log.warning("could not answer %s: %s", query.key, exc)

    def _cmd_calibrate(self, args: dict[str, Any]) -> Reply:
        kind = args.get("kind")
        averages = args.get("averages", self.cfg.calibration.averages)
        ref = self.calibrate(kind, averages)
        return Reply(ok=True, data={"reference": ref.meta(), "calibrated": self.calibrated,
                                    "dir": str(self.cfg.calibration.dir)})

    def calibrate(self, kind: Any, averages: Any = None) -> Reference:
        """Take, check, store and record a ``kind`` reference (``dark`` or ``white``).

        Raises ValidationError on bad arguments, CalibrationError when the reference is refused.
        """
        if kind not in REFERENCE_KINDS:
            raise ValidationError(f"calibrate: args.kind must be 'dark' or 'white', got {kind!r}")
        averages = self.cfg.calibration.averages if averages is None else averages
        if not isinstance(averages, int) or isinstance(averages, bool) or not 1 <= averages <= 1000:
            raise ValidationError(f"calibrate: args.averages must be an integer 1..1000, got {averages!r}")
        ref = acquire_reference(self.spectrometer, kind, averages, stamp_ns=self.clock.now_ns(), band=self.band)
        self.store.accept(ref, self.spectrometer.integration_time_us())
        if self.recorder is not None:
            self.recorder.write_reference(ref)
        log.info("%s reference accepted (%s, peak %.0f counts)", kind, ref.note, ref.peak_counts)
        return ref

    def _cmd_integration(self, args: dict[str, Any]) -> Reply:
        us = args.get("integration_time_us")
        if not isinstance(us, int) or isinstance(us, bool):
            raise ValidationError(f"integration: args.integration_time_us must be an integer, got {us!r}")
        if us != self.spectrometer.integration_time_us():
            self._set_integration(us)
            self.store.invalidate(f"integration time changed to {us} us: take dark and white again")
        return Reply(ok=True, data={"integration_time_us": self.spectrometer.integration_time_us(),
                                    "calibrated": self.calibrated})

    def _cmd_status(self, args: dict[str, Any]) -> Reply:
        return Reply(ok=True, data=self.status())

    def status(self) -> dict[str, Any]:
        """A JSON-friendly snapshot of the service."""
        info = self.spectrometer.info
        return {
            "device": info.device_id, "backend": self.cfg.backend, "pixels": info.pixels,
            "integration_time_us": self.spectrometer.integration_time_us(), "rate_hz": self.cfg.rate_hz,
            "calibrated": self.calibrated, "calibration": self.store.status(),
            "counters": asdict(self.counters), "rejected": dict(self.decoder.counts),
            "missed_messages": dict(self.decoder.missed),
            "recording": str(self.recorder.path) if self.recorder is not None else "",
            "robot_clock_ns": self.clock.now_ns(),
            "light_control": getattr(self.spectrometer, "light_control", "automatic"),  # sim: switches itself
        }


def bootstrap(cfg: SpectroConfig, *, bus: Bus, spectrometer: Spectrometer | None = None,
              keys: Keys | None = None, recorder: SessionRecorder | None = None) -> SpectroService:
    """Wire the service: tests pass a FakeBus, a sim or fake spectrometer, a recorder."""
    return SpectroService(cfg, bus=bus, spectrometer=spectrometer or make_spectrometer(cfg),
                          keys=keys or Keys(), recorder=recorder)


def run(cfg: SpectroConfig, bus_cfg: BusConfig) -> int:
    """Run the service on Zenoh until SIGINT/SIGTERM; returns the exit code."""
    stop = stop_event_on_signals()
    spectrometer = make_spectrometer(cfg)
    with open_bus(bus_cfg) as bus:
        service = bootstrap(cfg, bus=bus, spectrometer=spectrometer, keys=Keys(bus_cfg.key_prefix))
        try:
            service.run(stop)
        finally:
            service.close()
    return 0
