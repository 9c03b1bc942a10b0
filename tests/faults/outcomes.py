"""What the system-level fault tests share: bounds, the ``ready`` fixture body, measurement
recording (``record_property`` plus a module-level store for dependent xfail checks) and the
outcome assertions, all on the robot clock."""

from __future__ import annotations

from drs_scan import faults
from drs_scan.faults import FaultSystem, StateTrace

MS = 1_000_000
S = 1_000_000_000
STOP_BOUND_MS = 150.0  # the tip below 0.1 mm/s after the last valid command
ESTOP_BOUND_MS = 100.0  # e-stop published -> latched in robot state: it must beat robot_io's 100 ms watchdog
HOLD_BOUND_MS = 300.0  # servo's hold (hold_after_s = 0.2 s) + its held-command period + scheduling
QUIET_S = 2.0  # robot time watched for motion resuming by itself
MEASURED: dict[str, dict[str, float]] = {}


def make_ready(fs: FaultSystem) -> FaultSystem:
    """The system back to a clean idle state before a fault (every program running)."""
    fs.ensure_running()
    fs.recover()
    fs.wait_idle()
    return fs


def record(request, record_property, **values: float | None) -> None:
    """Attach measurements to the test report and keep them for dependent checks."""
    MEASURED.setdefault(request.node.name, {}).update({k: v for k, v in values.items() if v is not None})
    for k, v in values.items():
        record_property(k, v)


def stop_latency_ms(trace: StateTrace, t_cmd_ns: int, until_ns: int | None = None) -> float:
    """Robot time from ``t_cmd_ns`` to the tip staying below 0.1 mm/s (up to ``until_ns``, e.g.
    a retract that follows; fails if it never does)."""
    stopped = trace.stopped_at_ns(t_cmd_ns, until_ns)
    assert stopped is not None, "the tip never stopped"
    return (stopped - t_cmd_ns) / MS


SETTLE_MS = 300.0  # servo ends a retract by falling silent: robot_io's watchdog (100 ms) ends the motion


def assert_quiet(fs: FaultSystem, t0_ns: int, what: str, seconds: float = QUIET_S) -> None:
    """No motion for ``seconds`` of robot time from ``SETTLE_MS`` after ``t0_ns``: nothing
    resumed by itself (the settle skips the tail of a retract that just ended)."""
    q = faults.quiet_metrics(fs, t0_ns + int(SETTLE_MS * MS), seconds)
    assert q["max_speed_mm_s"] < 0.1 and q["moved_mm"] < 0.05, \
        f"motion resumed by itself after {what}: {q['max_speed_mm_s']:.2f} mm/s, moved {q['moved_mm']:.3f} mm"
