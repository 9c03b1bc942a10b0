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


def test_lamp_is_switched_off_for_dark_and_on_again(monkeypatch):
    monkeypatch.setattr(_FakeSpec, "lamp", _FakeLamp())  # a lamp of this test's own
    spec = SeabreezeSpectrometer(spectrometers=types.SimpleNamespace(Spectrometer=_FakeSpec),
                                 integration_time_us=20000)
    assert spec.info.electric_dark_pixels == (6, 7, 8) and spec._spec.set_us == [20000]
    assert _FakeSpec.lamp.calls == [True]  # switched on at open (lamp_on_open)
    with spec.reference_conditions("dark") as note:
        assert "lamp switched off" in note
        assert _FakeSpec.lamp.calls == [True, False]
    assert _FakeSpec.lamp.calls == [True, False, True]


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


class _FakeStrobe:
    def __init__(self) -> None:
        self.calls: list[tuple[str, int | bool]] = []

    def set_period_micros(self, period_micros: int) -> None:
        self.calls.append(("period", period_micros))

    def set_enable(self, strobe_enable: bool) -> None:
        self.calls.append(("enable", strobe_enable))


def _fake_module(strobe: _FakeStrobe | None) -> types.SimpleNamespace:
    class Spec(_FakeSpec):
        lamp = _FakeLamp()

        def __init__(self) -> None:
            super().__init__()
            self.features = {"strobe_lamp": [self.lamp], "continuous_strobe": [strobe] if strobe else []}

    return types.SimpleNamespace(Spectrometer=Spec)


def test_lamp_is_switched_on_at_open_and_the_strobe_runs_where_the_device_has_it():
    strobe = _FakeStrobe()
    spec = SeabreezeSpectrometer(SeabreezeConfig(strobe_period_us=50_000), spectrometers=_fake_module(strobe))
    assert spec._spec.lamp.calls == [True] and spec.light_control == "strobe_lamp"
    assert strobe.calls == [("period", 50_000), ("enable", True)]
    off = SeabreezeSpectrometer(SeabreezeConfig(lamp_on_open=False), spectrometers=_fake_module(None))
    assert off._spec.lamp.calls == []
    with pytest.raises(ConfigError, match="continuous_strobe"):
        SeabreezeSpectrometer(SeabreezeConfig(strobe_period_us=50_000), spectrometers=_fake_module(None))


def test_emulator_without_light_control_says_the_operator_switches_it(emulated):
    assert emulated.light_control == "operator"


def test_stale_first_spectra_are_discarded_after_an_integration_change_on_the_emulator(spectro_cfg):
    spec = SeabreezeSpectrometer(spectrometers=seatease_spectrometers, integration_time_us=3000)
    reads: list[int] = []
    real_read = spec.read_counts

    def counting_read() -> np.ndarray:
        reads.append(spec.integration_time_us())
        return real_read()

    spec.read_counts = counting_read  # type: ignore[method-assign]
    cfg = replace(spectro_cfg, backend="seabreeze", integration_time_us=3000, discard_after_change=2)
    svc = bootstrap(cfg, bus=FakeBus(), spectrometer=spec)
    try:
        before = svc.counters.discarded_stale
        reply = svc._cmd_integration({"integration_time_us": 6000})
        assert reply.ok and reply.data["integration_time_us"] == 6000
        assert svc.counters.discarded_stale - before == 2  # the two exposures after the change are dropped
        assert reads[-2:] == [6000, 6000] and spec._spec.integration_time_micros_limits[0] <= 6000
        again = svc._cmd_integration({"integration_time_us": 6000})  # no change: nothing discarded
        assert again.ok and svc.counters.discarded_stale - before == 2
        assert svc.status()["light_control"] == "operator"  # seatease cannot switch its light
    finally:
        svc.close()


def test_pyseabreeze_backend_runs_the_real_library_over_pyusb():
    """``seabreeze.use('pyseabreeze')``: device discovery through pyusb/libusb (no device here),
    and opening then fails with a SpectrometerError, not an import or USB-backend error."""
    pytest.importorskip("usb.core")
    code = ("from services.spectro.seabreeze_backend import import_spectrometers, SeabreezeSpectrometer;"
            "from services.spectro.config import SeabreezeConfig;"
            "from services.spectro.device import SpectrometerError;"
            "mod = import_spectrometers('pyseabreeze');"
            "from seabreeze.backends import get_backend; print('backend', get_backend().__name__);"
            "print('devices', len(mod.list_devices()));"
            "\ntry:\n SeabreezeSpectrometer(SeabreezeConfig(backend='pyseabreeze'))\n"
            "except SpectrometerError as exc:\n print('error', exc)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "backend seabreeze.pyseabreeze" in out.stdout
    assert "devices 0" in out.stdout and "error cannot open spectrometer" in out.stdout
