"""An area scan on the MuJoCo twin over real Zenoh (:mod:`drs_scan.twin_rig`): a small
region drawn on the scene image is rastered in contact to ``done`` — approached once, every row
in contact, the region covered — scored with the twin's truth (its surface and camera, the tip
positions and contact it reports)."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from common.schemas import AreaTarget, Stage
from drs_scan.area_trials import region_grid, run_area, score_area
from drs_scan.twin_rig import twin_system
from services.servo.config import ServoConfig

pytestmark = [pytest.mark.integration, pytest.mark.timeout(400)]
log = logging.getLogger(__name__)


def test_a_small_region_on_the_twin_is_rastered_in_contact_and_covered() -> None:
    sample = "rump_steak"
    h_star = ServoConfig().mixer.tuning_for(sample).h_star_mm
    with twin_system() as (client, twin):
        cx, cy = client.robot("sample", id=sample)["tip_pos_m"][:2]
        x0, x1, y0, y1 = cx - 0.006, cx + 0.006, cy - 0.004, cy + 0.006  # 12 x 10 mm on the tissue
        corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
        surface = np.array([[x, y, twin.surface_z_m(x, y)] for x, y in corners])
        polygon = twin.project_scene_px(surface).round(2).tolist()
        features, height = (client.bus.subscribe(k, capacity=64) for k in (client.keys.features, client.keys.height))
        placed = client.robot("place", x_m=float(x0), y_m=float(y0), height_mm=8.0)
        client.wait_perception_locked(features, height, int(placed["time_ns"]), 30.0)
        rec = run_area(client, AreaTarget(polygon, 2.0, 5.0, "area-it", sample), timeout_s=240.0)
        region = region_grid(polygon, twin.surface_z_m, twin.project_scene_px,
                             (x0 - 0.003, y0 - 0.003, x1 + 0.003, y1 + 0.003))
    score = score_area(rec, h_star, region)
    log.info("area scan on the twin: %s", score)
    assert rec.final.stage == Stage.DONE, (rec.final.reason, score)
    stages = [s.stage for i, s in enumerate(rec.statuses) if i == 0 or rec.statuses[i - 1].stage != s.stage]
    assert stages == [Stage.APPROACH, Stage.SCAN, Stage.RETRACT, Stage.DONE]  # approached once, no lift
    assert rec.plan is not None and rec.plan.rows >= 5 and rec.plan.spacing_mm <= 2.0
    rows = [s.row for s in rec.statuses if s.stage == Stage.SCAN and s.row >= 0]
    assert [r for i, r in enumerate(rows) if i == 0 or rows[i - 1] != r] == list(range(rec.plan.rows))
    assert score["area_done"] == pytest.approx(1.0)
    assert score["rows_scanned"] == rec.plan.rows
    assert score["height_err_mm"]["median"] <= 0.5, score  # contact held through the raster
    assert score["contact_lost_rows"] == 0, score
    assert score["region_points"] > 1000
    assert score["coverage"] >= 0.95, score  # the region within 1 mm of the in-contact path
