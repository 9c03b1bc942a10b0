"""Fixtures of the spectro unit tests: calibrated sim spectrometers and service configs."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from services.spectro.config import SpectroConfig
from services.spectro.scenarios import CalibratedSim, calibrated_sim


@pytest.fixture(scope="module")
def ideal() -> CalibratedSim:
    """A noise-free sim with its references (module-scoped: the tests only read it)."""
    return calibrated_sim(0, noise=False)


@pytest.fixture
def noisy() -> CalibratedSim:
    """A noisy sim with its references (fresh per test: its noise stream advances)."""
    return calibrated_sim(0)


@pytest.fixture
def spectro_cfg(tmp_path: Path) -> SpectroConfig:
    """Service config writing calibration and recording under ``tmp_path``."""
    base = SpectroConfig()
    return replace(
        base,
        calibration=replace(base.calibration, dir=str(tmp_path / "cal"), averages=3),
        recording=replace(base.recording, path=str(tmp_path / "session.mcap")),
    )
