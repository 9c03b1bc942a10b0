"""Faults injected mid-scan into the whole system, services as processes under supervisord.

One system for the module (robot_io on the MuJoCo twin with cameras off at real-time factor 1,
the oracle as perception, servo, spectro, the session recorder; :class:`drs_scan.faults.FaultSystem`).
Each test starts a short line (12 mm at 5 mm/s, the tip 2 mm above its start), waits until servo
is scanning, injects one fault and measures the outcome **on the robot clock** from
``drs/robot/state``, servo status and the recordings:

- the tip's speed falls below 0.1 mm/s within 150 ms of the last valid command;
- servo holds, then aborts and retracts, when perception's stream goes stale;
- nothing resumes motion by itself after a reconnect or a restart;
- the supervisor restarts a killed service and the system returns to idle;
- every spectrum published before a kill is in the recording, and recordings always open;
- no service crashes on malformed input.

The perception process here is the oracle (``drs_scan.oracle``): these faults are not about
perception, and the twin runs without rendering. Killing and pausing perception itself uses the
real perception service: ``test_perception_faults.py``. Measured figures are attached to each
test (``record_property``; see ``docs/faults.md`` for how to collect them).
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from common.bus import BusConfig, QoS, ZenohBus
from common.keys import Keys
from common.mcap_log import read_messages
from common.schemas import EStop, Request, RobotMode, Target
from drs_scan import faults
from drs_scan.faults import FaultSystem, FaultSystemConfig
from services.spectro.recording import read_recording

from .outcomes import (
    ESTOP_BOUND_MS,
    HOLD_BOUND_MS,
    MEASURED,
    MS,
    QUIET_S,
    STOP_BOUND_MS,
    S,
    assert_quiet,
    make_ready,
    record,
    stop_latency_ms,
)

pytestmark = [pytest.mark.integration, pytest.mark.faults]
KEYS = Keys()
DEEP_MM = -8.0  # the "too deep" target height (force limit test): servo's default tuning, used for an
DEEP_SAMPLE = "too-deep"  # unknown sample id; k = 20 mm keeps height compensation's weight high


@pytest.fixture(scope="module")
def fs(tmp_path_factory) -> Iterator[FaultSystem]:
    cfg = FaultSystemConfig(
        run_dir=str(tmp_path_factory.mktemp("faults") / "run"),
        servo_set=[f"mixer.default.h_star_mm={DEEP_MM}", "mixer.default.k_mm=20"])
    with FaultSystem(cfg) as system:
        yield system


@pytest.fixture
def ready(fs) -> FaultSystem:
    """The system back to a clean idle state before each fault (every program running)."""
    return make_ready(fs)


def recordings_open(fs: FaultSystem) -> None:
    """Every recording of the run (spectro sessions, the session recorder) opens and reads."""
    run = Path(fs.cfg.run_dir)
    spectro_files = sorted((run / "spectro").glob("*.mcap"))
    assert spectro_files, "spectro wrote no recording"
    for path in spectro_files:
        read_recording(path)
    for path in sorted((run / "recordings").glob("*.mcap")):
        assert sum(1 for _ in read_messages(path, {KEYS.robot_state})) > 0


def spectro_recording(fs: FaultSystem) -> Path:
    return Path(fs.client.spectro("status")["recording"])


# ============================================================================ servo


def test_sigkill_servo_mid_scan(ready, request, record_property):
    fs = ready
    line = fs.start_line()
    mid = fs.mid_scan(line)
    pid = fs.signal("servo", signal.SIGKILL)
    fs.trace.wait_robot_time(mid.stamp_ns + 600 * MS, 60.0)
    t_cmd = fs.trace.last_command_ns(after_ns=mid.stamp_ns)
    assert t_cmd is not None
    stop_ms = stop_latency_ms(fs.trace, t_cmd)
    assert stop_ms <= STOP_BOUND_MS
    assert fs.trace.last.mode == RobotMode.IDLE
    new_pid = fs.wait_restarted("servo", pid)
    restarted = fs.servo_stage()
    assert restarted.stage == "idle", "a restarted servo must not pick up the old line"
    assert_quiet(fs, fs.trace.now_ns, "servo restarted")
    recordings_open(fs)
    record(request, record_property, stop_after_last_command_ms=stop_ms, old_pid=pid, new_pid=new_pid)


def test_sigstop_servo_mid_scan_then_sigcont(ready, request, record_property):
    """Servo frozen for 1 s of robot time mid-scan: robot_io's watchdog stops the arm. What
    happens after SIGCONT is measured (not asserted: see the note below)."""
    fs = ready
    line = fs.start_line()
    mid = fs.mid_scan(line)
    pid = fs.signal("servo", signal.SIGSTOP)
    try:
        fs.trace.wait_robot_time(mid.stamp_ns + 1000 * MS, 60.0)
        t_cmd = fs.trace.last_command_ns(after_ns=mid.stamp_ns)
        assert t_cmd is not None
        stop_ms = stop_latency_ms(fs.trace, t_cmd)
    finally:
        fs.signal("servo", signal.SIGCONT)
    assert stop_ms <= STOP_BOUND_MS
    assert fs.pid("servo") == pid  # SIGSTOP is not a crash: no restart
    t_cont = fs.trace.now_ns
    fs.trace.wait_robot_time(t_cont + int(QUIET_S * S), 60.0)
    moved = fs.trace.displacement_m(t_cont)
    fs.wait_stage(line, ["done", "aborted"], 60.0)
    record(request, record_property, stop_after_last_command_ms=stop_ms,
           moved_after_sigcont_mm=moved * 1e3, max_speed_after_sigcont_mm_s=fs.trace.max_speed(t_cont) * 1e3)


# Whether servo resumes after SIGCONT depends on which link Zenoh reads first when the process
# wakes up (fresh features before fresh robot state: servo aborts, "robot_io lost"; the other way
# round: it carries on with the line). The deterministic reproduction, and its xfail, is
# tests/faults/test_stall_inprocess.py::test_servo_does_not_command_after_a_stall_of_its_own.


# ============================================================================ perception


def test_stale_perception_stream_holds(ready, request, record_property):
    """Perception's outputs delayed by 0.5 s (robot time at RTF 1): every feature is stale, none
    is lost. servo must not move on them (hold within ``hold_after_s``); whether it gives up
    (aborts and retracts) while the stream stays stale is measured over 3 s and checked by the
    xfail test below. With the delay removed the line goes on (hold, not abort, is the design for
    a short staleness)."""
    fs = ready
    name = fs.perception
    fs.sup.ctl("stop", name)
    fs.wait_token(name, False)
    from drs_scan.oracle import OracleConfig
    from drs_scan.oracle import bootstrap as oracle_bootstrap

    stop = threading.Event()
    try:
        with ZenohBus(BusConfig(connect=fs.lcfg.endpoints())) as raw:
            delayed = faults.DelayingBus(raw, 0.0, [KEYS.features, KEYS.height])
            oracle = oracle_bootstrap(OracleConfig(), bus=delayed)
            thread = threading.Thread(target=oracle.run, args=(stop,), daemon=True)
            thread.start()
            try:
                fs.wait_token(name, True)
                line = fs.start_line()
                fs.mid_scan(line)
                delayed.set_delay(0.5)
                t_stale = fs.trace.now_ns
                fs.trace.wait_robot_time(t_stale + 3 * S, 60.0)
                fs.status.pump()
                gave_up = next((s for s in fs.status.items if s.line_id == line and s.stamp_ns >= t_stale
                                and s.stage in ("retract", "aborted")), None)
                progress = [s.progress for s in fs.status.items if s.line_id == line and s.stamp_ns >= t_stale
                            and s.stage == "scan"]
                delayed.set_delay(0.0)
                end = fs.wait_stage(line, ["done", "aborted"], 60.0)
            finally:
                stop.set()
                thread.join(timeout=10)
                delayed.close()
    finally:
        fs.sup.ctl("start", name)
        fs.wait_token(name, True)
    until = gave_up.stamp_ns if gave_up is not None else None
    t_hold = faults.hold_start_ns(fs.trace, t_stale, until or t_stale + 3 * S)
    assert t_hold is not None, "servo kept commanding on stale features"
    stop_ms = stop_latency_ms(fs.trace, t_hold, until or t_stale + 3 * S)
    held_still = fs.trace.max_speed(t_hold + int(stop_ms * MS), until or t_stale + 3 * S)
    record(request, record_property, hold_after_stale_ms=(t_hold - t_stale) / MS, stop_after_hold_ms=stop_ms,
           gave_up_after_stale_ms=None if until is None else (until - t_stale) / MS,
           gave_up=float(until is not None), progress_while_stale=max(progress) - min(progress) if progress else 0.0)
    assert (t_hold - t_stale) / MS <= HOLD_BOUND_MS and stop_ms <= STOP_BOUND_MS
    assert held_still < faults.STOPPED_M_S, "servo moved the tip on stale features"
    assert not progress or max(progress) - min(progress) < 0.05, "the scan advanced on stale features"
    assert end.stage in ("done", "aborted")


def test_stale_perception_stream_aborts_and_retracts():
    measured = MEASURED.get("test_stale_perception_stream_holds")
    if not measured:
        pytest.skip("needs test_stale_perception_stream_holds's measurement")
    assert measured["gave_up"] and measured["gave_up_after_stale_ms"] <= 500.0 + 250.0


# ============================================================================ spectro


def _spectra_of_first_process(fs: FaultSystem, since: int) -> list[int]:
    """Seqs received from the current spectro process since item ``since`` (until a seq reset)."""
    seqs: list[int] = []
    for s in fs.spectra.items[since:]:
        if seqs and s.seq <= seqs[-1]:
            break
        seqs.append(s.seq)
    return seqs


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGSTOP], ids=["sigkill", "sigstop"])
def test_spectro_fault_mid_scan_loses_no_published_spectrum(ready, sig, request, record_property):
    fs = ready
    path = spectro_recording(fs)
    fs.spectra.pump()
    since = len(fs.spectra.items)
    line = fs.start_line()
    mid = fs.mid_scan(line)
    pid = fs.signal("spectro", sig)
    if sig == signal.SIGSTOP:
        fs.trace.wait_robot_time(mid.stamp_ns + 1000 * MS, 60.0)
        fs.signal("spectro", signal.SIGCONT)
    end = fs.wait_stage(line, ["done", "aborted"], 60.0)
    assert end.stage == "done", f"a spectro fault must not disturb the scan: {end}"
    if sig == signal.SIGKILL:
        new_pid = fs.wait_restarted("spectro", pid)
        fs.spectra.wait(lambda s: s.seq == 0, 60.0, "spectra from the restarted spectro")
        assert spectro_recording(fs) != path, "the restarted spectro must start a new recording"
    else:
        new_pid = fs.pid("spectro")
        assert new_pid == pid
        fs.spectra.wait(lambda s: s.stamp_ns > mid.stamp_ns + 1000 * MS, 60.0, "spectra after SIGCONT")
    published = _spectra_of_first_process(fs, since)
    in_file = {s.seq for s in read_recording(path).spectra}
    missing = [q for q in published if q not in in_file]
    assert published and not missing, f"published but not recorded: {missing}"
    scan_spectra = [s for s in fs.spectra.items[since:] if s.line_id == line and s.stage == "scan"]
    assert scan_spectra, "no scan spectra tagged with the line"
    recordings_open(fs)
    record(request, record_property, published_before_fault_checked=len(published), new_pid=new_pid)


# ============================================================================ bus


def test_target_flood_mid_scan_changes_nothing(ready, request, record_property):
    fs = ready
    line = fs.start_line()
    fs.mid_scan(line)
    before = fs.bus.query(KEYS.servo_cmd("status"), Request("status"), 10.0).data["rejected_payloads"]
    t_flood = fs.trace.now_ns
    flood = (Target([300.0 + i % 50, 240.0], [360.0, 240.0], 5.0, f"flood-{i}") for i in range(10_000))
    sent = faults.flood(fs.bus, KEYS.target, flood)
    t_flooded = fs.trace.now_ns
    end = fs.wait_stage(line, ["done", "aborted"], 60.0)
    after = fs.bus.query(KEYS.servo_cmd("status"), Request("status"), 10.0).data["rejected_payloads"]
    assert sent == 10_000 and end.stage == "done", end
    assert not any(s.line_id.startswith("flood-") and s.stage == "approach" for s in fs.status.items)
    rejected = sum(after.values()) - sum(before.values())
    assert rejected > 0
    # servo's twist stream under the flood: measured, not asserted (see docs/faults.md: a pause of more
    # than the 100 ms watchdog was seen once in three runs; robot_io then stopped the arm, as it must)
    during = fs.trace.between(t_flood, t_flooded + 500 * MS)
    changes = [b.stamp_ns for a, b in zip(during, during[1:], strict=False) if b.last_cmd_seq != a.last_cmd_seq]
    gaps = [(b - a) / MS for a, b in zip(changes, changes[1:], strict=False)]
    record(request, record_property, flood_robot_ms=(t_flooded - t_flood) / MS, rejected_targets=rejected,
           longest_twist_gap_ms=max(gaps, default=None),
           watchdog_stops=sum("watchdog" in s.faults and "watchdog" not in a.faults
                              for a, s in zip(during, during[1:], strict=False)))


def test_malformed_payloads_on_every_key_over_zenoh(ready, request, record_property):
    """A smaller sample than the in-process fuzzing, against the running processes: junk on every
    key each service subscribes to, queryables included. No service restarts, none stops
    answering, and a scan still works afterwards."""
    fs = ready
    fs.bus.publish(KEYS.estop, EStop(engage=True, reason="junk test: nothing may move"), QoS.CONTROL)
    fs.trace.wait(lambda s: s.estop, 30.0, "e-stop latched")
    pids = {s: fs.pid(s) for s in fs.cfg.services}
    reports = {}
    for service in ("robot_io", "servo", "spectro", "oracle", "recorder"):
        reports[service] = faults.send_junk(fs.bus, KEYS, service, count=100, seed=3)
        assert not reports[service]["unanswered"], reports[service]
    fs.trace.wait_robot_time(fs.trace.now_ns + 500 * MS, 60.0)
    for service, pid in pids.items():
        state, now_pid = faults.program_state(fs.sup, service)
        assert state == "RUNNING" and now_pid == pid, f"{service} restarted or died on junk ({state})"
        fs.wait_token(service, True, 5.0)
    robot = fs.client.robot("status")
    servo = fs.bus.query(KEYS.servo_cmd("status"), Request("status"), 10.0).data
    spectro = fs.client.spectro("status")
    assert sum(robot["decode_errors"].values()) > 0 and sum(servo["rejected_payloads"].values()) > 0
    assert sum(spectro["rejected"].values()) > 0
    counts = faults.unhandled_exceptions(fs.log_dir)
    assert sum(counts.values()) == 0, f"tracebacks in the service logs: {counts}"
    fs.recover()
    if not spectro["calibrated"]:
        fs.calibrate()  # junk may legitimately have changed the integration time
    line = fs.start_line()
    assert fs.wait_stage(line, ["done", "aborted"], 60.0).stage == "done"
    record(request, record_property, payloads=sum(sum(r["sent"].values()) for r in reports.values()),
           robot_io_decode_errors=sum(robot["decode_errors"].values()),
           servo_rejected=sum(servo["rejected_payloads"].values()))


# ============================================================================ safety


def test_estop_mid_scan(ready, request, record_property):
    fs = ready
    line = fs.start_line()
    fs.mid_scan(line)
    t_sent = fs.trace.now_ns
    fs.bus.publish(KEYS.estop, EStop(engage=True, reason="fault test", source="pytest"), QoS.CONTROL)
    latched = fs.trace.wait(lambda s: s.estop, 30.0, "e-stop latched")
    end = fs.wait_stage(line, ["aborted", "done"], 30.0)
    fs.trace.wait_robot_time(latched.stamp_ns + 300 * MS, 60.0)
    stop_ms = stop_latency_ms(fs.trace, latched.stamp_ns)
    assert (latched.stamp_ns - t_sent) / MS <= ESTOP_BOUND_MS and stop_ms <= 10.0
    assert end.stage == "aborted" and "e-stop" in end.reason
    fs.bus.publish(KEYS.estop, EStop(engage=False, reason="fault test release", source="pytest"), QoS.CONTROL)
    released = fs.trace.wait(lambda s: not s.estop, 30.0, "e-stop released")
    assert_quiet(fs, released.stamp_ns, "the e-stop release")
    record(request, record_property, estop_latch_ms=(latched.stamp_ns - t_sent) / MS, stop_after_latch_ms=stop_ms)


def test_contact_force_over_its_limit(ready, request, record_property):
    """A target height 8 mm into the liver phantom (585 N/m: 3 N at 5 mm), servo's tuning for the
    line's sample id set so for this module: robot_io's force limit (3 N) must stop and retract,
    servo must abort, and nothing moves afterwards until an explicit clear."""
    fs = ready
    limit = 3.0
    t0 = fs.trace.now_ns
    line = fs.start_line(sample="liver_phantom", sample_id=DEEP_SAMPLE)
    pstop = fs.trace.wait(lambda s: s.mode == RobotMode.PROTECTIVE_STOP, 60.0, "the protective stop")
    end = fs.wait_stage(line, ["aborted", "done"], 30.0)
    z0 = pstop.tip_pos_m[2]
    held = fs.trace.wait(lambda s: s.stamp_ns > pstop.stamp_ns + 200 * MS and s.speed_m_s < faults.STOPPED_M_S,
                         60.0, "the retract to finish")
    rise_mm = (held.tip_pos_m[2] - z0) * 1e3
    peak = fs.trace.max_force_n(t0)
    assert end.stage == "aborted" and "protective stop" in end.reason, end
    assert 8.0 <= rise_mm <= 12.0, f"retract of {rise_mm:.1f} mm (robot_io retract_mm = 10)"
    assert peak <= limit * 1.5, f"contact force reached {peak:.2f} N"
    assert_quiet(fs, held.stamp_ns, "the protective stop")
    assert fs.trace.last.mode == RobotMode.PROTECTIVE_STOP  # latched until cleared
    fs.client.robot("clear")
    record(request, record_property, peak_force_n=peak, retract_mm=rise_mm,
           pstop_after_target_ms=(pstop.stamp_ns - t0) / MS)
