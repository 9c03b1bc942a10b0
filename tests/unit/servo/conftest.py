"""Fixtures for servo unit tests: a fake plant, a controller on the plant's clock."""

from __future__ import annotations

import numpy as np
import pytest

from services.servo.config import ServoConfig
from services.servo.controller import ServoController
from services.servo.jacobian.analytic import AnalyticJacobian
from services.servo.plant import FakePlant, PlantConfig


def plant_estimator(plant: FakePlant) -> AnalyticJacobian:
    """The analytic model on the plant's own camera at the workspace depth."""
    return AnalyticJacobian(plant.camera, float(plant.camera.depth_m(np.array([plant.cfg.start_pos_m]))[0]))


def make_controller(plant: FakePlant, cfg: ServoConfig | None = None, estimator=None) -> ServoController:
    """A controller whose wall clock is the plant's clock (so robot-lost checks are deterministic)."""
    ctl = ServoController(cfg or ServoConfig(), estimator or plant_estimator(plant),
                          wall_clock=lambda: plant.t_ns / 1e9)
    ctl.set_robot_alive(True)
    return ctl


@pytest.fixture
def plant() -> FakePlant:
    return FakePlant(PlantConfig(seed=3))
