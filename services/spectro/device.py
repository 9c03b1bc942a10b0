"""The spectrometer interface the spectro service is written against.

Two implementations: :class:`services.spectro.sim.SimSpectrometer` (physical forward model fed
by simulation truth) and :class:`services.spectro.seabreeze_backend.SeabreezeSpectrometer` (an
Ocean Insight device through python-seabreeze). The service, the calibration and the CLI only
see :class:`Spectrometer`.

Counts are raw detector counts (float64 array, one value per pixel, 0..``max_counts``), for one
exposure at the current integration time, with no dark or non-linearity correction.
"""

from __future__ import annotations

from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from common.errors import DrsError
from common.schemas import SimTruth


class SpectrometerError(DrsError):
    """The spectrometer failed or returned something unusable (no device, wrong shape)."""


#: Reference kinds accepted by :meth:`Spectrometer.reference_conditions` and calibration.
REFERENCE_KINDS = ("dark", "white")


@dataclass(frozen=True)
class DeviceInfo:
    """What identifies a spectrometer and bounds its settings.

    ``wavelength_nm`` (pixels,) is the wavelength calibration of each pixel;
    ``electric_dark_pixels`` are indices of masked (never lit) pixels, possibly empty.
    """

    model: str
    serial: str
    wavelength_nm: np.ndarray
    max_counts: float
    min_integration_time_us: int
    max_integration_time_us: int
    electric_dark_pixels: tuple[int, ...] = field(default_factory=tuple)

    @property
    def pixels(self) -> int:
        """Number of detector pixels."""
        return int(self.wavelength_nm.shape[0])

    @property
    def device_id(self) -> str:
        """``model:serial``, the name stored with references and spectra."""
        return f"{self.model}:{self.serial}"


class Spectrometer(Protocol):
    """A spectrometer with its light source and probe."""

    @property
    def info(self) -> DeviceInfo:
        """Identity, wavelength calibration and limits."""

    def integration_time_us(self) -> int:
        """Current integration time, µs."""

    def set_integration_time_us(self, integration_time_us: int) -> None:
        """Set the integration time (µs); raises ConfigError outside the device limits.

        The first reading(s) after a change may still use the old setting (python-seabreeze
        issues 110 and 177): the caller discards them.
        """

    def read_counts(self) -> np.ndarray:
        """One exposure: raw counts (pixels,), float64."""

    def reference_conditions(self, kind: str) -> AbstractContextManager[str]:
        """Context in which readings are a ``kind`` reference (``dark``: light off;
        ``white``: probe on the Spectralon tile). Yields a note saying how the condition was
        met (or what the operator must have done)."""

    def close(self) -> None:
        """Release the device."""


@runtime_checkable
class TruthConsumer(Protocol):
    """A spectrometer that needs simulation truth (the sim backend): the service feeds it every
    :class:`SimTruth` it receives, in order."""

    def update_truth(self, truth: SimTruth) -> None:
        """Take the contact state at ``truth.stamp_ns`` (robot clock)."""


def check_counts(counts: np.ndarray, info: DeviceInfo) -> np.ndarray:
    """Return ``counts`` as float64 (pixels,); raise SpectrometerError on a wrong shape."""
    arr = np.asarray(counts, dtype=np.float64)
    if arr.shape != (info.pixels,):
        raise SpectrometerError(f"device returned {arr.shape} counts, expected ({info.pixels},)")
    return arr
