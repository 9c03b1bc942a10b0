"""``drs bench spectro``: how fast spectra are processed and acquired.

- ``process_spectra_per_s``: the seed's processing (dark/white correction, Savitzky–Golay, band,
  intensity, fingerprint) on batches of 1024 raw 2048-pixel spectra, one thread;
  ``process_single_per_s``: the same one spectrum at a time (what the service does per sample);
- ``acquire_hz``: rate of the spectra the service published, from their arrival times (intervals
  between the first and last arrival, wall clock; sim backend, FakeBus, recording on) while a
  driver thread publishes robot state at 200 Hz and truth at 30 Hz paced at real time
  (``acquire_rtf``: the robot-time/wall-time ratio the driver achieved), for the configured
  ``rate_hz``; ``acquire_robot_hz`` is the same from their stamps (robot clock); ``acquire_missed``
  counts acquisitions due on the robot clock that were not published (0 when the service keeps up);
- ``acquire_capacity_hz``: spectra per wall second when robot time is stepped as fast as the
  service keeps up (rate 1 kHz of robot time, single thread): the cost of one acquisition
  (forward model + exposure + processing + flushed MCAP write + publish).
"""

from __future__ import annotations

import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from common.bus import FakeBus
from common.codec import decode
from common.keys import Keys
from common.rate import WallRate
from common.schemas import RobotState, ServoStatus, SimTruth, Spectrum

from .config import SpectroConfig
from .scenarios import calibrated_sim
from .service import bootstrap


def _state(t_ns: int, seq: int) -> RobotState:
    return RobotState(t_ns, seq, [0.0] * 7, [0.0] * 7, [0.5, 0.0, 0.1], [0.0, 1.0, 0.0, 0.0], [0.0] * 3,
                      [0.0] * 3, "servo")


def _truth(t_ns: int, seq: int) -> SimTruth:
    xy = [0.005 * np.sin(t_ns * 1e-9), 0.0]
    return SimTruth(t_ns, seq, [0.0, 0.0], [0.0, 0.0], [0.5, 0.0, 0.1], [0.5, 0.0, 0.1], 0.0, 0.02, True,
                    "lamb_liver", xy)


def bench_processing(batch: int = 1024, min_time_s: float = 1.0) -> dict[str, float]:
    """Batch and single-spectrum processing rates (spectra per second)."""
    cs = calibrated_sim(0)
    cs.sim.set_contact("lamb_liver", 0.0)
    raw = np.stack([cs.sim.read_counts() for _ in range(64)])
    raw = np.tile(raw, (batch // 64 + 1, 1))[:batch]
    d, w = cs.dark.counts, cs.white.counts
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < min_time_s:
        cs.processor.process(raw, d, w)
        n += batch
    batch_rate = n / (time.perf_counter() - t0)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < min_time_s:
        cs.processor.process(raw[n % batch], d, w)
        n += 1
    return {"process_spectra_per_s": batch_rate, "process_single_per_s": n / (time.perf_counter() - t0),
            "process_batch": batch, "pixels": int(raw.shape[1]),
            "channels": int(cs.processor.wavelength_nm.shape[0])}


def _service(rate_hz: float, tmp: str) -> tuple[Any, FakeBus, Keys]:
    base = SpectroConfig()
    cfg = replace(base, rate_hz=rate_hz,
                  calibration=replace(base.calibration, dir=str(Path(tmp) / "cal"), load_on_start=False),
                  recording=replace(base.recording, path=str(Path(tmp) / f"bench_{rate_hz:g}.mcap")))
    bus, keys = FakeBus(), Keys()
    svc = bootstrap(cfg, bus=bus, keys=keys)
    svc.start()
    svc.calibrate("dark")
    svc.calibrate("white")
    return svc, bus, keys


def bench_acquire_realtime(rate_hz: float, duration_s: float) -> dict[str, float]:
    """The service in its own thread, fed at real time; spectra per wall second."""
    with tempfile.TemporaryDirectory() as tmp:
        svc, bus, keys = _service(rate_hz, tmp)
        stop = threading.Event()
        worker = threading.Thread(target=svc.run, args=(stop,), daemon=True)
        arrivals = bus.subscribe(keys.spectrum, capacity=100_000)
        worker.start()
        pace = WallRate(200.0)
        start_pub = svc.counters.published
        t_start = time.monotonic()
        i = 0
        while time.monotonic() - t_start < duration_s:
            t_ns = i * 5_000_000
            if i % 7 == 0:
                bus.publish(keys.sim_truth, _truth(t_ns, i))
            if i % 20 == 0:
                bus.publish(keys.servo_status, ServoStatus(t_ns, i, "scan", "bench"))
            bus.publish(keys.robot_state, _state(t_ns, i))
            i += 1
            pace.sleep()
        wall = time.monotonic() - t_start
        stop.set()
        worker.join(timeout=5.0)
        published = svc.counters.published - start_pub
        svc.close()
        got = arrivals.drain()
    robot_s = (i - 1) * 5e-3  # stamp of the last state published
    due = int(robot_s * rate_hz + 1e-9) + 1  # acquisitions due on [0, robot_s] of robot time
    # rates from the spectra themselves: intervals between the first and last arrival (wall) and stamp (robot)
    wall_span = (got[-1].wall_ns - got[0].wall_ns) / 1e9 if len(got) > 1 else float("nan")
    stamps = [decode(rx.payload, Spectrum).stamp_ns for rx in got]
    robot_span = (stamps[-1] - stamps[0]) / 1e9 if len(stamps) > 1 else float("nan")
    return {"acquire_hz": (len(got) - 1) / wall_span, "acquire_robot_hz": (len(stamps) - 1) / robot_span,
            "acquire_configured_hz": rate_hz, "acquire_published": published, "acquire_missed": due - published,
            "acquire_robot_s": robot_s, "acquire_wall_s": wall, "acquire_rtf": robot_s / wall}


def bench_acquire_capacity(n_spectra: int = 300) -> dict[str, float]:
    """Robot time stepped 1 ms per state at a 1 kHz acquisition rate, in one thread."""
    with tempfile.TemporaryDirectory() as tmp:
        svc, bus, keys = _service(1000.0, tmp)
        t0 = time.perf_counter()
        i = 0
        while svc.counters.published < n_spectra:
            t_ns = i * 1_000_000
            if i % 33 == 0:
                bus.publish(keys.sim_truth, _truth(t_ns, i))
            bus.publish(keys.robot_state, _state(t_ns, i))
            svc.poll_once(0.0)
            i += 1
        wall = time.perf_counter() - t0
        svc.close()
    return {"acquire_capacity_hz": n_spectra / wall}


def run_bench(duration_s: float = 3.0, rate_hz: float = 20.0) -> dict[str, Any]:
    """All spectro benchmarks (see the module docstring)."""
    out: dict[str, Any] = {"bench": "spectro"}
    out.update(bench_processing())
    out.update(bench_acquire_realtime(rate_hz, duration_s))
    out.update(bench_acquire_capacity())
    return out
