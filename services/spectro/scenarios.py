"""Scripted uses of the sim backend: one calibrated spectrum, and whole sessions driven through
the real service on a FakeBus (robot time stepped by the script, no wall-clock waits).

Used by ``drs spectro simulate``, the documentation figures, the benchmark and the tests. The
scripted probe motion stands in for the twin: the contact force comes from a flat-punch
(Sneddon) indentation ``F = 2 a E delta / (1 - nu^2)`` with the stiffness orders of magnitude of
REFERENCE.md (liver ~5 kPa, muscle ~30 kPa, silicone ~70 kPa; **assumption** values).
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from common.bus import FakeBus
from common.codec import decode
from common.keys import Keys
from common.schemas import RobotMode, RobotState, ServoStatus, SimTruth, Spectrum

from .calibration import Reference, acquire_reference
from .config import ProcessingConfig, SimSpectrometerConfig, SpectroConfig
from .processing import Processed, SpectralProcessor
from .service import MANUAL_STAGE, bootstrap
from .sim import SimSpectrometer

#: Young's modulus per sample (kPa), **assumption** within REFERENCE.md's orders of magnitude.
STIFFNESS_KPA = {"liver_phantom": 70.0, "stomach_phantom": 70.0, "rump_steak": 30.0, "lamb_liver": 5.0, "": 1e5}
POISSON = 0.45


def indentation_force_n(sample_id: str, height_mm: float, tip_radius_mm: float = 3.175) -> float:
    """Contact force (N) of the flat probe pressed ``-height_mm`` into ``sample_id`` (Sneddon)."""
    if height_mm >= 0.0:
        return 0.0
    e_pa = STIFFNESS_KPA.get(sample_id, 30.0) * 1e3
    return 2.0 * tip_radius_mm * 1e-3 * e_pa * (-height_mm * 1e-3) / (1.0 - POISSON**2)


@dataclass
class CalibratedSim:
    """A sim spectrometer with its processor and dark/white references."""

    sim: SimSpectrometer
    processor: SpectralProcessor
    dark: Reference
    white: Reference

    def spectrum(self, sample_id: str, height_mm: float, force_n: float = 0.0,
                 xy_mm: tuple[float, float] = (0.0, 0.0)) -> Processed:
        """One processed exposure at a steady contact state."""
        self.sim.set_contact(sample_id, height_mm, force_n, xy_mm, settle=True)
        return self.process(self.sim.read_counts())

    def process(self, raw: np.ndarray) -> Processed:
        """Process raw counts with this sim's references."""
        return self.processor.process(raw, self.dark.counts, self.white.counts)


def calibrated_sim(seed: int = 0, *, noise: bool = True, integration_time_us: int = 20000,
                   averages: int = 10, cfg: SimSpectrometerConfig | None = None,
                   processing: ProcessingConfig | None = None) -> CalibratedSim:
    """Build a sim spectrometer and take its dark and white references (no checks)."""
    sim_cfg = replace(cfg or SimSpectrometerConfig(), seed=seed, noise=noise)
    sim = SimSpectrometer(sim_cfg, integration_time_us=integration_time_us)
    proc = SpectralProcessor(sim.info.wavelength_nm, processing or ProcessingConfig(), sim.info.max_counts)
    dark = acquire_reference(sim, "dark", averages)
    white = acquire_reference(sim, "white", averages)
    return CalibratedSim(sim, proc, dark, white)


def simulate_one(sample: str, height_mm: float, force_n: float = 0.0, *, xy_mm: tuple[float, float] = (0.0, 0.0),
                 seed: int = 0, noise: bool = True, integration_time_us: int = 20000) -> dict[str, Any]:
    """One processed spectrum as a JSON-friendly dict (``wavelength_nm``, ``mu_drs``, ``intensity``...)."""
    sample_id = "" if sample == "table" else sample
    cs = calibrated_sim(seed, noise=noise, integration_time_us=integration_time_us)
    p = cs.spectrum(sample_id, height_mm, force_n, xy_mm)
    return {
        "sample": sample, "height_mm": height_mm, "force_n": force_n, "xy_mm": list(xy_mm), "seed": seed,
        "noise": noise, "integration_time_us": integration_time_us, "device": cs.sim.info.device_id,
        "wavelength_nm": np.round(p.wavelength_nm, 4).tolist(), "mu_drs": np.round(p.mu_drs[0], 7).tolist(),
        "intensity": float(p.intensity[0]), "saturated": bool(p.saturated[0]),
    }


# --------------------------------------------------------------------------- scripted sessions


@dataclass(frozen=True)
class ProbePose:
    """Where a script puts the probe at one robot time: surface point (mm), contact height (mm)."""

    xy_mm: tuple[float, float]
    height_mm: float


Trajectory = Callable[[float], ProbePose]


def robot_line(length_mm: float = 20.0, speed_mm_s: float = 5.0, height_sd_mm: float = 0.12,
               seed: int = 0) -> tuple[Trajectory, float]:
    """A robotic scan: straight line at constant speed, contact height held near 0 with a small
    smooth error. Returns the trajectory and its duration (s)."""
    duration = length_mm / speed_mm_s
    wobble = _smooth_noise(seed, 0.7)

    def at(t: float) -> ProbePose:
        x = -length_mm / 2 + speed_mm_s * t
        return ProbePose((x, 0.3 * wobble(t + 100.0)), height_sd_mm * wobble(t))

    return at, duration


