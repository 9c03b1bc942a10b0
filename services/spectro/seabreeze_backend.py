"""A real Ocean Insight spectrometer through python-seabreeze (optional extra ``seabreeze``).

python-seabreeze is imported lazily, only when this backend is built: ``seabreeze.use(backend)``
first, then ``seabreeze.spectrometers`` (the order the library requires). Tests pass the
``seatease`` emulator's ``spectrometers`` module (same API) or a fake in its place.

Backends: ``cseabreeze`` (compiled, the default) or ``pyseabreeze`` (pure Python over pyusb and
libusb; ``pip install 'drs-scan[seabreeze]'`` brings both). The lamp is switched on at open on a
device with a ``strobe_lamp`` feature (``lamp_on_open``), and its ``continuous_strobe`` runs at
``strobe_period_us`` when configured. After an integration-time change the first exposure(s)
still carry the old setting (the device's stale first spectrum): the service discards
``discard_after_change`` reads (:class:`services.spectro.service.SpectroService`).

Dark reference: the lamp is switched off through the device's ``strobe_lamp`` feature or closed
with its ``shutter`` where it has one; otherwise the operator must switch the halogen source off
(the reply says so). White reference: the operator holds the probe on the Spectralon tile.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager
from types import ModuleType
from typing import Any, Literal

import numpy as np

from common.errors import ConfigError

from .config import SeabreezeConfig
from .device import REFERENCE_KINDS, DeviceInfo, SpectrometerError, check_counts

log = logging.getLogger(__name__)


def import_spectrometers(backend: Literal["cseabreeze", "pyseabreeze"]) -> ModuleType:
    """``seabreeze.use(backend)`` then import ``seabreeze.spectrometers`` (lazy, on demand)."""
    try:
        import seabreeze
    except ImportError as exc:
        raise SpectrometerError(
            "python-seabreeze is not installed: pip install 'drs-scan[seabreeze]'") from exc
    seabreeze.use(backend)
    from seabreeze import spectrometers

    return spectrometers


class SeabreezeSpectrometer:
    """:class:`~services.spectro.device.Spectrometer` over a python-seabreeze ``Spectrometer``.

    ``spectrometers``: a module with the ``seabreeze.spectrometers`` API (default: imported
    with :func:`import_spectrometers`). ``integration_time_us`` is set on open (default: the
    device's minimum). Library errors are re-raised as SpectrometerError.
    """

    def __init__(self, cfg: SeabreezeConfig | None = None, *, spectrometers: ModuleType | None = None,
                 integration_time_us: int | None = None) -> None:
        self.cfg = cfg or SeabreezeConfig()
        mod = spectrometers if spectrometers is not None else import_spectrometers(self.cfg.backend)
        try:
            self._spec = mod.Spectrometer.from_serial_number(self.cfg.serial or None)
            wavelengths = np.asarray(self._spec.wavelengths(), dtype=np.float64)
            lo, hi = self._spec.integration_time_micros_limits
            dark_px = self._spec.f.spectrometer.get_electric_dark_pixel_indices()
            self._info = DeviceInfo(
                model=str(self._spec.model), serial=str(self._spec.serial_number), wavelength_nm=wavelengths,
                max_counts=float(self._spec.max_intensity), min_integration_time_us=int(lo),
                max_integration_time_us=int(hi), electric_dark_pixels=tuple(int(i) for i in dark_px),
            )
        except Exception as exc:  # any seabreeze/USB failure opening the device
            raise SpectrometerError(f"cannot open spectrometer {self.cfg.serial or '(first)'}: {exc}") from exc
        self._integration_us = int(lo)
        self.set_integration_time_us(int(lo) if integration_time_us is None else integration_time_us)
        self._lamp = self._feature("strobe_lamp")
        self._shutter = self._feature("shutter")
        self._strobe = self._feature("continuous_strobe")
        self._set_up_light()
        log.info("opened %s (%d pixels, %.1f-%.1f nm)", self._info.device_id, self._info.pixels,
                 wavelengths[0], wavelengths[-1])

    def _feature(self, name: str) -> Any | None:
        feats = self._spec.features.get(name) or []
        return feats[0] if feats else None

    def _set_up_light(self) -> None:
        """Lamp on (``lamp_on_open``, strobe_lamp devices) and the continuous strobe, if configured."""
        period = int(self.cfg.strobe_period_us)
        if period > 0 and self._strobe is None:
            raise ConfigError(f"seabreeze.strobe_period_us={period} but {self._info.device_id} has no "
                              "continuous_strobe feature (set it to 0)")
        try:
            if self._lamp is not None and self.cfg.lamp_on_open:
                self._lamp.enable_lamp(True)
            if period > 0 and self._strobe is not None:
                self._strobe.set_period_micros(period)
                self._strobe.set_enable(True)
        except Exception as exc:  # seabreeze raises its own SeaBreezeError
            raise SpectrometerError(f"cannot set up the lamp/strobe of {self._info.device_id}: {exc}") from exc

    @property
    def light_control(self) -> str:
        """How this device switches the light for a dark reference: ``strobe_lamp``, ``shutter``
        or ``operator`` (it cannot: the operator switches the halogen source off)."""
        if self._lamp is not None:
            return "strobe_lamp"
        return "shutter" if self._shutter is not None else "operator"

    @property
    def info(self) -> DeviceInfo:
        """Identity, wavelength calibration and limits read from the device."""
        return self._info

    def integration_time_us(self) -> int:
        """Integration time last set, µs."""
        return self._integration_us

    def set_integration_time_us(self, integration_time_us: int) -> None:
        """Set the integration time (µs) on the device."""
        us = int(integration_time_us)
        if not self._info.min_integration_time_us <= us <= self._info.max_integration_time_us:
            raise ConfigError(f"integration time {us} us outside {self._info.min_integration_time_us}.."
                              f"{self._info.max_integration_time_us} us of {self._info.device_id}")
        try:
            self._spec.integration_time_micros(us)
        except Exception as exc:  # seabreeze raises its own SeaBreezeError
            raise SpectrometerError(f"cannot set integration time {us} us: {exc}") from exc
        self._integration_us = us

    def read_counts(self) -> np.ndarray:
        """One exposure (blocks for the integration time)."""
        try:
            counts = self._spec.intensities(correct_dark_counts=self.cfg.correct_dark_counts,
                                            correct_nonlinearity=self.cfg.correct_nonlinearity)
        except Exception as exc:  # seabreeze raises its own SeaBreezeError
            raise SpectrometerError(f"reading {self._info.device_id} failed: {exc}") from exc
        return check_counts(counts, self._info)

    @contextmanager
    def reference_conditions(self, kind: str) -> Iterator[str]:
        """Dark: lamp off (strobe_lamp or shutter feature, else the operator); white: the
        operator has put the probe on the Spectralon tile."""
        if kind not in REFERENCE_KINDS:
            raise ConfigError(f"unknown reference kind {kind!r} (want one of {REFERENCE_KINDS})")
        if kind == "white":
            yield "operator: probe on the Spectralon tile at the standard contact height"
            return
        if self._lamp is not None:
            self._lamp.enable_lamp(False)
            try:
                yield "device: lamp switched off (strobe_lamp)"
            finally:
                self._lamp.enable_lamp(True)
        elif self._shutter is not None:
            self._shutter.set_shutter_open(False)
            try:
                yield "device: shutter closed"
            finally:
                self._shutter.set_shutter_open(True)
        else:
            yield "operator: light source switched off (the device cannot switch it)"

    def close(self) -> None:
        """Close the device."""
        try:
            self._spec.close()
        except Exception as exc:  # closing a device that is gone
            log.warning("closing %s: %s", self._info.device_id, exc)
