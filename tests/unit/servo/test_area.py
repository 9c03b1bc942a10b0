"""Area targets: the raster planner's geometry (hypothesis on random regions), the refusals,
parsing, and the controller's area stages in closed loop on the fake plant."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from common import codec
from common.schemas import AreaTarget, Refusal, RowDirection, Stage
from drs_scan import zenoh_codec
from drs_scan.area_trials import distance_to_path, inside_polygon
from services.servo import closed_loop
from services.servo.area import (
    AreaRejected,
    check_area,
    pixels_to_plane,
    plan_raster,
    plane_to_pixels,
    point_in_polygon,
    polygon_area,
)
from services.servo.camera import configured_camera
from services.servo.config import AreaConfig, ServoConfig, TargetLimits
from services.servo.plant import FakePlant, PlantConfig
from services.servo.target import parse_any

from .conftest import make_controller

CFG = ServoConfig()
CAM = configured_camera(CFG.jacobian.camera)
Z = 0.1  # the contact plane of these tests (world z, m)


def region_px(points_xy_m) -> list[list[float]]:
    """Pixels of plane points (the tests draw regions in mm on the plane)."""
    return plane_to_pixels(CAM, np.asarray(points_xy_m, float), Z).round(3).tolist()


def rect(cx=0.6, cy=0.0, w=0.012, h=0.010) -> list[list[float]]:
    return [[cx - w / 2, cy - h / 2], [cx + w / 2, cy - h / 2], [cx + w / 2, cy + h / 2], [cx - w / 2, cy + h / 2]]


def plan(poly_px, spacing_mm=2.0, direction=RowDirection.VIEW, area=None):
    t = AreaTarget(poly_px, spacing_mm)
    return plan_raster(check_area(t, TargetLimits(), area or AreaConfig()), CAM, Z, spacing_mm, direction,
                       area or AreaConfig())


def path_distance(passes, pts: np.ndarray) -> np.ndarray:
    """Distance (m) of each point (N, 2) to the nearest segment of any pass."""
    return np.min([distance_to_path(pts, p.points_xy_m) for p in passes], axis=0)


def grid_inside(poly_xy: np.ndarray, step_m: float = 2e-4) -> np.ndarray:
    """Grid points inside the polygon."""
    lo, hi = poly_xy.min(0), poly_xy.max(0)
    xs, ys = np.meshgrid(np.arange(lo[0], hi[0], step_m), np.arange(lo[1], hi[1], step_m))
    pts = np.column_stack([xs.ravel(), ys.ravel()])
    return pts[inside_polygon(pts, poly_xy)]


# ---------------------------------------------------------------------------- planner


def test_pixels_and_plane_round_trip() -> None:
    xy = np.array([[0.6, 0.0], [0.62, 0.03], [0.55, -0.04]])
    assert np.allclose(pixels_to_plane(CAM, plane_to_pixels(CAM, xy, Z), Z), xy, atol=1e-9)


def test_a_rectangle_is_one_pass_of_evenly_spaced_rows_covering_it() -> None:
    r = plan(region_px(rect()), 2.0)
    assert len(r.passes) == 1 and r.rows >= 5
    assert r.spacing_mm <= 2.0 - 2 * AreaConfig().tracking_margin_mm + 1e-9  # room for tracking errors
    rows = r.passes[0].segment_rows
    assert [x for x in rows if x >= 0] == list(range(r.rows))  # rows in order, joined in contact
    assert all(x == -1 for x in rows[1::2])  # row, join, row, join, ...
    pts = grid_inside(r.polygon_xy_m)
    assert path_distance(r.passes, pts).max() <= r.spacing_mm / 2e3 + 1e-5  # every point within half a spacing
    assert r.area_mm2 == pytest.approx(120.0, rel=0.02)


def test_view_rows_run_along_the_sight_line_and_long_rows_along_the_longest_extent() -> None:
    poly = region_px(rect(w=0.030, h=0.008))
    view = plan(poly, 2.0, RowDirection.VIEW)
    long = plan(poly, 2.0, RowDirection.LONG)
    seg = view.passes[0].points_xy_m[1] - view.passes[0].points_xy_m[0]
    sight = np.array([0.6, 0.0]) - CAM.position_m[:2]
    assert abs(seg @ sight) / np.linalg.norm(seg) / np.linalg.norm(sight) > 0.99
    assert long.rows == 5 and view.rows >= 17  # 8 mm across vs 30 mm across, rows <= 1.7 mm apart


def test_a_u_shaped_region_is_covered_and_its_path_stays_inside() -> None:
    u = [[0.590, -0.010], [0.614, -0.010], [0.614, 0.010], [0.608, 0.010], [0.608, -0.004], [0.596, -0.004],
         [0.596, 0.010], [0.590, 0.010]]
    r = plan(region_px(u), 2.0, RowDirection.LONG)
    poly = r.polygon_xy_m
    for p in r.passes:
        for a, b in zip(p.points_xy_m[:-1], p.points_xy_m[1:], strict=True):
            assert all(point_in_polygon(a + f * (b - a), poly, 1e-6) for f in np.linspace(0, 1, 11))
    d = path_distance(r.passes, grid_inside(poly))
    # the notch's floor runs along the rows, between two of them: up to one spacing from the path
    assert np.mean(d <= r.spacing_mm / 2e3 + 1e-5) >= 0.95 and d.max() <= r.spacing_mm / 1e3


def test_a_region_whose_rows_split_with_no_join_inside_needs_a_second_pass() -> None:
    u = [[0.590, -0.010], [0.614, -0.010], [0.614, 0.010], [0.608, 0.010], [0.608, -0.004], [0.596, -0.004],
         [0.596, 0.010], [0.590, 0.010]]
    r = plan(region_px(u), 2.0, RowDirection.LONG, AreaConfig(max_join_mm=3.0))
    assert len(r.passes) == 2  # up one arm, lift, up the other


@st.composite
def star_polygons(draw) -> np.ndarray:
    """Simple (star-shaped) polygons of 3-9 vertices, 4-20 mm across, on the plane near the
    workspace centre."""
    n = draw(st.integers(3, 9))
    angles = np.sort(np.array(draw(st.lists(st.floats(0, 2 * np.pi), min_size=n, max_size=n, unique=True))))
    if np.min(np.diff(np.concatenate([angles, [angles[0] + 2 * np.pi]]))) < 0.15:
        angles = np.linspace(0, 2 * np.pi, n, endpoint=False) + angles[0]
    radii = np.array(draw(st.lists(st.floats(0.004, 0.010), min_size=n, max_size=n)))
    centre = np.array([0.6 + draw(st.floats(-0.02, 0.02)), draw(st.floats(-0.02, 0.02))])
    return centre + radii[:, None] * np.column_stack([np.cos(angles), np.sin(angles)])


@settings(max_examples=30, deadline=None)
@given(star_polygons(), st.floats(1.0, 3.0), st.sampled_from(list(RowDirection)))
def test_any_simple_region_is_covered_within_half_a_spacing_by_a_path_inside_it(poly_xy, spacing_mm,
                                                                                direction) -> None:
    perimeter = float(np.linalg.norm(np.roll(poly_xy, -1, axis=0) - poly_xy, axis=1).sum())
    assume(polygon_area(poly_xy) / perimeter >= spacing_mm / 1e3)  # no slivers narrower than the rows
    try:
        r = plan(region_px(poly_xy), spacing_mm, direction)
    except AreaRejected as exc:
        assert exc.refusal == Refusal.TOO_SMALL  # a sliver: nothing else may refuse these
        return
    poly = r.polygon_xy_m
    assert r.spacing_mm <= spacing_mm + 1e-9
    for p in r.passes:
        assert len(p.segment_rows) == len(p.points_xy_m) - 1
        for a, b in zip(p.points_xy_m[:-1], p.points_xy_m[1:], strict=True):
            assert all(point_in_polygon(a + f * (b - a), poly, 1e-6) for f in np.linspace(0, 1, 7))
    # pointed ends beyond the outer rows (and pieces < min_piece_mm, dropped) leave slivers
    # farther from the path (a sharp vertex: several spacings); most of the region is within
    # half a spacing of it
    d = path_distance(r.passes, grid_inside(poly))
    assert np.mean(d <= r.spacing_mm / 2e3 + 1e-5) >= 0.9


# ---------------------------------------------------------------------------- refusals


@pytest.mark.parametrize("poly, spacing, speed, refusal", [
    ([[300, 200], [340, 200]], 2.0, 5.0, Refusal.BAD_POLYGON),
    ([[300 + 20 * np.cos(a), 240 + 20 * np.sin(a)] for a in np.linspace(0, 6, 65)], 2.0, 5.0, Refusal.BAD_POLYGON),
    ([[300, 200], [340, 200], [340, 200], [300, 230]], 2.0, 5.0, Refusal.BAD_POLYGON),
    ([[300, 200], [float("nan"), 200], [300, 230]], 2.0, 5.0, Refusal.BAD_POLYGON),
    ([[300, 200], [340, 230], [340, 200], [300, 230]], 2.0, 5.0, Refusal.SELF_CROSSING),  # a bow tie
    ([[300, 200], [340, 200], [320, 200]], 2.0, 5.0, Refusal.SELF_CROSSING),  # folds back on itself
    ([[300, 200], [700, 200], [300, 230]], 2.0, 5.0, Refusal.OUTSIDE_IMAGE),
    ([[300, -1], [340, 200], [300, 230]], 2.0, 5.0, Refusal.OUTSIDE_IMAGE),
    ([[300, 200], [340, 200], [300, 230]], 0.1, 5.0, Refusal.BAD_SPACING),
    ([[300, 200], [340, 200], [300, 230]], float("inf"), 5.0, Refusal.BAD_SPACING),
    ([[300, 200], [340, 200], [300, 230]], 2.0, 50.0, Refusal.BAD_SPEED),
    ([[300, 200], [301, 200], [300, 201]], 2.0, 5.0, Refusal.TOO_SMALL),
    ([[10, 10], [630, 10], [630, 470], [10, 470]], 2.0, 5.0, Refusal.TOO_LARGE),
])
def test_bad_regions_are_refused_with_their_reason(poly, spacing, speed, refusal) -> None:
    t = AreaTarget(poly, spacing, speed)
    with pytest.raises(AreaRejected) as info:
        p = check_area(t, TargetLimits(), AreaConfig())
        plan_raster(p, CAM, Z, spacing, t.row_direction, AreaConfig())
    assert info.value.refusal == refusal, str(info.value)


def test_a_region_outside_the_workspace_is_too_large() -> None:
    area = AreaConfig(workspace_max_xy_m=[0.605, 0.4])
    with pytest.raises(AreaRejected) as info:
        plan(region_px(rect()), 2.0, area=area)
    assert info.value.refusal == Refusal.TOO_LARGE and "workspace" in str(info.value)


def test_a_plane_behind_the_camera_is_off_the_surface() -> None:
    with pytest.raises(AreaRejected) as info:
        pixels_to_plane(CAM, np.array([[320.0, 240.0]]), 1.0)
    assert info.value.refusal == Refusal.OFF_SURFACE


# ---------------------------------------------------------------------------- parsing


def test_area_targets_parse_from_msgpack_and_both_json_forms() -> None:
    t = AreaTarget([[300.0, 200.0], [340.0, 200.0], [330.0, 230.0]], 1.5, 4.0, "a1", "rump_steak")
    assert parse_any(codec.encode(t)) == t
    short = json.dumps({"polygon": [[300, 200], [340, 200], [330, 230]], "spacing_mm": 1.5, "speed_mm_s": 4,
                        "id": "a1", "tissue": "rump_steak"}) + "\n"
    assert parse_any(short) == t
    assert parse_any(json.dumps({"_schema": "drs.AreaTarget", **codec.to_jsonable(t)})) == t
    assert codec.decode(zenoh_codec.encode("drs/servo/target", short), AreaTarget) == t


# ---------------------------------------------------------------------------- closed loop


def plant_area_run(poly_xy, cfg: ServoConfig | None = None, max_s: float = 60.0):
    plant = FakePlant(PlantConfig(seed=5, start_pos_m=[poly_xy[0][0], poly_xy[0][1], 0.11]))
    ctl = make_controller(plant, cfg)
    poly_px = plane_to_pixels(plant.camera, np.asarray(poly_xy), plant.cfg.surface_z_m).tolist()
    statuses = []
    orig = closed_loop._step

    def step(controller, plant_, trace, record):  # also keep the status of every tick
        orig(controller, plant_, trace, record)
        if record:
            statuses.append(controller.status(0))

    closed_loop._step = step
    try:
        trace = closed_loop.run(ctl, plant, AreaTarget(poly_px, 2.0, 5.0, "area-t"), max_s)
    finally:
        closed_loop._step = orig
    return ctl, plant, trace, statuses


def test_an_area_scan_on_the_fake_plant_rasters_the_region_in_contact_to_done() -> None:
    poly = rect(w=0.010, h=0.008)
    ctl, plant, trace, statuses = plant_area_run(poly)
    a = trace.arrays()
    assert a["stage"][-1] == Stage.DONE, ctl.reason
    assert ctl.reason.startswith("area scan complete")
    scan = a["stage"] == Stage.SCAN
    assert Stage.LIFT not in set(a["stage"])  # a rectangle is one pass: approached once
    assert np.count_nonzero(np.diff((a["stage"] == Stage.APPROACH).astype(int)) == 1) == 0
    h = a["height_mm"][scan]
    assert np.median(np.abs(h - CFG.mixer.default.h_star_mm)) <= 0.5 and np.all(h < 1.0)  # in contact throughout
    rows = [s.row for s in statuses if s.stage == Stage.SCAN]
    seen = [r for i, r in enumerate(rows) if r >= 0 and (i == 0 or rows[i - 1] != r)]
    assert seen == list(range(statuses[0].rows))  # line k of n, in order
    done = [s.area_done for s in statuses]
    assert np.all(np.diff(done) >= -1e-9) and done[-1] == pytest.approx(1.0)
    poly_xy = np.asarray(poly)
    d = distance_to_path(grid_inside(poly_xy, 3e-4), a["pos_m"][scan][:, :2])
    assert np.mean(d <= 1e-3) >= 0.95  # coverage: the region within 1 mm of the in-contact path


def test_a_region_that_needs_two_passes_lifts_between_them_and_approaches_again() -> None:
    u = [[0.590, -0.010], [0.614, -0.010], [0.614, 0.010], [0.608, 0.010], [0.608, -0.004], [0.596, -0.004],
         [0.596, 0.010], [0.590, 0.010]]
    cfg = ServoConfig()
    cfg.area.max_join_mm = 3.0
    cfg.area.workspace_min_xy_m = [0.3, -0.4]
    ctl, plant, trace, statuses = plant_area_run(u, cfg, max_s=120.0)
    stages = [s for i, s in enumerate(trace.stage) if i == 0 or trace.stage[i - 1] != s]
    assert trace.stage[-1] == Stage.DONE, ctl.reason
    assert statuses[0].passes >= 2
    assert stages.count(Stage.LIFT) == statuses[0].passes - 1
    assert stages.count(Stage.APPROACH) == statuses[0].passes
    assert {s.pass_index for s in statuses} == set(range(statuses[0].passes))


# ---------------------------------------------------------------------------- service on a FakeBus


def test_the_service_publishes_the_plan_reports_progress_and_refuses_with_the_reason() -> None:
    from common.schemas import AreaPlan

    from .test_service import KEYS, Rig

    rig = Rig(start=(0.6, 0.0, 0.106))
    plans = rig.user.subscribe(KEYS.servo_plan, capacity=16)
    rig.run(0.2)
    poly = plane_to_pixels(rig.plant.camera, np.asarray(rect(w=0.004, h=0.004)), 0.1).round(2).tolist()
    rig.user.publish(KEYS.target, json.dumps({"polygon": poly, "spacing_mm": 2, "id": "svc-a"}).encode())
    rig.run(1.0)
    (p,) = [codec.decode(r.payload, AreaPlan) for r in plans.drain()]
    assert p.line_id == "svc-a" and p.rows in (2, 3) and len(p.passes_px) == 1  # 4 mm, rows at <= 2 mm
    assert p.surface_z_m == pytest.approx(0.1, abs=0.002)  # the tip's z less perception's height
    assert rig.svc.snapshot()["plan"]["line_id"] == "svc-a"  # the servo/cmd/status reply's data
    rig.user.publish(KEYS.target, json.dumps({"polygon": poly, "id": "svc-b"}).encode())  # while busy
    rig.run(0.1)
    busy = [s for s in rig.statuses if s.refuses("svc-b")]
    assert busy and busy[-1].refusal == Refusal.BUSY and busy[-1].refused_line_id == "svc-b"
    assert not busy[-1].refuses("svc-a")  # the area in progress was not refused
    rig.run(30.0, until=lambda: rig.stage() == Stage.DONE)
    assert rig.stage() == Stage.DONE
    mine = [s for s in rig.statuses if s.line_id == "svc-a" and s.stage == Stage.SCAN]
    assert {s.row for s in mine} - {-1} == set(range(p.rows)) and mine[-1].rows == p.rows
    assert mine[0].plan_seq == p.seq
    rig.user.publish(KEYS.target, json.dumps({"polygon": poly[:2], "id": "svc-c"}).encode())
    rig.run(0.1)
    bad = [s for s in rig.statuses if "svc-c" in s.reason]
    assert bad and bad[-1].refusal == Refusal.BAD_POLYGON and "at least 3 vertices" in bad[-1].reason
    rig.svc.close()


def test_losing_the_features_mid_raster_aborts_the_area_with_its_progress_kept() -> None:
    poly = rect(w=0.010, h=0.008)
    plant = FakePlant(PlantConfig(seed=5, start_pos_m=[poly[0][0], poly[0][1], 0.11], drop_light_after_s=8.0))
    ctl = make_controller(plant)
    poly_px = plane_to_pixels(plant.camera, np.asarray(poly), plant.cfg.surface_z_m).tolist()
    trace = closed_loop.run(ctl, plant, AreaTarget(poly_px, 2.0, 5.0, "area-lost"), 30.0)
    assert trace.stage[-1] == Stage.ABORTED and "lost" in ctl.reason, ctl.reason
    assert Stage.RETRACT in trace.stage  # retracted before the abort was final
    st = ctl.status(0)
    assert 0.0 < st.area_done < 1.0 and st.rows >= 5 and st.row == -1