def hand_scan(duration_s: float = 30.0, extent_mm: float = 12.0, height_mean_mm: float = 0.1,
              height_sd_mm: float = 0.5, seed: int = 0) -> tuple[Trajectory, float]:
    """A manual scan: the hand sweeps the area in a slow zig-zag, its contact height wanders
    more (pressing in and lifting off). Returns the trajectory and its duration (s)."""
    wob_h, wob_x, wob_y = _smooth_noise(seed + 1, 0.5), _smooth_noise(seed + 2, 0.3), _smooth_noise(seed + 3, 0.3)

    def at(t: float) -> ProbePose:
        phase = 2 * math.pi * t / 6.0
        x = extent_mm * math.sin(phase) + 2.0 * wob_x(t)
        y = extent_mm * (2 * (t / duration_s) - 1) + 2.0 * wob_y(t)
        return ProbePose((x, y), height_mean_mm + height_sd_mm * wob_h(t))

    return at, duration_s


def _smooth_noise(seed: int, bandwidth_hz: float, n: int = 12) -> Callable[[float], float]:
    """Unit-variance smooth noise of time (sum of random sines below ``bandwidth_hz``)."""
    rng = np.random.default_rng(seed)
    f = rng.uniform(0.05, bandwidth_hz, n)
    ph = rng.uniform(0, 2 * math.pi, n)
    amp = math.sqrt(2.0 / n)
    return lambda t: float(amp * np.sin(2 * math.pi * f * t + ph).sum())


def scripted_session(path: str | Path, sample_id: str, trajectory: Trajectory, duration_s: float, *,
                     stage: str = "scan", line_id: str = "L1", seed: int = 0, state_hz: float = 100.0,
                     truth_hz: float = 30.0, cfg: SpectroConfig | None = None) -> list[Spectrum]:
    """Run the spectro service (sim backend, FakeBus) through a scripted probe motion and record
    the session to ``path``. ``stage == "manual"`` sets robot_io's hand-held mode, any other
    stage comes from a scripted servo status. Returns the spectra the service published."""
    path = Path(path)
    with tempfile.TemporaryDirectory() as cal_dir:
        base = cfg or SpectroConfig()
        scfg = replace(base, sim=replace(base.sim, seed=seed),
                       calibration=replace(base.calibration, dir=cal_dir, load_on_start=False),
                       recording=replace(base.recording, enabled=True, path=str(path)))
        keys = Keys()
        bus = FakeBus()
        svc = bootstrap(scfg, bus=bus, keys=keys)
        spectra_in = bus.subscribe(keys.spectrum, capacity=1_000_000)
        svc.start()
        svc.calibrate("dark")
        svc.calibrate("white")
        try:
            for msg in _script(sample_id, trajectory, duration_s, stage, line_id, state_hz, truth_hz):
                bus.publish(_key_of(keys, msg), msg)
                if isinstance(msg, RobotState):  # the last message of each tick
                    svc.poll_once(0.0)
        finally:
            svc.close()
    return [decode(rx.payload, Spectrum) for rx in spectra_in.drain()]


def _key_of(keys: Keys, msg: object) -> str:
    if isinstance(msg, RobotState):
        return keys.robot_state
    if isinstance(msg, SimTruth):
        return keys.sim_truth
    return keys.servo_status


def _script(sample_id: str, trajectory: Trajectory, duration_s: float, stage: str, line_id: str,
            state_hz: float, truth_hz: float) -> Iterator[RobotState | SimTruth | ServoStatus]:
    """Messages robot_io (sim) and servo would publish, in robot-time order."""
    dt_ns = int(round(1e9 / state_hz))
    truth_every = max(1, int(round(state_hz / truth_hz)))
    status_every = max(1, int(round(state_hz / 10.0)))
    mode = RobotMode.HANDHELD if stage == MANUAL_STAGE else RobotMode.SERVO
    for i in range(int(duration_s * state_hz) + 1):
        t_ns = i * dt_ns
        pose = trajectory(t_ns * 1e-9)
        xy_m = [pose.xy_mm[0] / 1000.0, pose.xy_mm[1] / 1000.0]
        tip = [0.5 + xy_m[0], xy_m[1], 0.10 + pose.height_mm / 1000.0]
        force = indentation_force_n(sample_id, pose.height_mm)
        if i % truth_every == 0:
            yield SimTruth(t_ns, i // truth_every, [0.0, 0.0], [0.0, 0.0], tip, tip, pose.height_mm, force,
                           pose.height_mm <= 0.0, sample_id, xy_m)
        if i % status_every == 0 and stage != MANUAL_STAGE:
            yield ServoStatus(t_ns, i // status_every, stage, line_id)
        yield RobotState(t_ns, i, [0.0] * 7, [0.0] * 7, tip, [0.0, 1.0, 0.0, 0.0], [0.0] * 3, [0.0] * 3, mode,
                         ext_force_n=force, sample_id=sample_id)
