"""The simulated spectrometer: a physical forward model of probe, tissue, lamp and detector.

Chain (see ``docs/spectro.md`` for parameters and citations):

1. **Contact state** from ``drs/sim/truth``: sample, contact height (mm, 0 = standard contact
   plane, negative = pressed in), contact force (N), tip position on the sample surface.
2. **Tissue optics** at that surface point (:mod:`services.spectro.optics`): absorption and
   reduced scattering, modified by the sample's smooth spatial fields and by pressure
   (saturating in pressure, lagging with a time constant on the robot clock).
3. **Probe geometry** (:class:`ProbeOptics`): source and detector fibre faces; the Monte Carlo
   reflectance within the fibre's NA (:mod:`services.spectro.mc_table`: white Monte Carlo,
   scaling relations, absorption per path length) is averaged over source–detector pairs of
   the two faces, with the tissue against the probe face in contact and against air out of
   contact; out of contact both faces project to discs that grow with height (NA 0.22), so
   short paths take over, collection falls ~1/h², Fresnel losses appear, and a specular
   reflection of the surface reaches the detector fibre.
4. **Relative reflectance** ``mu_true = collected(sample) / collected(Spectralon in contact)``.
5. **Detector** (:class:`Detector`): halogen grey-body lamp × response, instrument line shape,
   photo-electrons ∝ integration time, shot noise, read noise, offset with fixed pattern, dark
   current, clipping to [0, 65535].

Everything runs on robot time: the pressure state advances with truth stamps, never wall time.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from common.errors import ConfigError
from common.schemas import SimTruth

from . import margin, optics
from .config import ProbeConfig, SimSpectrometerConfig
from .device import REFERENCE_KINDS, DeviceInfo
from .mc_table import DEFAULT_TABLE_PATH, ReflectanceTable, load_table, pair_distance_quantiles

_H = 6.62607015e-34
_C = 2.99792458e8
_KB = 1.380649e-23

#: Height used before any truth arrives: the probe far above the table.
FAR_HEIGHT_MM = 100.0


def planck_relative(wavelength_nm: np.ndarray, temperature_k: float) -> np.ndarray:
    """Grey-body spectral radiance (arbitrary units, per wavelength) of a lamp at ``temperature_k``."""
    lam = np.asarray(wavelength_nm, dtype=np.float64) * 1e-9
    return 1.0 / (lam**5 * np.expm1(_H * _C / (lam * _KB * temperature_k)))


@dataclass
class ContactState:
    """Where the probe is: sample, contact height (mm), force (N), surface point (mm),
    in-contact flag, and the robot stamp of the truth it came from."""

    sample_id: str = ""
    height_mm: float = FAR_HEIGHT_MM
    force_n: float = 0.0
    xy_mm: tuple[float, float] = (0.0, 0.0)
    in_contact: bool = False
    stamp_ns: int | None = None

    @property
    def gap_mm(self) -> float:
        """Air gap between fibre face and surface (0 in contact), mm."""
        return 0.0 if self.in_contact else max(self.height_mm, 0.0)


class PressureState:
    """Saturating, lagging pressure response ``s`` in [0, 1] on robot time.

    Between two truth stamps ``s`` relaxes exponentially toward the target set by the earlier
    one (zero-order hold), with ``tau_press_s`` when rising and ``tau_release_s`` when falling.
    """

    def __init__(self) -> None:
        self.s = 0.0
        self.target = 0.0
        self._stamp_ns: int | None = None

    def reset(self) -> None:
        """No pressure history (a simulation reset)."""
        self.s = 0.0
        self.target = 0.0
        self._stamp_ns = None

    def advance(self, stamp_ns: int, new_target: float, response: optics.PressureResponse) -> None:
        """Advance to ``stamp_ns`` and take ``new_target`` as the target from then on."""
        if self._stamp_ns is not None and stamp_ns >= self._stamp_ns:
            dt = (stamp_ns - self._stamp_ns) * 1e-9
            tau = response.tau_press_s if self.target > self.s else response.tau_release_s
            self.s += (self.target - self.s) * (1.0 - math.exp(-dt / max(tau, 1e-9)))
        elif self._stamp_ns is not None:  # clock went backwards: a reset
            self.s = 0.0
        self._stamp_ns = stamp_ns
        self.target = new_target

    def settle(self, target: float) -> None:
        """Jump to the steady state of ``target`` (for one-off simulations)."""
        self.s = self.target = target


def pressure_target(force_n: float, in_contact: bool, tip_radius_mm: float,
                    response: optics.PressureResponse) -> float:
    """``s(P) = 1 - exp(-P / P0)`` with ``P = F / (pi a^2)`` in kPa (0 out of contact)."""
    if not in_contact or force_n <= 0.0:
        return 0.0
    p_kpa = force_n / (math.pi * tip_radius_mm**2) * 1000.0
    return 1.0 - math.exp(-p_kpa / response.p0_kpa)


class ProbeOptics:
    """Collected fraction of source power (dimensionless) for the two-fibre probe."""

    #: Air gap (mm) over which the boundary goes from the probe face to air (a thin liquid film).
    CONTACT_FILM_MM = 0.02

    def __init__(self, probe: ProbeConfig) -> None:
        if probe.points_per_fibre < 1 or probe.pair_quantiles < 1:
            raise ConfigError("probe.points_per_fibre and probe.pair_quantiles must be >= 1")
        if (probe.points_per_fibre**2) % probe.pair_quantiles:
            raise ConfigError("probe.pair_quantiles must divide probe.points_per_fibre squared")
        self.cfg = probe
        self.theta_rad = math.asin(probe.na)
        self.fibre_area_mm2 = math.pi * probe.fibre_core_radius_mm**2
        self.etendue_mm2 = self.fibre_area_mm2 * probe.na**2
        self.table: ReflectanceTable = load_table(probe.table_path or str(DEFAULT_TABLE_PATH))
        if abs(self.table.na - probe.na) > 1e-6:
            raise ConfigError(f"the reflectance table was built for NA {self.table.na}, the probe has {probe.na}: "
                              "rebuild it (drs spectro build-lut --na ...)")
        self._pairs: tuple[float, np.ndarray] | None = None

    def face_radius_mm(self, gap_mm: float) -> float:
        """Radius of the illuminated (and of the viewed) disc on the surface at ``gap_mm``."""
        return self.cfg.fibre_core_radius_mm + gap_mm * math.tan(self.theta_rad)

    def pair_distances_mm(self, gap_mm: float) -> np.ndarray:
        """Representative distances between the illuminated and the viewed disc, (pair_quantiles,)."""
        if self._pairs is None or self._pairs[0] != gap_mm:
            self._pairs = (gap_mm, pair_distance_quantiles(self.face_radius_mm(gap_mm), self.cfg.source_detector_mm,
                                                           points=self.cfg.points_per_fibre,
                                                           quantiles=self.cfg.pair_quantiles))
        return self._pairs[1]

    def diffuse_fraction(self, gap_mm: float, mu_a_mm: np.ndarray, mu_s_reduced_mm: np.ndarray,
                         n: float) -> np.ndarray:
        """Diffusely reflected light entering the detector fibre within its NA, per source power.

        ``A_f <R_NA>``: the Monte Carlo reflectance within the NA averaged over the pairs; in
        contact the tissue meets the probe face, with a gap it meets air (and the light enters
        through it with Fresnel loss ``R_F``), blended over :attr:`CONTACT_FILM_MM`.
        """
        rho = self.pair_distances_mm(gap_mm)
        w = math.exp(-gap_mm / self.CONTACT_FILM_MM)
        r = np.zeros(np.shape(mu_a_mm))
        if w > 1e-9:
            r = r + w * self.table.mean_reflectance_mm2("contact", rho, mu_a_mm, mu_s_reduced_mm, na=True)
        if w < 1.0 - 1e-9:
            r_air = self.table.mean_reflectance_mm2("air", rho, mu_a_mm, mu_s_reduced_mm, na=True)
            r = r + (1.0 - w) * (1.0 - optics.fresnel_normal(n)) * r_air
        return self.fibre_area_mm2 * r

    def specular_fraction(self, gap_mm: float, n: float) -> float:
        """Mirror reflection of the surface that reaches the detector fibre within its NA.

        The reflected cone (NA widened by the surface's lobe) lands on the probe face as a
        spot of radius ``a + 2 h tan(theta + lobe)``, taken as a Gaussian of the same second
        moment (sigma = radius / 2), so the signal grows smoothly as the gap opens and falls
        ~1/h² far away. Only the part within the fibre's NA is accepted.
        """
        if gap_mm <= 0.0:
            return 0.0
        spread = self.theta_rad + math.radians(self.cfg.specular_lobe_deg)
        sigma = 0.5 * (self.cfg.fibre_core_radius_mm + 2.0 * gap_mm * math.tan(spread))
        rho = self.cfg.source_detector_mm
        hit = self.fibre_area_mm2 / (2.0 * math.pi * sigma**2) * math.exp(-(rho**2) / (2.0 * sigma**2))
        accepted = (math.sin(self.theta_rad) / math.sin(spread)) ** 2
        return optics.fresnel_normal(n) * min(hit, 1.0) * accepted

    def white_fraction(self) -> float:
        """Collected fraction from the Spectralon tile in contact (Lambertian into the face)."""
        return self.fibre_area_mm2 * (self.cfg.na / self.cfg.face_n) ** 2 * self.cfg.white_r_mm2


class ForwardModel:
    """Noise-free relative reflectance ``mu_true(lambda)`` of a contact state (1 = Spectralon)."""

    def __init__(self, cfg: SimSpectrometerConfig, wavelength_nm: np.ndarray) -> None:
        self.cfg = cfg
        self.wavelength_nm = wavelength_nm
        self.probe = ProbeOptics(cfg.probe)
        self._fields: dict[str, optics.SampleFields] = {}
        self.models: dict[str, optics.TissueModel] = {}
        for sample_id, model in optics.SAMPLES.items():
            self.set_model(sample_id, model)
        self.set_model(margin.TUMOUR_ID, margin.TUMOUR)
        self.inclusion = margin.Inclusion.from_config(cfg.margin) if cfg.margin.enabled else None

    def set_model(self, sample_id: str, model: optics.TissueModel) -> None:
        """Replace the tissue model of ``sample_id`` (e.g. another StO2 for a study); its
        refractive index must be the reflectance table's."""
        n_table = float(self.probe.table.meta["n_tissue"])
        if abs(model.n - n_table) > 1e-9:
            raise ConfigError(f"tissue model {model.name!r} has n {model.n}, the reflectance table was built for "
                              f"{n_table}: rebuild it (drs spectro build-lut) for that index")
        self.models[sample_id] = model
        self._fields.pop(sample_id, None)

    def model_for(self, sample_id: str) -> optics.TissueModel:
        """The tissue model used for ``sample_id`` (unknown ids: the table)."""
        return self.models.get(sample_id, self.models[""])

    def local_optics(self, sample_id: str, xy_mm: tuple[float, float]) -> optics.LocalOptics:
        """Spatial-field modifiers of ``sample_id`` at ``xy_mm``."""
        if sample_id not in self._fields:
            self._fields[sample_id] = optics.SampleFields(self.model_for(sample_id), self.cfg.seed)
        return self._fields[sample_id].at(np.asarray(xy_mm))

    def tissue_id(self, state: ContactState) -> str:
        """The tissue under the probe: the sample's, or the margin scene's inclusion."""
        return margin.tissue_at(self.inclusion, state.sample_id, state.xy_mm)

    def coefficients_mm(self, state: ContactState, s_pressure: float) -> tuple[np.ndarray, np.ndarray]:
        """``(mu_a, mu_s')`` in mm⁻¹ on the model grid at ``state`` and pressure response ``s``."""
        tissue = self.tissue_id(state)
        model = self.model_for(tissue)
        loc = self.local_optics(tissue, state.xy_mm)
        blood = loc.blood_scale * (1.0 - model.pressure.blood_drop * s_pressure)
        mu_a = model.mu_a_cm(self.wavelength_nm, blood_scale=blood, sto2=loc.sto2, fat=loc.fat,
                             pigment_scale=loc.pigment_scale) / 10.0
        mu_s = model.mu_s_reduced_cm(self.wavelength_nm, a_scale=loc.a_scale, b_scale=loc.b_scale)
        mu_s = mu_s * (1.0 + model.pressure.scatter_rise * s_pressure) / 10.0
        return mu_a, mu_s

    def mu_true(self, state: ContactState, s_pressure: float) -> np.ndarray:
        """Relative reflectance (collected from the sample / from Spectralon), model grid."""
        model = self.model_for(self.tissue_id(state))
        gap = state.gap_mm
        mu_a, mu_s = self.coefficients_mm(state, s_pressure)
        collected = self.probe.diffuse_fraction(gap, mu_a, mu_s, model.n) + self.probe.specular_fraction(gap, model.n)
        return collected / self.probe.white_fraction()


class Detector:
    """Flame-S-like detector behind a halogen lamp: counts from relative reflectance."""

    def __init__(self, cfg: SimSpectrometerConfig) -> None:
        self.cfg = cfg
        p = np.arange(cfg.pixels, dtype=np.float64)
        c = cfg.wavelength_coeffs_nm
        self.wavelength_nm: np.ndarray = np.polynomial.polynomial.polyval(p, np.asarray(c, dtype=np.float64))
        if np.any(np.diff(self.wavelength_nm) <= 0):
            raise ConfigError("sim.wavelength_coeffs_nm must give increasing wavelengths")
        self.dark_pixels = np.arange(cfg.electric_dark_first, cfg.electric_dark_last + 1)
        self.lit = np.ones(cfg.pixels, dtype=bool)
        self.lit[self.dark_pixels] = False
        nm_per_px = float(np.median(np.diff(self.wavelength_nm)))
        self._lsf_sigma_px = cfg.resolution_fwhm_nm / 2.3548 / nm_per_px
        lamp = planck_relative(self.wavelength_nm, cfg.lamp_temperature_k)
        response = np.exp(-(((self.wavelength_nm - cfg.response_centre_nm) / cfg.response_width_nm) ** 2))
        shape = lamp * response * self.lit
        #: photo-electrons per pixel from the white reference at the reference integration time
        self.white_e = shape / shape.max() * cfg.white_peak_counts / cfg.gain_counts_per_e
        fp = np.random.default_rng(optics.stable_seed(cfg.seed, "fixed_pattern"))
        self.offset = cfg.offset_counts + fp.normal(0.0, cfg.offset_pattern_sigma_counts, cfg.pixels)
        self._rng = np.random.default_rng(optics.stable_seed(cfg.seed, "noise"))

    def blur(self, x: np.ndarray) -> np.ndarray:
        """Instrument line shape (Gaussian, ``resolution_fwhm_nm``) on the pixel grid."""
        return gaussian_filter1d(x, self._lsf_sigma_px, mode="nearest")

    def signal_e(self, mu_px: np.ndarray, integration_time_us: int) -> np.ndarray:
        """Expected photo-electrons (light only) for relative reflectance ``mu_px``."""
        scale = integration_time_us / self.cfg.reference_integration_time_us
        return self.blur(self.white_e * mu_px) * scale * self.lit

    def expected_counts(self, signal_e: np.ndarray, integration_time_us: int) -> np.ndarray:
        """Noise-free counts (offset + gain × (signal + dark current)), clipped."""
        dark_e = self.cfg.dark_current_e_per_s * integration_time_us * 1e-6
        counts = self.offset + self.cfg.gain_counts_per_e * (signal_e + dark_e)
        return np.clip(counts, 0.0, self.cfg.max_counts)

    def expose(self, signal_e: np.ndarray, integration_time_us: int) -> np.ndarray:
        """One noisy exposure: offset + gain × Poisson(signal + dark) + N(0, read), clipped, whole counts."""
        if not self.cfg.noise:
            return np.round(self.expected_counts(signal_e, integration_time_us))
        dark_e = self.cfg.dark_current_e_per_s * integration_time_us * 1e-6
        electrons = self._rng.poisson(np.maximum(signal_e + dark_e, 0.0))
        counts = self.offset + self.cfg.gain_counts_per_e * electrons
        counts = counts + self._rng.normal(0.0, self.cfg.read_noise_counts, counts.shape)
        return np.clip(np.round(counts), 0.0, self.cfg.max_counts)


class SimSpectrometer:
    """:class:`~services.spectro.device.Spectrometer` backed by the forward model.

    Feed it :class:`SimTruth` with :meth:`update_truth` (the service does), or set a state
    directly with :meth:`set_contact` (CLI, tests, figures).
    """

    def __init__(self, cfg: SimSpectrometerConfig | None = None, *, integration_time_us: int | None = None) -> None:
        self.cfg = cfg or SimSpectrometerConfig()
        self.detector = Detector(self.cfg)
        lo = float(self.detector.wavelength_nm[0]) - 4.0
        hi = float(self.detector.wavelength_nm[-1]) + 4.0
        self.model_nm = np.arange(lo, hi + self.cfg.model_step_nm, self.cfg.model_step_nm)
        self.model = ForwardModel(self.cfg, self.model_nm)
        self.state = ContactState()
        self.pressure = PressureState()
        self._info = DeviceInfo(
            model=self.cfg.model, serial=self.cfg.serial, wavelength_nm=self.detector.wavelength_nm,
            max_counts=self.cfg.max_counts, min_integration_time_us=self.cfg.min_integration_time_us,
            max_integration_time_us=self.cfg.max_integration_time_us,
            electric_dark_pixels=tuple(int(i) for i in self.detector.dark_pixels),
        )
        self._integration_us = self.cfg.reference_integration_time_us
        self._stale_left = 0
        self._stale_us = self._integration_us
        self._scene: str | None = None  # None: the contact state; "dark"; "white"
        if integration_time_us is not None:
            self.set_integration_time_us(integration_time_us)
            self._stale_left = 0

    # ----------------------------------------------------------------- Spectrometer

    @property
    def info(self) -> DeviceInfo:
        """Identity, wavelength calibration and limits of the simulated device."""
        return self._info

    def integration_time_us(self) -> int:
        """Current integration time, µs."""
        return self._integration_us

    def set_integration_time_us(self, integration_time_us: int) -> None:
        """Set the integration time; the next ``stale_reads_after_change`` reads still use the old one."""
        us = int(integration_time_us)
        if not self.cfg.min_integration_time_us <= us <= self.cfg.max_integration_time_us:
            raise ConfigError(
                f"integration time {us} us outside {self.cfg.min_integration_time_us}.."
                f"{self.cfg.max_integration_time_us} us")
        if us != self._integration_us:
            self._stale_us = self._integration_us
            self._stale_left = self.cfg.stale_reads_after_change
        self._integration_us = us

    def read_counts(self) -> np.ndarray:
        """One exposure of the current scene (contact state, or a reference condition)."""
        us = self._integration_us
        if self._stale_left > 0:
            self._stale_left -= 1
            us = self._stale_us
        return self.detector.expose(self.signal_e(us), us)

    @contextmanager
    def reference_conditions(self, kind: str) -> Iterator[str]:
        """``dark``: lamp off; ``white``: a Spectralon tile at the standard contact height."""
        if kind not in REFERENCE_KINDS:
            raise ConfigError(f"unknown reference kind {kind!r} (want one of {REFERENCE_KINDS})")
        self._scene = kind
        try:
            yield "sim: lamp off" if kind == "dark" else "sim: Spectralon tile in contact"
        finally:
            self._scene = None

    def close(self) -> None:
        """Nothing to release."""

    # ----------------------------------------------------------------- truth and state

    def update_truth(self, truth: SimTruth) -> None:
        """Take the contact state of ``truth`` and advance the pressure response to its stamp.

        ``surface_xy_m`` (m) places the tip in the sample's spatial fields; missing or NaN
        (over nothing) counts as the sample centre."""
        xy = truth.surface_xy_m[:2] if len(truth.surface_xy_m) >= 2 else [0.0, 0.0]
        if not all(math.isfinite(v) for v in xy):  # over nothing: no sample frame
            xy = [0.0, 0.0]
        state = ContactState(
            sample_id=truth.sample_id, height_mm=truth.contact_height_mm, force_n=truth.contact_force_n,
            xy_mm=(xy[0] * 1000.0, xy[1] * 1000.0), in_contact=truth.in_contact, stamp_ns=truth.stamp_ns,
        )
        if self.state.sample_id != state.sample_id:
            self.pressure.reset()
        self._apply(state, settle=False)

    def set_contact(self, sample_id: str, height_mm: float, force_n: float = 0.0,
                    xy_mm: tuple[float, float] = (0.0, 0.0), *, settle: bool = True,
                    stamp_ns: int | None = None) -> None:
        """Put the probe at ``height_mm`` over ``sample_id`` with ``force_n``; ``settle``: the
        pressure response is at steady state, otherwise it advances to ``stamp_ns``."""
        state = ContactState(sample_id=sample_id, height_mm=height_mm, force_n=force_n, xy_mm=xy_mm,
                             in_contact=height_mm <= 0.0, stamp_ns=stamp_ns)
        self._apply(state, settle=settle)

    def reset(self) -> None:
        """Forget the contact state and pressure history (simulation reset)."""
        self.state = ContactState()
        self.pressure.reset()

    def _apply(self, state: ContactState, *, settle: bool) -> None:
        response = self.model.model_for(state.sample_id).pressure
        target = pressure_target(state.force_n, state.in_contact, self.cfg.probe.tip_radius_mm, response)
        if settle or state.stamp_ns is None:
            self.pressure.settle(target)
        else:
            self.pressure.advance(state.stamp_ns, target, response)
        self.state = state

    # ----------------------------------------------------------------- model access

    def mu_true_px(self) -> np.ndarray:
        """Noise-free relative reflectance of the current scene on the pixel grid."""
        if self._scene == "dark":
            return np.zeros(self.cfg.pixels)
        if self._scene == "white":
            return np.ones(self.cfg.pixels)
        mu = self.model.mu_true(self.state, self.pressure.s)
        return np.interp(self.detector.wavelength_nm, self.model_nm, mu)

    def signal_e(self, integration_time_us: int | None = None) -> np.ndarray:
        """Expected photo-electrons of the current scene (light only)."""
        us = self._integration_us if integration_time_us is None else integration_time_us
        return self.detector.signal_e(self.mu_true_px(), us)

    def expected_counts(self, integration_time_us: int | None = None) -> np.ndarray:
        """Noise-free counts of the current scene."""
        us = self._integration_us if integration_time_us is None else integration_time_us
        return self.detector.expected_counts(self.signal_e(us), us)
