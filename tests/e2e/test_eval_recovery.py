"""End to end: the campaign survives robot_io crashing mid-trial. The services run as processes
under supervisord (the oracle as perception and the twin without cameras, or the real perception
service on the twin's rendered cameras: a restarted twin starts its robot clock over, which
perception must notice); robot_io is killed
(SIGKILL) as soon as servo scans the first trial's line. supervisord restarts it, the campaign
waits for every service, selects the sample again, runs the trial again under a line id of its
own, and goes on: both trials and the hand-held pass are scored, the incident is in the block,
and only the spectra of the finished trials count as automatic."""

from __future__ import annotations

import logging
import signal
import threading

import pytest

from common import codec
from common.keys import Keys
from common.schemas import ServoStatus, Stage
from drs_scan import launch
from drs_scan.evaluation import EvalConfig, System, _sample, servo_config, tables
from drs_scan.faults import signal_service
from drs_scan.trials import SweepConfig, TrialConfig, plan_trials

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(600)]
SAMPLE = "liver_phantom"


def _kill_robot_io_at_first_scan(sys_: System, killed: threading.Event, stop: threading.Event) -> None:
    """SIGKILL robot_io at servo's first ``scan`` status (the first trial, mid-line)."""
    status = sys_.bus.subscribe(Keys().servo_status, capacity=4096)
    decoder = codec.DecodeCounter(logging.getLogger(__name__))
    try:
        while not stop.is_set():
            rx = status.recv(timeout_s=0.2)
            msg = decoder.decode(rx.key, rx.payload, ServoStatus) if rx is not None else None
            if msg is not None and msg.stage == Stage.SCAN and msg.progress > 0.1:
                signal_service(sys_.sup, "robot_io", signal.SIGKILL)
                killed.set()
                return
    finally:
        status.close()


@pytest.mark.parametrize("perception", ["oracle", "real"])
def test_robot_io_killed_mid_trial_the_trial_is_run_again_and_the_campaign_goes_on(tmp_path, perception) -> None:
    cfg = EvalConfig(samples=[SAMPLE], trials=2, manual_passes=1, ablation_trials=0, jacobian_trials=0,
                     perception=perception, real_time_factor=0.0 if perception == "real" else 1.0,
                     run_dir=str(tmp_path / "run"),
                     ports=launch.free_ports(), sweep=SweepConfig(region_half_mm=8.0, rows=2))
    killed, stop = threading.Event(), threading.Event()
    with System(cfg, "main") as sys_:
        first_pid = sys_.pids["robot_io"]
        killer = threading.Thread(target=_kill_robot_io_at_first_scan, args=(sys_, killed, stop), daemon=True)
        killer.start()
        try:
            block = _sample(sys_, SAMPLE, cfg, servo_config())
        finally:
            stop.set()
            killer.join(timeout=10)
        assert killed.is_set(), "robot_io was never killed: the test did not test anything"
        assert sys_.pids["robot_io"] not in (0, first_pid)  # recover saw the new process
    centre = (0.0, 0.0)  # only the line ids are compared: they do not depend on the centre
    planned = [p.line_id for p in plan_trials(SAMPLE, centre, TrialConfig(trials=2, seed=cfg.seed))]
    rows = block["rows"]
    assert [r["line_id"] for r in rows] == [f"{planned[0]}-retry1", planned[1]]
    assert block["trials"] == 2 and block["success_rate"] == 1.0, block["failures"]
    (incident,) = block["incidents"]
    assert incident.startswith(f"{planned[0]}: ") and f"robot_io restarted (pid {first_pid} -> " in incident
    assert rows[0]["system_errors"] == [incident] and rows[1]["system_errors"] == []
    spectra = block["spectra"]
    assert "error" not in spectra, spectra
    assert spectra["n_auto"] > 10 and spectra["n_manual"] > 10
    assert "## System incidents" in tables({"samples": {SAMPLE: block}})
