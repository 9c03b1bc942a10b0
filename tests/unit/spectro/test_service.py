"""The spectro service on a FakeBus: rate on the robot clock, tags, calibration queries,
malformed inputs, write-before-publish."""

from __future__ import annotations

import threading
from dataclasses import replace

import numpy as np
import pytest

from common.bus import FakeBus, FakeHub
from common.codec import decode
from common.keys import Keys
from common.schemas import Reply, Request, RobotMode, RobotState, ServoStatus, SimTruth, Spectrum
from services.spectro.recording import read_spectra
from services.spectro.service import MANUAL_MOVE_STAGE, MANUAL_STAGE, UNKNOWN_STAGE, bootstrap
from tests.conftest import wait_for

KEYS = Keys()


def _state(t_ns: int, mode: str = RobotMode.SERVO, tip=(0.5, 0.0, 0.1), phase: str = "") -> RobotState:
    return RobotState(t_ns, 0, [0.0] * 7, [0.0] * 7, list(tip), [0, 1, 0, 0], [0.0] * 3, [0.0] * 3, mode,
                      handheld_phase=phase)


def _truth(t_ns: int, sample: str = "lamb_liver", h: float = 0.0) -> SimTruth:
    return SimTruth(t_ns, 0, [0, 0], [0, 0], [0.5, 0, 0.1], [0.5, 0, 0.1], h, 0.0, h <= 0, sample, [0.0, 0.0])


class Rig:
    """The service and a peer bus on one FakeHub, stepped by hand (no threads unless asked)."""

    def __init__(self, cfg, bus_cls=FakeBus) -> None:
        hub = FakeHub()
        self.peer = FakeBus(hub)
        self.bus = bus_cls(hub)
        self.svc = bootstrap(cfg, bus=self.bus)
        self.spectra = self.peer.subscribe(KEYS.spectrum, capacity=10_000)
        self.svc.start()

    def feed(self, t0_s: float, t1_s: float, *, state_hz: float = 100.0, mode: str = RobotMode.SERVO,
             stage: str | None = "scan", line: str = "L7", sample: str = "lamb_liver", phase: str = "") -> None:
        """Publish robot state (and truth at a third of it, status at a tenth) over [t0, t1)."""
        n0, n1 = int(round(t0_s * state_hz)), int(round(t1_s * state_hz))
        for i in range(n0, n1):
            t_ns = int(round(i * 1e9 / state_hz))
            if i % 3 == 0:
                self.peer.publish(KEYS.sim_truth, _truth(t_ns, sample))
            if stage is not None and i % 10 == 0:
                self.peer.publish(KEYS.servo_status, ServoStatus(t_ns, i, stage, line))
            self.peer.publish(KEYS.robot_state, _state(t_ns, mode, phase=phase))
            self.svc.poll_once(0.0)

    def calibrate(self) -> None:
        self.svc.calibrate("dark")
        self.svc.calibrate("white")

    def received(self) -> list[Spectrum]:
        return [decode(rx.payload, Spectrum) for rx in self.spectra.drain()]


@pytest.fixture
def rig(spectro_cfg):
    r = Rig(spectro_cfg)
    yield r
    r.svc.close()


def test_spectra_at_the_configured_rate_of_robot_time(rig):
    rig.calibrate()
    rig.feed(0.0, 2.0)
    got = rig.received()
    assert len(got) == 40
    stamps = np.array([s.stamp_ns for s in got])
    np.testing.assert_array_equal(np.diff(stamps), 50_000_000)
    assert [s.seq for s in got] == list(range(40))


def test_rate_follows_robot_time_not_the_message_rate(spectro_cfg):
    r = Rig(replace(spectro_cfg, rate_hz=10.0))
    r.calibrate()
    r.feed(0.0, 3.0, state_hz=250.0)
    assert len(r.received()) == 30
    r.svc.close()


def test_no_spectrum_without_valid_references(rig):
    rig.feed(0.0, 1.0)
    assert rig.received() == []
    assert rig.svc.counters.uncalibrated == 20
    rig.svc.calibrate("dark")
    rig.feed(1.0, 1.5)
    assert rig.received() == []
    rig.svc.calibrate("white")
    rig.feed(1.5, 2.0)
    assert len(rig.received()) == 10


def test_spectra_carry_stage_line_tip_sample_and_device(rig):
    rig.calibrate()
    rig.feed(0.0, 0.5, stage="scan", line="L7", sample="rump_steak")
    s = rig.received()[-1]
    assert (s.stage, s.line_id, s.sample_id) == ("scan", "L7", "rump_steak")
    assert s.tip_pos_m == [0.5, 0.0, 0.1]
    assert s.device == rig.svc.spectrometer.info.device_id and s.integration_time_us == 20000
    assert s.wavelength_nm[0] >= 468 and s.wavelength_nm[-1] <= 720 and len(s.wavelength_nm) == len(s.mu_drs)
    assert s.intensity == pytest.approx(float(np.mean(s.mu_drs)))


def test_handheld_mode_is_tagged_manual_and_stale_status_unknown(rig):
    rig.calibrate()
    rig.feed(0.0, 0.5, mode=RobotMode.HANDHELD, stage=None)
    assert {s.stage for s in rig.received()} == {MANUAL_STAGE}
    rig.feed(0.5, 1.0, stage="approach")
    rig.feed(1.0, 3.0, stage=None)  # servo went silent
    got = rig.received()
    assert got[0].stage == "approach"
    assert got[-1].stage == UNKNOWN_STAGE and got[-1].line_id == ""


