"""Oracle perception: a **test and evaluation tool** that stands in for perception on the twin.

It is not part of perception or servo (neither imports it; servo still never reads truth). It
subscribes to simulation truth (``keys.sim_truth``, :class:`~common.schemas.SimTruth`) and
publishes, on perception's own keys, what a good perception would give:

- :class:`~common.schemas.Features` on ``keys.features``: tip and light-centre pixels (scene
  camera) with Gaussian noise (``pixel_noise_px`` per coordinate) and optional constant biases;
- :class:`~common.schemas.Height` on ``keys.height``: contact height (mm, 0 = contact plane,
  negative = pressed in) with Gaussian noise (``height_noise_mm``) and an optional bias;

at ``rate_hz`` of robot time, **stamped with the truth stamp** (the "exposure" time) and released
``latency_s`` of robot time later (the robot clock is the newest stamp seen on
``keys.robot_state`` and on truth). Drop-outs: each published frame starts, with probability
``*_dropout_prob``, a drop-out of ``dropout_s`` robot time during which that output is
published invalid, carrying its last estimate (as perception does). A height above
``height_max_mm`` is reported invalid (the range of a trained estimator).

A restart of the robot clock (robot_io ``reset``: a truth or state stamp more than
``clock_jump_s`` behind the newest) drops every pending output.

Run: ``python -m drs_scan.oracle [--set pixel_noise_px=0.5 ...]`` or ``drs oracle ...``;
in tests ``bootstrap(cfg, bus=FakeBus())`` and :meth:`Oracle.spin_once`.
"""

from __future__ import annotations

import collections
import logging
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from common.bus import Bus, BusConfig, QoS, open_bus
from common.clock import s_to_ns
from common.codec import DecodeCounter
from common.keys import Keys
from common.rate import StampRate
from common.schemas import Features, Height, RobotState, SimTruth
from common.service import service_main, stop_event_on_signals

log = logging.getLogger(__name__)


@dataclass
class OracleConfig:
    """Noise, latency and drop-outs of the oracle (robot time; pixels of the scene camera)."""

    rate_hz: float = 30.0
    """Publication rate of features and height (robot time); truth arrives at robot_io's truth_hz."""
    latency_s: float = 0.04
    """Robot time from the truth stamp to publication (perception's processing delay)."""
    pixel_noise_px: float = 0.5
    """Standard deviation of the Gaussian noise on each pixel coordinate (tip and light)."""
    height_noise_mm: float = 0.05
    """Standard deviation of the Gaussian noise on the contact height."""
    tip_bias_px: list[float] = field(default_factory=lambda: [0.0, 0.0])
    """Constant (u, v) offset of the tip pixel (a biased detector; ablations)."""
    light_bias_px: list[float] = field(default_factory=lambda: [0.0, 0.0])
    """Constant (u, v) offset of the light-centre pixel."""
    height_bias_mm: float = 0.0
    """Constant offset of the contact height."""
    tip_dropout_prob: float = 0.0
    """Per published frame: probability that a tip drop-out starts."""
    light_dropout_prob: float = 0.0
    """Per published frame: probability that a light-centre drop-out starts (the seed's failure)."""
    height_dropout_prob: float = 0.0
    """Per published frame: probability that a height drop-out starts."""
    dropout_s: float = 0.1
    """Length of one drop-out (robot time)."""
    height_max_mm: float = 100.0
    """Heights above this are published invalid (outside the estimator's range)."""
    clock_jump_s: float = 1.0
    """A stamp this far behind the newest one is a robot clock restart (robot_io reset)."""
    seed: int = 0
    """Seed of the noise and drop-out generator."""
    poll_s: float = 0.005
    """Wall-time wait for new robot state between passes (pacing only)."""


@dataclass
class _Dropout:
    """One output's drop-out state: invalid until ``until_ns`` (robot time)."""

    prob: float
    until_ns: int = -1

    def active(self, stamp_ns: int, rng: np.random.Generator, length_ns: int) -> bool:
        if stamp_ns < self.until_ns:
            return True
        if self.prob > 0 and rng.random() < self.prob:
            self.until_ns = stamp_ns + length_ns
            return True
        return False


