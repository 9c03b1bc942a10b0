"""Soak: repeated scans for a long time (an hour by default) with a fault every few minutes.

``drs bench soak --duration-s 3600 [--fault-every-s 180] [--json FILE]`` (or
``python benchmarks/soak.py --duration-s ...``) launches the fault-test system
(:class:`drs_scan.faults.FaultSystem`: robot_io on the twin with cameras off, the oracle as
perception, servo, spectro, the recorder), then runs short lines back to back. Every
``fault_every_s`` of wall time the next fault of a fixed, seeded rotation is injected into the
running scan: SIGKILL or SIGSTOP of servo, perception or spectro, an e-stop, a 10 000-message
target flood, malformed payloads on every subscribed key. After each fault the system must come
back (the supervisor restarts what was killed, the e-stop is released) and the next line runs.

Reported (JSON):

- ``latency_ms``: per-hop latency, p50/p99/max, on the robot clock from message stamps and the
  client's arrival times (robot time at an arrival = the newest robot state received by then,
  so a 5 ms resolution): ``truth_to_features`` (truth exposure stamp → features at the client;
  includes the oracle's 40 ms), ``features_to_twist`` (a feature's arrival → the first twist
  computed from it, matched by ``Twist.source_stamp_ns``; ``features_to_twist_wall`` the same in
  wall time, µs resolution), ``twist_to_robot`` (the twist's arrival → robot_io reporting it
  accepted, ``RobotState.last_cmd_seq``), ``end_to_end`` (feature stamp → accepted twist).
  Faults are included: the maxima are the faults' (a paused servo answers 1 s late);
- ``memory``: RSS per service process: of the longest-lived pid, the RSS at start, after a
  warm-up and at the end, the growth (MB, MB/hour) and the growth over the second half of the
  samples (a step after one fault, e.g. the 10 000-message flood, versus a steady slope);
- ``unhandled_exceptions``: tracebacks in the service logs, restarts the soak did not cause,
  scenario errors (goal: 0), and ``violations`` of the fault outcomes (tip not stopped within
  150 ms, motion resuming by itself);
- ``scans``: lines run, done, aborted; ``faults``: every fault with what it measured.

Not part of CI (it is a benchmark): run it briefly to check it works.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from common.bus import QoS  # noqa: E402
from common.config import load_config, to_dict  # noqa: E402
from common.schemas import EStop, Features, Target, Twist  # noqa: E402
from drs_scan import faults  # noqa: E402
from drs_scan.faults import FaultError, FaultSystem, FaultSystemConfig, Series  # noqa: E402

log = logging.getLogger(__name__)

FAULTS = ("kill:servo", "kill:oracle", "stop:servo", "kill:spectro", "estop", "stop:oracle", "flood", "junk",
          "stop:spectro")
STOP_BOUND_MS = 150.0


@dataclass
class SoakConfig:
    """What the soak runs (``--set key=value``)."""

    duration_s: float = 3600.0
    fault_every_s: float = 180.0
    run_dir: str = "runs/soak"
    seed: int = 0
    faults: list[str] = field(default_factory=lambda: list(FAULTS))
    memory_every_s: float = 10.0
    memory_warmup_s: float = 60.0
    """Growth is measured from the first sample after this much wall time of a process's life
    (imports, caches and first allocations are not a leak)."""
    pause_s: float = 1.0
    """Robot time a SIGSTOP lasts."""
    system: FaultSystemConfig = field(default_factory=FaultSystemConfig)


def load_soak_config(overrides: list[str] | None = None) -> SoakConfig:
    """A :class:`SoakConfig` from ``key=value`` overrides."""
    return load_config(SoakConfig, None, overrides or [])


def rss_mb(pid: int) -> float | None:
    """Resident set size of a process (MB), None if it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def percentiles(values: list[float]) -> dict[str, float | int | None]:
    """p50, p99, max and count of a list of milliseconds."""
    if not values:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    arr = np.asarray(values, float)
    return {"n": int(arr.size), "p50": round(float(np.percentile(arr, 50)), 2),
            "p99": round(float(np.percentile(arr, 99)), 2), "max": round(float(arr.max()), 2)}