def test_only_the_hand_held_scan_phase_is_tagged_manual(rig):
    rig.calibrate()
    for t0, phase in enumerate(("lead_in", "scan", "lift")):
        rig.feed(float(t0), t0 + 0.5, mode=RobotMode.HANDHELD, stage=None, phase=phase)
    move, scan = [MANUAL_MOVE_STAGE] * 10, [MANUAL_STAGE] * 10
    assert [s.stage for s in rig.received()] == move + scan + move


def test_every_published_spectrum_was_already_in_the_file(spectro_cfg):
    checked: list[int] = []

    class CheckingBus(FakeBus):
        def publish(self, key, msg, qos=None):
            if key == KEYS.spectrum:
                in_file = [s.seq for s in read_spectra(spectro_cfg.recording.path)]
                assert msg.seq in in_file, "published before it was written"
                checked.append(msg.seq)
            super().publish(key, msg)

    r = Rig(spectro_cfg, bus_cls=CheckingBus)
    r.calibrate()
    r.feed(0.0, 0.5)
    r.svc.close()
    assert checked == list(range(10))
    assert [s.seq for s in read_spectra(spectro_cfg.recording.path)] == checked


def test_malformed_inputs_are_counted_and_do_not_stop_the_service(rig):
    rig.calibrate()
    rig.peer.publish(KEYS.robot_state, b"\x00garbage")
    rig.peer.publish(KEYS.sim_truth, b"{not msgpack")
    rig.peer.publish(KEYS.servo_status, _truth(0))  # wrong schema on the key
    rig.peer.publish(KEYS.robot_state, _state(0, tip=(float("nan"), 0.0, 0.1)))
    rig.peer.publish(KEYS.sim_truth, replace(_truth(0), contact_height_mm=float("inf")))
    rig.peer.publish(KEYS.sim_truth, replace(_truth(0, sample=""), surface_xy_m=[float("nan")] * 2))  # valid
    rig.svc.poll_once(0.0)
    assert rig.svc.decoder.total == 5
    assert rig.svc.counters.invalid_inputs == 2
    assert rig.svc.spectrometer.state.sample_id == "" and rig.svc.spectrometer.state.xy_mm == (0.0, 0.0)
    rig.feed(0.0, 0.5)
    assert len(rig.received()) == 10


def test_a_clock_reset_restarts_the_rate(rig):
    rig.calibrate()
    rig.feed(0.0, 5.0)
    rig.feed(0.0, 1.0)  # the twin was reset: robot time starts again at 0
    got = rig.received()
    assert rig.svc.counters.clock_resets == 1
    assert len(got) == 100 + 20
    assert got[-1].stamp_ns < got[99].stamp_ns


def test_liveliness_token_declared(rig):
    assert rig.peer.watch_liveliness(KEYS.alive("spectro")).alive()


@pytest.fixture
def served(spectro_cfg):
    """The service running its own loop in a thread (queries on a FakeBus block for a reply)."""
    r = Rig(spectro_cfg)
    stop = threading.Event()
    worker = threading.Thread(target=r.svc.run, args=(stop,), daemon=True)
    worker.start()
    yield r
    stop.set()
    worker.join(timeout=10)
    r.svc.close()


def _ask(r: Rig, command: str, **args) -> Reply:
    return r.peer.query(KEYS.spectro_cmd(command), Request(command, args), timeout_s=10.0)


def test_calibration_through_the_queryable(served):
    refused = _ask(served, "calibrate", kind="white")
    assert not refused.ok and "dark reference first" in refused.error
    for bad in ({"kind": "grey"}, {"kind": 3}, {}, {"kind": "dark", "averages": 0},
                {"kind": "dark", "averages": "ten"}):
        reply = _ask(served, "calibrate", **bad)
        assert not reply.ok and "calibrate" in reply.error, bad
    assert _ask(served, "calibrate", kind="dark").ok
    reply = _ask(served, "calibrate", kind="white", averages=2)
    assert reply.ok and reply.data["calibrated"] and reply.data["reference"]["averages"] == 2
    status = _ask(served, "status")
    assert status.ok and status.data["calibrated"]
    assert status.data["calibration"]["references"]["white"]["integration_time_us"] == 20000


def test_integration_change_drops_references_and_unknown_commands_are_refused(served):
    assert _ask(served, "calibrate", kind="dark").ok and _ask(served, "calibrate", kind="white").ok
    reply = _ask(served, "integration", integration_time_us=10000)
    assert reply.ok and not reply.data["calibrated"]
    assert not _ask(served, "integration", integration_time_us="fast").ok
    assert not _ask(served, "integration", integration_time_us=10).ok  # below the device minimum
    unknown = _ask(served, "explode")
    assert not unknown.ok and "unknown spectro command" in unknown.error


def test_malformed_query_payload_gets_an_error_reply(served):
    box: list[bytes] = []
    done = threading.Event()
    from common.bus import IncomingQuery

    def respond(data: bytes) -> None:
        box.append(data)
        done.set()

    for pattern, inbox in served.peer.hub.queryables:
        if "spectro" in pattern:
            inbox.put(IncomingQuery(KEYS.spectro_cmd("calibrate"), b"\x93\x01", respond))
    assert done.wait(10.0)
    reply = decode(box[0], Reply)
    assert not reply.ok and "malformed" in reply.error
    wait_for(lambda: served.svc.decoder.total >= 1, 5.0)
