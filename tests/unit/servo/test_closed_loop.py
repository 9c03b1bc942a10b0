"""Closed loop on the fake plant: each estimator (fitted on data explored on the plant) reaches
the line start at the contact height and scans the line at the set speed."""

from __future__ import annotations

import numpy as np
import pytest

from common.schemas import Stage, Target
from services.servo import closed_loop
from services.servo.config import ServoConfig
from services.servo.jacobian import fit_estimator
from services.servo.jacobian.collect import ExploreConfig, PlantLink, collect
from services.servo.plant import FakePlant, PlantConfig

from .conftest import make_controller


@pytest.fixture(scope="module")
def explored():
    plant = FakePlant(PlantConfig(seed=11))
    data, raw = collect(PlantLink(plant), ExploreConfig(episodes=12, seed=11))
    return data, raw


def line_px(plant: FakePlant, a: list[float], b: list[float]) -> Target:
    p0 = plant.camera.project(np.array(a))
    p1 = plant.camera.project(np.array(b))
    return Target([float(x) for x in p0], [float(x) for x in p1], 5.0, "L")


def test_exploration_recorded_a_usable_data_set(explored) -> None:
    data, raw = explored
    assert len(data) > 300
    assert len(raw.segments) == 12 * 10
    # heights from pressed-in to well above the surface were visited
    plant = FakePlant(PlantConfig())
    h = np.array([(x[2] - plant.surface_z(x[0], x[1])) * 1000 for x in data.x])
    assert h.min() < 2.0 and h.max() > 25.0
    # and the rates agree with the plant's camera: s_dot ≈ J v on the tip rows
    cam = plant.camera
    pred = np.stack([cam.point_jacobian(s[:2], float(cam.depth_m(x[None])[0])) @ v
                     for s, x, v in zip(data.s, data.x, data.v, strict=True)])
    assert np.median(np.linalg.norm(pred - data.s_dot[:, :2], axis=1)) < 3.0


@pytest.mark.parametrize("method", ["gmm-lls", "kmeans-lls", "analytic"])
def test_closed_loop_approach_and_scan(method: str, explored) -> None:
    data, _ = explored
    est = fit_estimator(method, data.s, data.s_dot, data.v, data.x, n_clusters=6)
    plant = FakePlant(PlantConfig(seed=5, start_pos_m=[0.585, -0.015, 0.13]))
    ctl = make_controller(plant, ServoConfig(), est)
    target = line_px(plant, [0.6, 0.0, 0.1], [0.625, 0.01, 0.1])
    trace = closed_loop.run(ctl, plant, target, max_s=30.0)
    m = closed_loop.metrics(trace)
    assert m["final_stage"] == Stage.DONE, ctl.reason
    assert m["approach_time_s"] < 8.0
    assert m["approach_end_err_px"] <= 2.5
    assert abs(m["approach_end_height_mm"]) <= 0.8
    assert m["scan_err_tip_px_p90"] < 3.0 and m["scan_err_light_px_p90"] < 3.0
    assert m["scan_speed_mm_s_mean"] == pytest.approx(5.0, rel=0.1)
    assert m["scan_speed_mm_s_std"] < 1.0
    assert m["scan_height_mm_absmax"] < 1.5
    # the probe ended up at the line's end, then retracted upwards
    end_px = np.array(target.end_px)
    scan = [i for i, s in enumerate(trace.stage) if s == Stage.SCAN]
    assert np.linalg.norm(np.array(trace.features_px[scan[-1]][:2]) - end_px) < 3.0
    assert trace.pos_m[-1][2] > trace.pos_m[scan[-1]][2] + 0.015


def test_scan_speed_follows_the_target_speed() -> None:
    plant = FakePlant(PlantConfig(seed=6, start_pos_m=[0.6, 0.0, 0.105]))
    from .conftest import plant_estimator

    ctl = make_controller(plant, ServoConfig(), plant_estimator(plant))
    target = line_px(plant, [0.6, 0.0, 0.1], [0.64, 0.0, 0.1])
    target.speed_mm_s = 8.0
    m = closed_loop.metrics(closed_loop.run(ctl, plant, target, max_s=30.0))
    assert m["final_stage"] == Stage.DONE
    assert m["scan_speed_mm_s_mean"] == pytest.approx(8.0, rel=0.1)


@pytest.mark.parametrize("bias_px", [1.5, -1.5])
def test_without_height_compensation_the_contact_height_is_missed(bias_px: float) -> None:
    """The seed's ablation. A tip detector biased by 1.5 px along v makes visual servoing alone
    settle above the surface (bias down) or press into it (bias up); height compensation holds
    the contact height whatever the bias."""
    from .conftest import plant_estimator

    def heights_mm(cfg: ServoConfig) -> np.ndarray:
        p = FakePlant(PlantConfig(seed=7, start_pos_m=[0.6, 0.0, 0.13]))
        ctl = make_controller(p, cfg, plant_estimator(p))
        orig = p.ideal_features
        p.ideal_features = lambda: orig() + np.array([0.0, bias_px, 0.0, 0.0])  # type: ignore[method-assign]
        tr = closed_loop.run(ctl, p, line_px(p, [0.6, 0.0, 0.1], [0.62, 0.0, 0.1]), max_s=6.0)
        return np.asarray(tr.height_mm)

    no_hc = ServoConfig()
    no_hc.mixer.height_compensation = False  # the config switch: visual servo alone
    with_hc = heights_mm(ServoConfig())
    assert abs(with_hc[-60:].mean()) < 0.5 and with_hc.min() > -1.0
    h = heights_mm(no_hc)
    if bias_px > 0:
        assert h[-60:].mean() > 0.7  # stays above the contact plane
    else:
        assert h.min() < -2.0  # over-compresses (here until servo's press limit aborts)


@pytest.mark.parametrize("consistent_px", [1.5, 0.0])
def test_a_tip_detector_biased_in_contact_still_settles_with_the_light_on_the_start(consistent_px: float) -> None:
    """On unseen tissue the tip detector was seen 7 px off in v in contact while the light centre
    was right: with equal weights both features rest 3.5 px from the line start and the approach
    never settles (four lamb-liver timeouts); weighting the tip down by its disagreement with the
    light puts the true light point on the start and the approach ends."""
    from .conftest import plant_estimator

    p = FakePlant(PlantConfig(seed=7, start_pos_m=[0.6, 0.0, 0.13]))
    cfg = ServoConfig()
    cfg.mixer.consistent_px = consistent_px
    cfg.stages.approach_timeout_s = 10.0
    ctl = make_controller(p, cfg, plant_estimator(p))
    truth = p.ideal_features
    bias = np.array([0.0, -7.0, 0.0, 0.0])
    p.ideal_features = lambda: truth() + (bias if p.height_mm() < 1.0 else 0.0)  # type: ignore[method-assign]
    target = line_px(p, [0.6, 0.0, 0.1], [0.62, 0.0, 0.1])
    tr = closed_loop.run(ctl, p, target, max_s=14.0)
    reached_scan = Stage.SCAN in tr.stage
    if consistent_px == 0.0:
        assert not reached_scan and ctl.reason.startswith("approach timed out")
        return
    assert reached_scan, ctl.reason
    i = tr.stage.index(Stage.SCAN)
    x, y, _ = tr.pos_m[i]
    light_true = p.camera.project(np.array([x, y, p.surface_z(x, y)]))
    assert np.linalg.norm(light_true - np.array(target.start_px)) <= 1.2
    assert tr.t_s[i] - tr.t_s[0] < 6.0

