"""Closed loop on the MuJoCo twin over real Zenoh on loopback: robot_io (the real service on the
twin, cameras off), the oracle perception and servo (the shipped GMM-LLS model, default config),
each in its own thread and Zenoh session, and the trial runner as the user. One short approach +
scan must reach ``done`` with the seed-style figures within bounds (scored with truth)."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import numpy as np
import pytest

from common.bus import BusConfig, ZenohBus
from common.keys import Keys
from drs_scan.client import SystemClient
from drs_scan.oracle import OracleConfig
from drs_scan.oracle import bootstrap as oracle_bootstrap
from drs_scan.trials import TrialConfig, run_trials
from services.robot_io.config import RobotIoConfig
from services.robot_io.service import bootstrap as robot_bootstrap
from services.servo.config import ServoConfig
from services.servo.service import bootstrap as servo_bootstrap
from tests.conftest import free_port, wait_for

pytestmark = pytest.mark.integration


@pytest.fixture
def system() -> Iterator[SystemClient]:
    from services.robot_io.sim import make_twin

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    keys = Keys(f"drstwin{port}")
    cfg = RobotIoConfig(real_time_factor=1.0)
    cfg.scene.enabled = cfg.wrist.enabled = False
    stop = threading.Event()
    with ZenohBus(BusConfig(listen=[endpoint])) as robot_bus, ZenohBus(BusConfig(connect=[endpoint])) as servo_bus, \
            ZenohBus(BusConfig(connect=[endpoint])) as oracle_bus, ZenohBus(BusConfig(connect=[endpoint])) as user:
        robot = robot_bootstrap(cfg, bus=robot_bus, twin=make_twin(render_threads=False), keys=keys)
        servo = servo_bootstrap(ServoConfig(), bus=servo_bus, keys=keys)
        assert servo.controller.estimator.method == "gmm-lls"  # the shipped model loaded
        oracle = oracle_bootstrap(OracleConfig(pixel_noise_px=0.5, height_noise_mm=0.05, latency_s=0.04),
                                  bus=oracle_bus, keys=keys)
        threads = [threading.Thread(target=servo.run, args=(stop,), daemon=True),
                   threading.Thread(target=oracle.run, args=(stop,), daemon=True)]
        robot.start()
        for t in threads:
            t.start()
        try:
            watch = user.watch_liveliness(f"{keys.prefix}/alive/*")
            wait_for(lambda: len(watch.alive_keys()) == 3, 30.0, what="robot_io, servo and oracle tokens")
            yield SystemClient(user, keys)
        finally:
            stop.set()
            for t in threads:
                t.join(timeout=10)
            robot.close()
            servo.close()
            oracle.close()


def test_a_short_scan_on_the_twin_reaches_done_within_the_figures(system: SystemClient) -> None:
    cfg = TrialConfig(trials=1, seed=3, line_length_mm=[20.0, 20.0], start_height_mm=[10.0, 12.0],
                      start_lateral_mm=6.0, trial_timeout_s=120.0)
    h_star = ServoConfig().mixer.tuning_for("rump_steak").h_star_mm
    assert h_star < 0.0  # servo settles pressed in (firm contact), not at the verge of it
    (rec,) = run_trials(system, "rump_steak", cfg, h_star_mm=h_star)
    r = rec.result
    assert rec.final_stage == "done" and r.success, (rec.servo_reason, r.reason)
    assert r.approach_time_s < 6.0
    assert r.approach_end_px <= 1.5 and r.approach_height_err_mm <= 0.5
    assert np.mean(r.track_err_tip_px) <= 2.0 and np.mean(r.track_err_light_px) <= 2.0
    assert np.mean(r.speed_mm_s) == pytest.approx(5.0, rel=0.1) and np.std(r.speed_mm_s) <= 0.5
    assert r.coverage >= 0.9  # the scan ends within end_tol_px (1.5 px) of the line end
    scan = np.asarray(rec.series.stage) == "scan"
    h = rec.series.contact_height_mm[scan]
    assert np.all(np.abs(h) < 1.5)  # in contact all along the line
    assert np.mean(h <= 0.0) >= 0.9  # ...and pressed in, without an air gap, nearly all of it
    assert rec.force_n.max() < 3.0  # never near robot_io's force limit
