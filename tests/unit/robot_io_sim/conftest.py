"""Fixtures for the MuJoCo twin tests: one twin per test module (compiling and creating the
OpenGL contexts costs a fraction of a second), reset before every test."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from services.robot_io.sim import MujocoTwin, TwinConfig


@pytest.fixture(scope="module")
def shared_twin() -> Iterator[MujocoTwin]:
    with MujocoTwin(TwinConfig()) as twin:
        yield twin


@pytest.fixture
def twin(shared_twin: MujocoTwin) -> MujocoTwin:
    shared_twin.reset()
    return shared_twin


def above(twin: MujocoTwin, sample_id: str, height_mm: float, dx_m: float = 0.0, dy_m: float = 0.0) -> np.ndarray:
    """A tip position ``height_mm`` above the rest surface near the centre of ``sample_id``."""
    cx, cy = twin.samples[sample_id].centre_xy_m
    x, y = cx + dx_m, cy + dy_m
    return np.array([x, y, twin.surface_z_m(x, y) + height_mm / 1000.0])
