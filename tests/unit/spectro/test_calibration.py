"""Dark/white references: bad ones are refused with a reason, good ones stored and reloaded."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from common.errors import CalibrationError
from services.spectro.calibration import (
    Band,
    CalibrationStore,
    acquire_reference,
    load_reference,
    save_reference,
)
from services.spectro.config import CalibrationConfig, SimSpectrometerConfig
from services.spectro.sim import SimSpectrometer


@pytest.fixture
def sim() -> SimSpectrometer:
    return SimSpectrometer(SimSpectrometerConfig(seed=1), integration_time_us=20000)


@pytest.fixture
def store(sim, tmp_path) -> CalibrationStore:
    band = Band.of(sim.info.wavelength_nm, 468.0, 720.0)
    return CalibrationStore(CalibrationConfig(dir=str(tmp_path), averages=3), sim.info, band)


def _take(sim: SimSpectrometer, kind: str, store: CalibrationStore, n: int = 3):
    return acquire_reference(sim, kind, n, band=store.checker.band)


def test_good_pair_is_accepted_stored_and_reloaded(sim, store, tmp_path):
    store.accept(_take(sim, "dark", store), 20000)
    store.accept(_take(sim, "white", store), 20000)
    dark, white = store.pair(20000)
    assert (tmp_path / "dark.npz").exists() and (tmp_path / "white.json").exists()
    again = CalibrationStore(store.cfg, sim.info, store.checker.band)
    again.load(20000)
    d2, w2 = again.pair(20000)
    np.testing.assert_array_equal(d2.counts, dark.counts)
    assert w2.integration_time_us == 20000 and w2.device == sim.info.device_id and w2.taken_utc


def test_no_pair_without_both_references(sim, store):
    assert store.pair(20000) is None
    store.accept(_take(sim, "dark", store), 20000)
    assert store.pair(20000) is None


def test_white_before_dark_is_refused(sim, store):
    with pytest.raises(CalibrationError, match="dark reference first"):
        store.accept(_take(sim, "white", store), 20000)


def test_saturated_white_is_refused(sim, store):
    sim.set_integration_time_us(60000)
    sim.read_counts()  # the stale exposure
    store.accept(_take(sim, "dark", store), 60000)
    with pytest.raises(CalibrationError, match="saturated"):
        store.accept(_take(sim, "white", store), 60000)
    assert store.pair(60000) is None


def test_white_not_above_dark_is_refused(sim, store):
    store.accept(_take(sim, "dark", store), 20000)
    with sim.reference_conditions("dark"):  # "white" taken with the lamp off
        fake_white = replace(_take(sim, "dark", store), kind="white")
    with pytest.raises(CalibrationError, match="white <= dark"):
        store.accept(fake_white, 20000)


def test_weak_white_is_refused(sim, tmp_path):
    band = Band.of(sim.info.wavelength_nm, 468.0, 720.0)
    strict = CalibrationStore(CalibrationConfig(dir=str(tmp_path), min_white_signal_counts=1e6), sim.info, band)
    strict.accept(acquire_reference(sim, "dark", 3, band=band), 20000)
    with pytest.raises(CalibrationError, match="too weak"):
        strict.accept(acquire_reference(sim, "white", 3, band=band), 20000)


def test_lit_dark_is_refused(sim, store):
    lit = replace(_take(sim, "white", store), kind="dark")
    with pytest.raises(CalibrationError, match="looks lit"):
        store.accept(lit, 20000)


def test_wrong_length_integration_time_and_device_are_refused(sim, store):
    dark = _take(sim, "dark", store)
    short = replace(dark, counts=dark.counts[:1000], wavelength_nm=dark.wavelength_nm[:1000])
    with pytest.raises(CalibrationError, match="wrong length"):
        store.accept(short, 20000)
    with pytest.raises(CalibrationError, match="wrong integration time"):
        store.accept(dark, 30000)
    with pytest.raises(CalibrationError, match="taken on"):
        store.accept(replace(dark, device="OTHER:1"), 20000)
    with pytest.raises(CalibrationError, match="non-finite"):
        store.accept(replace(dark, counts=np.full_like(dark.counts, np.nan)), 20000)


def test_stored_references_at_another_integration_time_are_not_used(sim, store):
    store.accept(_take(sim, "dark", store), 20000)
    store.accept(_take(sim, "white", store), 20000)
    later = CalibrationStore(store.cfg, sim.info, store.checker.band)
    later.load(30000)
    assert later.pair(30000) is None
    assert "integration time" in later.problems["dark"]
    assert "integration time" in later.problems["white"]


def test_new_dark_at_new_integration_time_discards_the_old_white(sim, store):
    store.accept(_take(sim, "dark", store), 20000)
    store.accept(_take(sim, "white", store), 20000)
    sim.set_integration_time_us(10000)
    sim.read_counts()
    store.accept(_take(sim, "dark", store), 10000)
    assert "white" not in store.refs and "discarded" in store.problems["white"]


def test_unreadable_stored_reference_is_a_calibration_error(sim, store, tmp_path):
    save_reference(_take(sim, "dark", store), tmp_path)
    (tmp_path / "dark.json").write_text("{not json")
    with pytest.raises(CalibrationError, match="unreadable"):
        load_reference("dark", tmp_path)
    assert load_reference("white", tmp_path) is None


def test_unknown_kind_is_refused(sim):
    with pytest.raises(CalibrationError):
        acquire_reference(sim, "grey", 1)