class Soak:
    """The soak loop (see the module docstring)."""

    def __init__(self, cfg: SoakConfig) -> None:
        self.cfg = cfg
        self.cfg.system.run_dir = cfg.run_dir
        self.fs = FaultSystem(cfg.system)
        self.rng = np.random.default_rng(cfg.seed)
        self.fault_log: list[dict[str, Any]] = []
        self.scans = {"lines": 0, "done": 0, "aborted": 0}
        self.memory: dict[str, dict[int, list[tuple[float, float]]]] = {}
        self.expected_restarts: dict[str, int] = {}
        self.errors: list[str] = []
        self.violations: list[str] = []
        self._t0 = 0.0
        self._last_memory = -1e9
        self.hops: dict[str, list[float]] = {"truth_to_features": [], "features_to_twist": [],
                                             "features_to_twist_wall": [], "twist_to_robot": [], "end_to_end": []}

    # ------------------------------------------------------------------ measurements

    def sample_memory(self) -> None:
        now = time.monotonic() - self._t0
        if now - self._last_memory < self.cfg.memory_every_s:
            return
        self._last_memory = now
        for service in self.fs.cfg.services:
            try:
                pid = self.fs.pid(service)
            except FaultError:
                continue
            mb = rss_mb(pid)
            if mb is not None:
                self.memory.setdefault(service, {}).setdefault(pid, []).append((now, mb))

    def memory_report(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for service, pids in self.memory.items():
            longest = max(pids.values(), key=lambda s: s[-1][0] - s[0][0])
            warm = [p for p in longest if p[0] - longest[0][0] >= self.cfg.memory_warmup_s] or longest[-1:]
            span_h = (warm[-1][0] - warm[0][0]) / 3600.0
            growth = warm[-1][1] - warm[0][1]
            half = warm[len(warm) // 2:]
            out[service] = {"pids": len(pids), "start_mb": round(longest[0][1], 1),
                            "growth_second_half_mb": round(half[-1][1] - half[0][1], 1),
                            "after_warmup_mb": round(warm[0][1], 1), "last_mb": round(warm[-1][1], 1),
                            "growth_mb": round(growth, 1), "span_s": round(span_h * 3600.0, 1),
                            "growth_mb_per_h": round(growth / span_h, 1) if span_h > 0 else None}
        return out

    # ------------------------------------------------------------------ scans and faults

    def scan(self, fault: str | None) -> None:
        fs = self.fs
        fs.ensure_running()
        fs.recover()
        line = fs.start_line()
        self.scans["lines"] += 1
        record: dict[str, Any] = {"fault": fault, "t_s": round(time.monotonic() - self._t0, 1)}
        if fault is not None:
            mid = fs.mid_scan(line)
            record.update(self.inject(fault, line, mid.stamp_ns))
            self.fault_log.append(record)
        if fault == "kill:servo":  # the restarted servo never knew the line: it ends here
            self.scans["aborted"] += 1
            return
        end = fs.wait_stage(line, ["done", "aborted"], 120.0)
        self.scans["done" if end.stage == "done" else "aborted"] += 1

    def inject(self, fault: str, line: str, mid_ns: int) -> dict[str, Any]:
        fs = self.fs
        kind, _, service = fault.partition(":")
        out: dict[str, Any] = {}
        if kind == "kill":
            pid = fs.signal(service, signal.SIGKILL)
            self.expected_restarts[service] = self.expected_restarts.get(service, 0) + 1
            if service == "servo":
                fs.trace.wait_robot_time(mid_ns + 600_000_000, 60.0)
                out["stop_after_last_command_ms"] = self._stop_after_last_command(mid_ns)
            fs.wait_restarted(service, pid)
        elif kind == "stop":
            fs.signal(service, signal.SIGSTOP)
            try:
                fs.trace.wait_robot_time(mid_ns + int(self.cfg.pause_s * 1e9), 60.0)
                if service == "servo":
                    out["stop_after_last_command_ms"] = self._stop_after_last_command(mid_ns)
            finally:
                fs.signal(service, signal.SIGCONT)
        elif kind == "estop":
            fs.bus.publish(fs.keys.estop, EStop(engage=True, reason="soak", source="soak"), QoS.CONTROL)
            latched = fs.trace.wait(lambda s: s.estop, 30.0, "e-stop latched")
            fs.trace.wait_robot_time(latched.stamp_ns + 300_000_000, 60.0)
            stopped = fs.trace.stopped_at_ns(latched.stamp_ns)
            out["stop_after_latch_ms"] = None if stopped is None else (stopped - latched.stamp_ns) / 1e6
            quiet = faults.quiet_metrics(fs, fs.trace.now_ns, 1.0)
            out["moved_mm_while_estopped"] = quiet["moved_mm"]
            if quiet["moved_mm"] > 0.05:
                self.violations.append(f"{fault}: moved {quiet['moved_mm']:.2f} mm under e-stop")
        elif kind == "flood":
            flood = (Target([300.0 + i % 50, 240.0], [360.0, 240.0], 5.0, f"soak-flood-{i}") for i in range(10_000))
            out["sent"] = faults.flood(fs.bus, fs.keys.target, flood)
        elif kind == "junk":
            fs.bus.publish(fs.keys.estop, EStop(engage=True, reason="soak junk"), QoS.CONTROL)
            fs.trace.wait(lambda s: s.estop, 30.0, "e-stop latched")
            sent = 0
            for svc in ("robot_io", "servo", "spectro", "oracle", "recorder"):
                rep = faults.send_junk(fs.bus, fs.keys, svc, count=50, seed=int(self.rng.integers(1 << 30)))
                sent += sum(rep["sent"].values())
                if rep["unanswered"]:
                    self.violations.append(f"junk: unanswered queries {rep['unanswered']}")
            out["sent"] = sent
            fs.recover()
            if not fs.client.spectro("status")["calibrated"]:
                fs.calibrate()
        else:
            raise FaultError(f"unknown soak fault {fault!r}")
        bound = out.get("stop_after_last_command_ms")
        if bound is not None and bound > STOP_BOUND_MS:
            self.violations.append(f"{fault}: tip stopped {bound:.0f} ms after the last command")
        return out

    def _stop_after_last_command(self, mid_ns: int) -> float | None:
        t_cmd = self.fs.trace.last_command_ns(after_ns=mid_ns)
        stopped = self.fs.trace.stopped_at_ns(t_cmd) if t_cmd is not None else None
        return None if stopped is None or t_cmd is None else (stopped - t_cmd) / 1e6

    # ------------------------------------------------------------------ latency

    def collect_latency(self, features: Series, twists: Series) -> None:
        """Add the hops of what arrived since the last call (then forget those messages)."""
        features.pump()
        twists.pump()
        states = self.fs.trace.samples
        if not states:
            return
        walls = np.array([s.wall_ns for s in states])
        stamps = np.array([s.stamp_ns for s in states])
        seqs = np.array([s.last_cmd_seq for s in states])

        def robot_at(wall: int) -> int | None:
            i = int(np.searchsorted(walls, wall, side="right"))
            return int(stamps[i - 1]) if i > 0 else None

        feat_arrival: dict[int, int] = {}
        feat_wall: dict[int, int] = {}
        for f, wall in zip(features.items, features.arrivals, strict=True):
            now = robot_at(wall)
            if now is not None and 0 <= now - f.stamp_ns < 5e9:
                self.hops["truth_to_features"].append((now - f.stamp_ns) / 1e6)
                feat_arrival[f.stamp_ns] = now
                feat_wall[f.stamp_ns] = wall
        seen: set[int] = set()
        for tw, wall in zip(twists.items, twists.arrivals, strict=True):
            if tw.source_stamp_ns in seen:  # a held command repeated: not a new computation
                continue
            seen.add(tw.source_stamp_ns)
            now, f_now = robot_at(wall), feat_arrival.get(tw.source_stamp_ns)
            if now is None or f_now is None or not 0 <= now - f_now < 5e9:
                continue
            self.hops["features_to_twist"].append((now - f_now) / 1e6)
            self.hops["features_to_twist_wall"].append((wall - feat_wall[tw.source_stamp_ns]) / 1e6)
            start = int(np.searchsorted(stamps, tw.stamp_ns))
            hit = np.nonzero(seqs[start:start + 40] == tw.seq)[0]
            if hit.size:
                accepted = int(stamps[start + hit[0]])
                self.hops["twist_to_robot"].append(max(0, accepted - now) / 1e6)
                self.hops["end_to_end"].append((accepted - tw.source_stamp_ns) / 1e6)
        for series in (features, twists):
            series.items.clear()
            series.arrivals.clear()

    # ------------------------------------------------------------------ run

    def run(self) -> dict[str, Any]:
        fs = self.fs
        self._t0 = time.monotonic()
        fs.up()
        rotation = list(self.rng.permutation(self.cfg.faults))
        features = Series(fs.bus.subscribe(fs.keys.features, capacity=2_000_000), Features)
        twists = Series(fs.bus.subscribe(fs.keys.twist, capacity=2_000_000), Twist)
        start_pids = {s: fs.pid(s) for s in fs.cfg.services}
        last_fault = time.monotonic()
        n_fault = 0
        try:
            while time.monotonic() - self._t0 < self.cfg.duration_s:
                self.sample_memory()
                fault = None
                if time.monotonic() - last_fault >= self.cfg.fault_every_s:
                    fault = str(rotation[n_fault % len(rotation)])
                    n_fault += 1
                    last_fault = time.monotonic()
                try:
                    self.scan(fault)
                except FaultError as exc:
                    log.error("soak step failed (%s): %s", fault or "scan", exc)
                    self.errors.append(f"{fault or 'scan'}: {exc}")
                self.collect_latency(features, twists)
                fs.spectra.items.clear()
                fs.spectra.arrivals.clear()
                self._trim()
            latency = {name: percentiles(v) for name, v in self.hops.items()}
            restarts = self._unexpected_restarts(start_pids)
            logs = faults.unhandled_exceptions(fs.log_dir)
        finally:
            fs.down()
        wall = time.monotonic() - self._t0
        unhandled = {"log_tracebacks": logs, "unexpected_restarts": restarts, "scenario_errors": self.errors}
        total = sum(logs.values()) + sum(restarts.values()) + len(self.errors)
        return {"benchmark": "soak", "config": to_dict(self.cfg), "wall_s": round(wall, 1), "scans": self.scans,
                "faults": self.fault_log, "latency_ms": latency, "memory": self.memory_report(),
                "unhandled_exceptions": unhandled, "unhandled_exceptions_total": total,
                "violations": self.violations}

    def _trim(self) -> None:
        """Keep the client's memory flat over an hour: states older than 2 minutes of robot time go."""
        trace = self.fs.trace
        if trace.samples and trace.samples[-1].stamp_ns - trace.samples[0].stamp_ns > 240e9:
            keep_from = trace.samples[-1].stamp_ns - 60e9
            trace.samples = [s for s in trace.samples if s.stamp_ns >= keep_from]
        self.fs.status.items = self.fs.status.items[-5000:]
        self.fs.status.arrivals = self.fs.status.arrivals[-5000:]

    def _unexpected_restarts(self, start_pids: dict[str, int]) -> dict[str, int]:
        """Restarts per service beyond the ones the soak's kills caused (from supervisord's log)."""
        text = (self.fs.log_dir / "supervisord.log").read_text(errors="replace") if \
            (self.fs.log_dir / "supervisord.log").exists() else ""
        out = {}
        for service in start_pids:
            exits = text.count(f"exited: {service} ")
            out[service] = max(0, exits - self.expected_restarts.get(service, 0))
        return out


def quiet_client_decoder() -> None:
    """The soak's client reads back the junk it sends itself: do not log each one."""
    logging.getLogger(faults.CLIENT_LOG).setLevel(logging.ERROR)


def run_soak(cfg: SoakConfig) -> dict[str, Any]:
    """Run the soak; the JSON-able result (module docstring)."""
    quiet_client_decoder()
    return Soak(cfg).run()


def main(argv: list[str] | None = None) -> int:
    """``python benchmarks/soak.py --duration-s S [--fault-every-s F] [--json FILE]``."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration-s", type=float, default=3600.0)
    p.add_argument("--fault-every-s", type=float, default=180.0)
    p.add_argument("--run-dir", default="runs/soak")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None)
    p.add_argument("--set", action="append", default=[])
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    quiet_client_decoder()
    cfg = load_soak_config(args.set)
    cfg.duration_s, cfg.fault_every_s, cfg.run_dir, cfg.seed = args.duration_s, args.fault_every_s, args.run_dir, \
        args.seed
    result = run_soak(cfg)
    text = json.dumps(result, indent=2, sort_keys=True)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0 if result["unhandled_exceptions_total"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
