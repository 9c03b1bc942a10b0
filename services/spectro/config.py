"""Typed configuration of the spectro service (defaults mirrored in ``deploy/spectro.yaml``).

Units are in field names. Values marked **assumption** are modelling choices (see
``docs/spectro.md``), not measurements.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


@dataclass
class ProbeConfig:
    """The fibre probe of the sim backend.

    Two fibres (source, detector) of core radius ``fibre_core_radius_mm`` at centre distance
    ``source_detector_mm`` (**assumption** 1.0 mm), numerical aperture ``na`` (0.22, REFERENCE.md),
    in a tip of radius ``tip_radius_mm`` (6.35 mm probe: 1 N ≈ 32 kPa). ``face_n`` is the
    refractive index of the probe face the tissue touches in contact (**assumption** 1.46: fused
    silica cores, index-matched epoxy); the Monte Carlo table (``table_path``, empty: the shipped
    ``services/spectro/data/mc_reflectance.npz``) was built for this NA and face index.
    ``points_per_fibre`` sets the quadrature over each fibre face, reduced to
    ``pair_quantiles`` representative source–detector distances. ``specular_lobe_deg`` widens
    the mirror reflection of a wet, slightly rough surface (**assumption**).
    ``white_r_mm2`` is the effective diffuse reflectance (mm⁻²) of the ~99 % Spectralon tile seen
    by the probe in contact, taken as a Lambertian emitter into the face (collected fraction
    ``A_f (NA / face_n)² white_r_mm2``): it fixes the absolute level of ``mu_drs``
    (**assumption**, fitted).
    """

    fibre_core_radius_mm: float = 0.2
    source_detector_mm: float = 1.0
    na: float = 0.22
    face_n: float = 1.46
    tip_radius_mm: float = 3.175
    points_per_fibre: int = 96
    pair_quantiles: int = 48
    specular_lobe_deg: float = 15.0
    white_r_mm2: float = 0.06
    table_path: str = ""


@dataclass
class MarginConfig:
    """The margin scene of the twin: a tumour-like inclusion inside one sample (**assumption**).

    Disabled by default. Where enabled, the spectra of ``sample_id`` come from the tumour optics
    of :mod:`services.spectro.margin` inside a closed curve of the sample frame (mm, origin at the
    sample centre, world axes): ``r(theta) = radius_mm (1 + sum a cos(k theta + phase))`` around
    ``centre_mm``, ``harmonics`` rows ``[k, a, phase_rad]``. The inclusion lies under an unchanged
    surface: the cameras do not see it, only the spectra do.
    """

    enabled: bool = False
    sample_id: str = "lamb_liver"
    centre_mm: list[float] = field(default_factory=lambda: [3.0, -2.0])
    radius_mm: float = 13.0
    harmonics: list[list[float]] = field(default_factory=lambda: [[3.0, 0.15, 0.4], [5.0, 0.06, 1.9]])


@dataclass
class SimSpectrometerConfig:
    """The simulated spectrometer (Flame-S-like detector, REFERENCE.md "Light source and
    spectrometer"): pixels, wavelength polynomial ``lambda(p) = c0 + c1 p + c2 p^2`` (nm),
    resolution, offset and its fixed pattern, gain, read noise, dark current, saturation.

    The lamp is a grey-body Planck curve at ``lamp_temperature_k`` (**assumption**, REFERENCE.md);
    the fibre/grating/detector response is ``exp(-((lambda - centre) / width) ** 2)``
    (**assumption**). ``white_peak_counts`` is the brightest white-reference pixel (above offset) at
    ``reference_integration_time_us``: it sets the photon flux (**assumption**).
    ``seed`` fixes the spatial fields of the samples, the fixed pattern and the noise.
    """

    seed: int = 0
    model: str = "SIM-FLAME-S"
    serial: str = "SIM0001"
    pixels: int = 2048
    wavelength_coeffs_nm: list[float] = field(default_factory=lambda: [339.5, 0.3798, -2.8e-5])
    resolution_fwhm_nm: float = 1.8
    electric_dark_first: int = 6
    electric_dark_last: int = 21
    offset_counts: float = 1500.0
    offset_pattern_sigma_counts: float = 10.0
    gain_counts_per_e: float = 0.8
    read_noise_counts: float = 25.0
    dark_current_e_per_s: float = 2000.0
    max_counts: float = 65535.0
    min_integration_time_us: int = 1000
    max_integration_time_us: int = 655_000_000
    white_peak_counts: float = 48000.0
    reference_integration_time_us: int = 20000
    lamp_temperature_k: float = 2960.0
    response_centre_nm: float = 600.0
    response_width_nm: float = 350.0
    noise: bool = True
    stale_reads_after_change: int = 1
    model_step_nm: float = 2.0
    probe: ProbeConfig = field(default_factory=ProbeConfig)
    margin: MarginConfig = field(default_factory=MarginConfig)


@dataclass
class SeabreezeConfig:
    """A real Ocean Insight device through python-seabreeze (optional extra ``seabreeze``).

    ``serial`` empty: the first available device.
    """

    backend: Literal["cseabreeze", "pyseabreeze"] = "cseabreeze"
    """python-seabreeze backend: ``cseabreeze`` (compiled) or ``pyseabreeze`` (pure Python over pyusb)."""
    serial: str = ""
    correct_dark_counts: bool = False
    correct_nonlinearity: bool = False
    lamp_on_open: bool = True
    """Switch the lamp on when the device opens (devices with a ``strobe_lamp`` feature only)."""
    strobe_period_us: int = 0
    """Continuous strobe period (µs) on the lamp-enable line for a pulsed source; 0 = leave it off.
    Refused on a device without the ``continuous_strobe`` feature."""


@dataclass
class ProcessingConfig:
    """The seed's processing: ``(R - D) / (W - D)``, Savitzky–Golay, keep ``band_nm``."""

    band_min_nm: float = 468.0
    band_max_nm: float = 720.0
    savgol_window_px: int = 21
    savgol_polyorder: int = 3


@dataclass
class CalibrationConfig:
    """Dark/white references: where they are stored and how they are checked.

    ``averages``: exposures averaged per reference. A reference is refused if any exposure
    has a pixel in the band at or above ``max_counts - saturation_margin_counts``; a white is
    refused where ``W - D < min_white_margin_counts`` at any band pixel, or if its brightest
    band pixel is less than ``min_white_signal_counts`` above dark; a dark is refused if its band
    median exceeds the electric-dark pixels by more than ``max_dark_excess_counts`` (light on?).
    """

    dir: str = "runs/spectro/calibration"
    averages: int = 10
    load_on_start: bool = True
    saturation_margin_counts: float = 0.0
    min_white_margin_counts: float = 50.0
    min_white_signal_counts: float = 2000.0
    max_dark_excess_counts: float = 300.0


@dataclass
class RecordingConfig:
    """Session recording (MCAP, JSON messages with JSON schemas, unchunked, flushed per message).

    ``path`` names the file exactly; empty: ``<dir>/spectro_<UTC time>_<pid>.mcap``.
    ``fsync`` also forces each message to disk (survives power loss, not only a process kill).
    ``record_raw`` adds the raw counts of each exposure on ``/spectro/raw``.
    """

    enabled: bool = True
    dir: str = "runs/spectro"
    path: str = ""
    fsync: bool = False
    record_raw: bool = False


def _cell_samples() -> dict[str, list[float]]:
    # The cell as built (docs/twin.md): platform centre (0.60, 0) m, 70 mm blocks at +-45 mm.
    return {"liver_phantom": [0.555, 0.045, 0.035], "stomach_phantom": [0.555, -0.045, 0.035],
            "rump_steak": [0.645, 0.045, 0.035], "lamb_liver": [0.645, -0.045, 0.035]}


@dataclass
class RegistrationConfig:
    """Registration of each spectrum (robot frame → scene pixel and sample frame).

    ``camera_model_path``: the calibrated scene camera (an ``.npz`` with ``K``, ``R``, ``t``, as
    ``drs jacobian fit --method analytic`` writes from tip positions and detected tip pixels);
    empty or missing: no pixel is registered. ``samples``: the cell description, sample id →
    ``[centre_x_m, centre_y_m, half_size_m]`` in the robot frame (the sample frame has its origin
    at the centre and the world axes). Uncertainties (1 sigma, **assumption**): ``tip_sigma_mm``
    of the tip from the kinematics and probe calibration, ``placement_sigma_mm`` of a sample's
    placement, ``camera_sigma_px`` of the calibrated camera's reprojection.
    """

    enabled: bool = True
    camera_model_path: str = "models/jacobian/analytic.npz"
    samples: dict[str, list[float]] = field(default_factory=_cell_samples)
    tip_sigma_mm: float = 0.2
    placement_sigma_mm: float = 0.5
    camera_sigma_px: float = 0.5


@dataclass
class SpectroConfig:
    """The spectro service.

    ``rate_hz``: spectra per second of robot time. ``integration_time_us`` is set at start;
    ``discard_after_change`` readings are dropped after setting it (stale exposures).
    Context older than ``status_stale_s`` (servo status) is tagged stage ``unknown``; a stamp
    more than ``clock_reset_s`` behind the robot clock is taken as a simulation reset.
    """

    backend: Literal["sim", "seabreeze"] = "sim"
    rate_hz: float = 20.0
    integration_time_us: int = 20000
    discard_after_change: int = 2
    status_stale_s: float = 1.0
    clock_reset_s: float = 1.0
    poll_s: float = 0.005
    sim: SimSpectrometerConfig = field(default_factory=SimSpectrometerConfig)
    seabreeze: SeabreezeConfig = field(default_factory=SeabreezeConfig)
    processing: ProcessingConfig = field(default_factory=ProcessingConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
