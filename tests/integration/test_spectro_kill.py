"""The spectro service as a process on real Zenoh: calibrated with ``drs calibrate``, fed robot
state and truth, SIGKILLed mid-stream. Every spectrum it published must be in its recording,
and the cut-short file must open."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from common.bus import BusConfig, ZenohBus
from common.codec import decode
from common.keys import Keys
from common.rate import WallRate
from common.schemas import RobotState, ServoStatus, SimTruth, Spectrum
from drs_scan.cli import main as drs
from services.spectro.recording import read_recording
from tests.conftest import free_port, wait_for

ROOT = Path(__file__).resolve().parents[2]
KEYS = Keys()


def _tick(bus: ZenohBus, i: int) -> None:
    t_ns = i * 10_000_000  # 100 Hz of robot time
    if i % 3 == 0:
        bus.publish(KEYS.sim_truth, SimTruth(t_ns, i, [0, 0], [0, 0], [0.5, 0, 0.1], [0.5, 0, 0.1], 0.0, 0.02,
                                             True, "rump_steak", [0.001 * (i % 100), 0.0]))
    if i % 10 == 0:
        bus.publish(KEYS.servo_status, ServoStatus(t_ns, i, "scan", "kill-test"))
    bus.publish(KEYS.robot_state, RobotState(t_ns, i, [0.0] * 7, [0.0] * 7, [0.5, 0.0, 0.1], [0, 1, 0, 0],
                                             [0.0] * 3, [0.0] * 3, "servo"))


@pytest.mark.integration
def test_sigkill_loses_no_published_spectrum(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    recording = tmp_path / "session.mcap"
    log = (tmp_path / "spectro.log").open("w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.spectro", "--listen", endpoint, "--log-level", "WARNING",
         "--set", f"recording.path={recording}", "--set", f"calibration.dir={tmp_path / 'cal'}",
         "--set", "calibration.averages=3"],
        cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "DRS_ZENOH_CONNECT": ""})
    try:
        with ZenohBus(BusConfig(connect=[endpoint])) as bus:
            alive = bus.watch_liveliness(KEYS.alive("spectro"))
            wait_for(alive.alive, 60.0, what="spectro liveliness")
            assert drs(["--connect", endpoint, "calibrate", "white"]) == 1, "white before dark must be refused"
            assert drs(["--connect", endpoint, "calibrate", "dark"]) == 0
            assert drs(["--connect", endpoint, "calibrate", "white", "--averages", "2"]) == 0
            spectra = bus.subscribe(KEYS.spectrum, capacity=100_000)
            received: list[Spectrum] = []
            pace = WallRate(400.0)
            i = 0
            while len(received) < 40:
                _tick(bus, i)
                i += 1
                received += [decode(rx.payload, Spectrum) for rx in spectra.drain()]
                assert i < 400 * 60, "spectro published too few spectra"
                pace.sleep()
            proc.send_signal(signal.SIGKILL)  # mid-stream: the driver is still publishing
            for _ in range(20):
                _tick(bus, i)
                i += 1
            proc.wait(timeout=30)
            wait_for(lambda: not alive.alive(), 10.0, what="token gone")
            received += [decode(rx.payload, Spectrum) for rx in spectra.drain()]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
        log.close()

    assert proc.returncode == -signal.SIGKILL
    rec = read_recording(recording)
    assert not rec.complete, "a killed service leaves no footer"
    in_file = {s.seq: s for s in rec.spectra}
    published = [s.seq for s in received]
    assert published == sorted(set(published)) and len(published) >= 40
    missing = [q for q in published if q not in in_file]
    assert missing == [], f"published but not recorded: {missing}"
    assert len(in_file) <= max(published) + 2, "at most the sample in flight is unpublished"
    last = in_file[published[-1]]
    assert last.stage == "scan" and last.line_id == "kill-test" and last.sample_id == "rump_steak"
    assert {r.kind for r in rec.references} == {"dark", "white"}
