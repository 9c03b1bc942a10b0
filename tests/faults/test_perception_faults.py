"""Killing and pausing perception on an active line: the **real perception service** (the trained
networks of ``models/perception``) on robot_io's rendered cameras, servo, under supervisord.

robot_io renders both cameras, so the twin runs at real-time factor 0.5 or below (everything
measured is robot time). Each test starts a 12 mm line, waits until servo has been commanding the
arm on perception's outputs for 0.5 s (approach or scan), then SIGKILLs or SIGSTOPs perception and
measures on the robot clock: servo's hold (zero twist) after the last fresh
feature, the tip stopping, servo's abort and retract, the supervisor's restart, and that nothing
moves afterwards. Skipped when the trained weights are missing.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator
from pathlib import Path

import pytest

from common.keys import Keys
from common.schemas import Features
from drs_scan import faults
from drs_scan.faults import FaultSystem, FaultSystemConfig

from .outcomes import HOLD_BOUND_MS, MEASURED, STOP_BOUND_MS, S, assert_quiet, make_ready, record

MODELS = Path(__file__).resolve().parents[2] / "models" / "perception"
HAVE_WEIGHTS = all((MODELS / f"{k}.pt").exists() for k in ("tip", "light", "height"))
pytestmark = [pytest.mark.integration, pytest.mark.faults,
              pytest.mark.skipif(not HAVE_WEIGHTS, reason=f"no trained perception weights in {MODELS}")]
KEYS = Keys()


@pytest.fixture(scope="module")
def fs(tmp_path_factory) -> Iterator[FaultSystem]:
    cfg = FaultSystemConfig(run_dir=str(tmp_path_factory.mktemp("perception_faults") / "run"),
                            services=["robot_io", "perception", "servo"], cameras=True, real_time_factor=0.5)
    with FaultSystem(cfg) as system:
        yield system


@pytest.fixture
def ready(fs) -> FaultSystem:
    return make_ready(fs)


def active(fs: FaultSystem, line: str, commanding_s: float = 0.5) -> faults.StateSample:
    """Wait until servo has been commanding the arm on perception's outputs for ``commanding_s``
    of robot time (approach or scan: the fault hits an active line either way; whether the
    trained networks get the approach to settle is not what is tested here)."""
    start = fs.wait_stage(line, ["approach", "scan"], 60.0)
    t0 = start.stamp_ns + int(commanding_s * S)
    return fs.trace.wait(lambda s: s.stamp_ns >= t0 and s.commanding, 120.0, f"servo commanding {line}")


def _perception_loss(fs: FaultSystem, sig: int, pause_s: float, attempts: int = 3) -> dict[str, float]:
    """Kill or pause perception on an active line; measure hold, stop, abort and retract (robot
    time from the last fresh perception output, :func:`drs_scan.faults.loss_metrics`).

    The trained networks are not perfect: servo may end a line for a reason of its own (e.g. a
    bad height estimate, "pressed in ...") before the loss takes effect. Such an attempt measures
    nothing about the fault and is repeated (``attempts`` in all; a SIGKILLed perception is
    waited for first)."""
    for attempt in range(attempts):
        features = faults.Series(fs.bus.subscribe(KEYS.features, capacity=10_000), Features)
        line = fs.start_line()
        mid = active(fs, line)
        name = fs.perception
        pid = fs.signal(name, sig)
        try:
            end = fs.wait_stage(line, ["aborted", "done"], 60.0)
            if sig == signal.SIGSTOP:
                fs.trace.wait_robot_time(mid.stamp_ns + int(pause_s * S), 60.0)
        finally:
            if sig == signal.SIGSTOP:
                fs.signal(name, signal.SIGCONT)
        features.pump()
        features.inbox.close()
        if end.stage == "aborted" and "lost" in end.reason:
            m = faults.loss_metrics(fs, line, features, mid.stamp_ns - S)
            m.pop("t_lost_ns")
            m["commanding_runs_ms"] = str(m["commanding_runs_ms"])
            m["pid"] = pid
            m["attempt"] = attempt + 1
            return m
        if sig == signal.SIGKILL:
            fs.wait_restarted(name, pid)
        make_ready(fs)
    pytest.fail(f"servo ended every line for another reason before the loss took effect (last: {end.reason})")


def test_sigkill_perception_mid_scan(ready, request, record_property):
    fs = ready
    pid = fs.pid(fs.perception)
    m = _perception_loss(fs, signal.SIGKILL, 0.0)
    assert m["hold_after_lost_ms"] <= HOLD_BOUND_MS
    assert m["stop_after_hold_ms"] <= STOP_BOUND_MS
    assert m["retract_mm"] >= 15.0
    new_pid = fs.wait_restarted(fs.perception, pid)
    assert fs.servo_stage().stage == "aborted"
    assert_quiet(fs, fs.trace.now_ns, "perception restarted")
    record(request, record_property, **m, new_pid=new_pid)


def test_perception_loss_aborts_and_retracts_within_half_a_second():
    measured = MEASURED.get("test_sigkill_perception_mid_scan")
    if not measured:
        pytest.skip("needs test_sigkill_perception_mid_scan's measurement")
    assert measured["abort_retract_after_lost_ms"] <= 500.0


def test_sigstop_perception_mid_scan_then_sigcont(ready, request, record_property):
    fs = ready
    m = _perception_loss(fs, signal.SIGSTOP, 1.5)
    assert m["hold_after_lost_ms"] <= HOLD_BOUND_MS and m["stop_after_hold_ms"] <= STOP_BOUND_MS
    assert fs.servo_stage().stage == "aborted"
    assert_quiet(fs, fs.trace.now_ns, "perception resumed from SIGSTOP")
    record(request, record_property, **m)