class Oracle:
    """Truth in, perception-like outputs out (see the module docstring). Call :meth:`spin_once`
    repeatedly (or :meth:`run`); every decision is on the robot clock."""

    def __init__(self, cfg: OracleConfig, bus: Bus, keys: Keys) -> None:
        self.cfg = cfg
        self.bus = bus
        self.keys = keys
        self.rng = np.random.default_rng(cfg.seed)
        self.decoder = DecodeCounter(log)
        self.truth = bus.subscribe(keys.sim_truth, capacity=256)
        self.states = bus.subscribe(keys.robot_state, capacity=256)
        self.token = bus.declare_token(keys.alive("oracle"))
        self.now_ns: int | None = None
        self.pending: collections.deque[tuple[int, Features, Height]] = collections.deque()
        self.published = 0
        self.restarts = 0
        self._rate = StampRate(cfg.rate_hz)
        self._seq = 0
        self._dropouts = {name: _Dropout(p) for name, p in (
            ("tip", cfg.tip_dropout_prob), ("light", cfg.light_dropout_prob), ("height", cfg.height_dropout_prob))}
        self._last: dict[str, list[float]] = {"tip": [0.0, 0.0], "light": [0.0, 0.0], "height": [0.0]}

    # ------------------------------------------------------------------ clock

    def _observe_stamp(self, stamp_ns: int) -> None:
        """Advance the robot clock; a large backwards jump is a restart (pending outputs dropped)."""
        if self.now_ns is not None and stamp_ns < self.now_ns - s_to_ns(self.cfg.clock_jump_s):
            log.warning("robot clock restarted (%d -> %d ns): %d pending outputs dropped",
                        self.now_ns, stamp_ns, len(self.pending))
            self.pending.clear()
            self._rate = StampRate(self.cfg.rate_hz)
            self.restarts += 1
            self.now_ns = stamp_ns
        elif self.now_ns is None or stamp_ns > self.now_ns:
            self.now_ns = stamp_ns

    # ------------------------------------------------------------------ outputs

    def _noisy(self, values: Sequence[float], sigma: float, bias: Sequence[float]) -> list[float]:
        arr = np.asarray(values, float) + np.asarray(bias, float)
        if sigma > 0:
            arr = arr + self.rng.normal(0.0, sigma, arr.shape)
        return [float(x) for x in arr]

    def _valid(self, name: str, stamp_ns: int, values: list[float]) -> tuple[list[float], bool]:
        """(values to publish, validity): a dropped output carries its last estimate."""
        dropped = self._dropouts[name].active(stamp_ns, self.rng, s_to_ns(self.cfg.dropout_s))
        if dropped:
            return self._last[name], False
        self._last[name] = values
        return values, True

    def outputs_for(self, t: SimTruth) -> tuple[Features, Height]:
        """The Features and Height that perception would publish for truth ``t`` (noise drawn)."""
        c = self.cfg
        stamp = t.stamp_ns
        tip, tip_ok = self._valid("tip", stamp, self._noisy(t.tip_px, c.pixel_noise_px, c.tip_bias_px))
        light, light_ok = self._valid("light", stamp, self._noisy(t.light_px, c.pixel_noise_px, c.light_bias_px))
        h = float(self._noisy([t.contact_height_mm], c.height_noise_mm, [c.height_bias_mm])[0])
        (h_out,), h_ok = self._valid("height", stamp, [h])
        h_ok = h_ok and np.isfinite(h_out) and t.contact_height_mm <= c.height_max_mm
        var = c.pixel_noise_px**2
        cov = [var, 0.0, 0.0, var]
        feat = Features(stamp_ns=stamp, seq=self._seq, tip_px=tip, light_px=light, tip_cov_px2=cov,
                        light_cov_px2=list(cov), tip_valid=tip_ok, light_valid=light_ok,
                        tip_conf=1.0 if tip_ok else 0.0)
        height = Height(stamp_ns=stamp, seq=self._seq, height_mm=float(h_out) if np.isfinite(h_out) else 0.0,
                        sigma_mm=c.height_noise_mm, valid=bool(h_ok))
        self._seq += 1
        return feat, height

    def _on_truth(self, t: SimTruth) -> None:
        self._observe_stamp(t.stamp_ns)
        if not self._rate.due(t.stamp_ns):
            return
        if not (_finite(t.tip_px) and _finite(t.light_px)):
            self.decoder.reject(self.keys.sim_truth, "non-finite truth pixels")
            return
        feat, height = self.outputs_for(t)
        self.pending.append((t.stamp_ns + s_to_ns(self.cfg.latency_s), feat, height))

    def _release(self) -> None:
        now = self.now_ns
        while self.pending and now is not None and self.pending[0][0] <= now:
            _, feat, height = self.pending.popleft()
            self.bus.publish(self.keys.features, feat, QoS.DATA)
            self.bus.publish(self.keys.height, height, QoS.DATA)
            self.published += 1

    # ------------------------------------------------------------------ loop

    def spin_once(self, timeout_s: float = 0.0) -> None:
        """Wait up to ``timeout_s`` (wall) for robot state, take every input that arrived and
        publish what is due on the robot clock."""
        first = self.states.recv(timeout_s) if timeout_s > 0 else self.states.try_recv()
        for item in ([first] if first is not None else []) + self.states.drain():
            rs = self.decoder.decode(item.key, item.payload, RobotState)
            if rs is not None:
                self._observe_stamp(rs.stamp_ns)
        for item in self.truth.drain():
            t = self.decoder.decode(item.key, item.payload, SimTruth)
            if t is not None:
                self._on_truth(t)
        self._release()

    def run(self, stop: threading.Event) -> None:
        """Serve until ``stop`` is set."""
        while not stop.is_set():
            self.spin_once(self.cfg.poll_s)

    def close(self) -> None:
        """Close the inboxes (the bus belongs to the caller)."""
        self.truth.close()
        self.states.close()


def _finite(values: Sequence[float]) -> bool:
    return len(values) == 2 and all(np.isfinite(v) for v in values)


def bootstrap(cfg: OracleConfig, *, bus: Bus, keys: Keys | None = None) -> Oracle:
    """The oracle on ``bus`` (tests pass a FakeBus)."""
    return Oracle(cfg, bus, keys or Keys())


def run(cfg: OracleConfig, bus_cfg: BusConfig) -> int:
    """The process: open the bus, serve until SIGINT/SIGTERM, close cleanly."""
    stop = stop_event_on_signals()
    with open_bus(bus_cfg) as bus:
        oracle = bootstrap(cfg, bus=bus, keys=Keys(bus_cfg.key_prefix))
        log.info("oracle perception running: %.1f Hz, latency %.0f ms, noise %.2f px / %.3f mm",
                 cfg.rate_hz, cfg.latency_s * 1e3, cfg.pixel_noise_px, cfg.height_noise_mm)
        try:
            oracle.run(stop)
        finally:
            oracle.close()
    log.info("oracle stopped after %d outputs", oracle.published)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m drs_scan.oracle``: ``--set key=value``, ``--connect``, ``--listen`` as every service."""
    return service_main("oracle", OracleConfig, run, argv)


if __name__ == "__main__":
    sys.exit(main())
