"""Closed loop on the MuJoCo twin over real Zenoh on loopback (:mod:`drs_scan.twin_rig`:
robot_io on the twin, the oracle perception and servo in threads), the trial runner as the user.
One short approach + scan must reach ``done`` with the seed-style figures within bounds (scored
with truth)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from drs_scan.client import SystemClient
from drs_scan.trials import TrialConfig, run_trials
from drs_scan.twin_rig import twin_system
from services.servo.config import ServoConfig

pytestmark = pytest.mark.integration


@pytest.fixture
def system() -> Iterator[SystemClient]:
    with twin_system() as (client, _twin):
        yield client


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
