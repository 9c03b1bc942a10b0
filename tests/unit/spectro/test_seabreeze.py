"""The seabreeze backend at the python-seabreeze API boundary (seatease emulator and fakes)."""

from __future__ import annotations

import subprocess
import sys
import types
from dataclasses import replace

import numpy as np
import pytest

from common.bus import FakeBus
from common.errors import CalibrationError, ConfigError
from services.spectro import seabreeze_backend
from services.spectro.config import SeabreezeConfig
from services.spectro.device import SpectrometerError
from services.spectro.seabreeze_backend import SeabreezeSpectrometer
from services.spectro.service import bootstrap

seatease_spectrometers = pytest.importorskip("seatease.spectrometers")


@pytest.fixture
def emulated():
    spec = SeabreezeSpectrometer(SeabreezeConfig(), spectrometers=seatease_spectrometers, integration_time_us=3000)
    yield spec
    spec.close()


def test_emulated_device_reads_counts_with_its_calibration(emulated):
    info = emulated.info
    assert info.pixels == 4096 and info.model == "USB2000-esk"
    assert info.min_integration_time_us == 3000 and info.max_counts == 4000
    counts = emulated.read_counts()
    assert counts.shape == (4096,) and counts.dtype == np.float64
    assert counts.max() <= info.max_counts
    assert emulated.integration_time_us() == 3000


def test_integration_time_outside_the_limits_is_refused(emulated):
    with pytest.raises(ConfigError):
        emulated.set_integration_time_us(10)


def test_without_lamp_control_the_operator_switches_the_light(emulated):
    with emulated.reference_conditions("dark") as note:
        assert "operator" in note
    with emulated.reference_conditions("white") as note:
        assert "Spectralon" in note


def test_service_on_the_emulator_refuses_a_white_equal_to_dark(spectro_cfg):
    # seatease cannot switch its "lamp": dark and white see the same light, white <= dark
    spec = SeabreezeSpectrometer(spectrometers=seatease_spectrometers, integration_time_us=3000)
    cfg = replace(spectro_cfg, backend="seabreeze", integration_time_us=3000, discard_after_change=1,
                  processing=replace(spectro_cfg.processing, band_min_nm=480.0, band_max_nm=520.0),
                  calibration=replace(spectro_cfg.calibration, averages=2))
    svc = bootstrap(cfg, bus=FakeBus(), spectrometer=spec)
    try:
        svc.start()
        svc.calibrate("dark")
        with pytest.raises(CalibrationError, match="white <= dark"):
            svc.calibrate("white")
        assert not svc.calibrated
    finally:
        svc.close()


class _FakeLamp:
    def __init__(self) -> None:
        self.calls: list[bool] = []

    def enable_lamp(self, state: bool) -> None:
        self.calls.append(state)


class _FakeSpec:
    """A python-seabreeze Spectrometer double with a strobe lamp and a failing read."""

    lamp = _FakeLamp()
    fail = False

    def __init__(self) -> None:
        self.model, self.serial_number, self.max_intensity = "FLAME-S", "FLMS0001", 65535.0
        self.integration_time_micros_limits = (1000, 65_000_000)
        self.features = {"strobe_lamp": [self.lamp], "spectrometer": []}
        self.f = types.SimpleNamespace(spectrometer=types.SimpleNamespace(
            get_electric_dark_pixel_indices=lambda: [6, 7, 8]))
        self.set_us: list[int] = []

    @classmethod
    def from_serial_number(cls, serial=None):
        return cls()

    def wavelengths(self):
        return np.linspace(340, 1030, 2048)

    def integration_time_micros(self, us):
        self.set_us.append(us)

    def intensities(self, correct_dark_counts=False, correct_nonlinearity=False):
        if self.fail:
            raise RuntimeError("USB transfer timed out")
        return np.full(2048, 1500.0)

    def close(self):
        pass


def test_lamp_is_switched_off_for_dark_and_on_again():
    spec = SeabreezeSpectrometer(spectrometers=types.SimpleNamespace(Spectrometer=_FakeSpec),
                                 integration_time_us=20000)
    assert spec.info.electric_dark_pixels == (6, 7, 8) and spec._spec.set_us == [20000]
    with spec.reference_conditions("dark") as note:
        assert "lamp switched off" in note
        assert _FakeSpec.lamp.calls == [False]
    assert _FakeSpec.lamp.calls == [False, True]


def test_library_errors_become_spectrometer_errors():
    spec = SeabreezeSpectrometer(spectrometers=types.SimpleNamespace(Spectrometer=_FakeSpec))
    spec._spec.fail = True
    with pytest.raises(SpectrometerError, match="USB transfer"):
        spec.read_counts()

    class NoDevice:
        @classmethod
        def from_serial_number(cls, serial=None):
            raise RuntimeError("No unopened device found.")

    with pytest.raises(SpectrometerError, match="cannot open"):
        SeabreezeSpectrometer(spectrometers=types.SimpleNamespace(Spectrometer=NoDevice))


def test_seabreeze_use_is_called_before_spectrometers_is_imported(monkeypatch):
    order: list[str] = []
    fake = types.ModuleType("seabreeze")
    fake.use = lambda backend: order.append(f"use:{backend}")

    def module_getattr(name: str):
        if name == "spectrometers":
            order.append("import spectrometers")
            return seatease_spectrometers
        raise AttributeError(name)

    fake.__getattr__ = module_getattr
    monkeypatch.setitem(sys.modules, "seabreeze", fake)
    monkeypatch.delitem(sys.modules, "seabreeze.spectrometers", raising=False)
    mod = seabreeze_backend.import_spectrometers("pyseabreeze")
    assert mod is seatease_spectrometers
    assert order == ["use:pyseabreeze", "import spectrometers"]


def test_seabreeze_is_not_imported_unless_the_backend_is_used():
    code = ("import argparse, sys, services.spectro.service, services.spectro.seabreeze_backend;"
            "from drs_scan.commands import spectro;"
            "spectro.register(argparse.ArgumentParser().add_subparsers());"
            "print('seabreeze' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "False"
