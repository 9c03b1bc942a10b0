"""Tissue optics of the simulated samples: absorption, scattering and diffuse reflectance.

Units: wavelengths in nm, optical coefficients in cm⁻¹ where named ``_cm`` (the unit of the
literature) and in mm⁻¹ inside :func:`farrell_reflectance` (the unit of the probe geometry);
distances in mm; reflectance per unit area ``R(rho)`` in mm⁻².

Sources (see /work/shared/REFERENCE.md, "Tissue optics"):

- absorption ``mu_a = BVF * 0.005355 * (StO2 eps_HbO2 + (1 - StO2) eps_Hb) + W mu_a_water + mu_a_bg``
  (Jacques 2013, Phys. Med. Biol. 58 R37), haemoglobin extinction from S. Prahl's OMLC compilation;
- myoglobin uses ``eps_Hb / 4`` per heme (one heme per molecule, haemoglobin has four);
- reduced scattering ``mu_s' = a (lambda / 500 nm) ** (-b)`` (Jacques 2013);
- diffuse reflectance of a semi-infinite medium for a pencil beam (Farrell, Patterson & Wilson 1992),
  kept as a check: the sim's reflectance is the Monte Carlo table of :mod:`services.spectro.mc_table`.

Everything in :data:`SAMPLES` that is not one of those formulas or tables is an **assumption**
(values chosen inside the ranges REFERENCE.md gives, or for the phantoms where it gives none);
each is a field of :class:`TissueModel` so a caller can change it.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import PchipInterpolator

# --------------------------------------------------------------------------- haemoglobin

#: Molar extinction of haemoglobin, cm⁻¹/M (S. Prahl, OMLC; REFERENCE.md table).
_HB_TABLE = np.array([
    # nm, HbO2, Hb
    (450, 62816.0, 103292.0), (460, 44480.0, 23388.8), (468, 34870.8, 17025.6),
    (470, 33209.2, 16156.4), (480, 26629.2, 14550.0), (490, 23684.4, 16684.0),
    (500, 20932.8, 20862.0), (510, 20035.2, 25773.6), (520, 24202.4, 31589.6),
    (530, 39956.8, 39036.4), (540, 53236.0, 46592.0), (550, 43016.0, 53412.0),
    (560, 32613.2, 53788.0), (570, 44496.0, 45072.0), (576, 55540.0, 40092.0),
    (580, 50104.0, 37020.0), (590, 14400.8, 28324.4), (600, 3200.0, 14677.2),
    (610, 1506.0, 9443.6), (620, 942.0, 6509.6), (630, 610.0, 5148.8),
    (640, 442.0, 4345.2), (650, 368.0, 3750.12), (660, 319.6, 3226.56),
    (670, 294.0, 2795.12), (680, 277.6, 2407.92), (690, 276.0, 2051.96),
    (700, 290.0, 1794.28), (710, 314.0, 1540.48), (720, 348.0, 1325.88),
    (730, 390.0, 1102.2), (740, 446.0, 1115.88), (750, 518.0, 1405.24),
])

#: ln(10) * 150 g/L / 64500 g/mol: converts BVF * eps (cm⁻¹/M) of whole blood to mu_a (cm⁻¹).
BLOOD_FACTOR = 0.005355

#: Water absorption, cm⁻¹ (approximate values after Hale & Querry 1973 / Pope & Fry 1997;
#: **assumption**: not in REFERENCE.md; below 0.03 cm⁻¹ in the band, i.e. negligible next to blood).
_WATER_TABLE = np.array([
    (400, 0.00006), (450, 0.00009), (500, 0.0003), (550, 0.0006), (600, 0.0024),
    (650, 0.0034), (700, 0.0060), (720, 0.0100), (750, 0.0260), (800, 0.0200),
    (900, 0.0680), (1000, 0.3600), (1050, 0.1600),
])

_PCHIP_HBO2 = PchipInterpolator(_HB_TABLE[:, 0], _HB_TABLE[:, 1], extrapolate=False)
_PCHIP_HB = PchipInterpolator(_HB_TABLE[:, 0], _HB_TABLE[:, 2], extrapolate=False)


def hb_extinction(wavelength_nm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Molar extinction ``(eps_HbO2, eps_Hb)`` in cm⁻¹/M at ``wavelength_nm``.

    Shape-preserving (PCHIP) interpolation of the table, so the Q-band maxima stay at the
    tabulated 540 and 576 nm. Outside 450–750 nm the end values are held: those wavelengths
    lie outside the processed band (468–720 nm) and only shape the raw detector counts.
    """
    wl = np.clip(np.asarray(wavelength_nm, dtype=np.float64), 450.0, 750.0)
    return _PCHIP_HBO2(wl), _PCHIP_HB(wl)


def water_absorption_cm(wavelength_nm: np.ndarray) -> np.ndarray:
    """Absorption coefficient of pure water, cm⁻¹ (linear interpolation, ends held)."""
    return np.interp(wavelength_nm, _WATER_TABLE[:, 0], _WATER_TABLE[:, 1])


# --------------------------------------------------------------------------- tissue models


@dataclass(frozen=True)
class Pigment:
    """Smooth absorption of a silicone pigment (no haemoglobin bands), cm⁻¹.

    ``mu_a = peak_cm / (1 + exp((lambda - edge_nm) / width_nm)) + flat_cm``: a red/pink pigment
    absorbs blue-green light and lets red pass. **Assumption**: REFERENCE.md only says the
    phantoms' absorption comes from pigment.
    """

    peak_cm: float
    edge_nm: float
    width_nm: float
    flat_cm: float = 0.0

    def mu_a_cm(self, wavelength_nm: np.ndarray) -> np.ndarray:
        """Absorption coefficient at ``wavelength_nm``, cm⁻¹."""
        return self.peak_cm / (1.0 + np.exp((wavelength_nm - self.edge_nm) / self.width_nm)) + self.flat_cm


@dataclass(frozen=True)
class Variation:
    """Spatial variation inside one sample (smooth random fields over the surface).

    ``*_rel`` are relative standard deviations (log-normal), ``sto2_abs`` an absolute one;
    ``fat_max`` the largest fat fraction of marbling (steak). ``corr_len_mm`` is the field's
    correlation length. **Assumption** throughout: chosen so that phantoms vary least and the
    animal tissues most, as the spread of the seed's fingerprints (Table II) suggests.
    """

    corr_len_mm: float = 8.0
    blood_rel: float = 0.0
    sto2_abs: float = 0.0
    scatter_a_rel: float = 0.0
    scatter_b_rel: float = 0.0
    pigment_rel: float = 0.0
    fat_max: float = 0.0


@dataclass(frozen=True)
class PressureResponse:
    """Response of a sample to probe pressure (REFERENCE.md "Contact pressure", **assumption**).

    ``s(P) = 1 - exp(-P / p0_kpa)``; blood volume falls by ``blood_drop`` * s and reduced
    scattering rises by ``scatter_rise`` * s; ``s`` follows its target with time constant
    ``tau_press_s`` when the pressure rises and ``tau_release_s`` (blood refill, slower) when it
    falls, which makes the response lag and hysteretic.
    """

    p0_kpa: float = 8.0
    blood_drop: float = 0.45
    scatter_rise: float = 0.15
    tau_press_s: float = 2.0
    tau_release_s: float = 4.0


@dataclass(frozen=True)
class TissueModel:
    """Optical properties of one sample at a reference point (no pressure).

    ``bvf``: blood volume fraction; ``sto2``: haemoglobin oxygen saturation; ``mb_mM``:
    myoglobin (per heme) concentration, mM, with oxygenated fraction ``mb_o2``; ``water``:
    water volume fraction; ``mu_a_bg_cm``: flat background absorption; ``pigment``: silicone
    pigment; ``scatter_a_cm`` / ``scatter_b``: reduced scattering power law at 500 nm; ``n``:
    refractive index.
    """

    name: str
    scatter_a_cm: float
    scatter_b: float
    bvf: float = 0.0
    sto2: float = 0.0
    mb_mM: float = 0.0
    mb_o2: float = 0.0
    water: float = 0.0
    mu_a_bg_cm: float = 0.0
    pigment: Pigment | None = None
    n: float = 1.4
    variation: Variation = field(default_factory=Variation)
    pressure: PressureResponse = field(default_factory=PressureResponse)

    def mu_a_cm(self, wavelength_nm: np.ndarray, *, blood_scale: float = 1.0, fat: float = 0.0,
                sto2: float | None = None, pigment_scale: float = 1.0) -> np.ndarray:
        """Absorption coefficient, cm⁻¹ (Jacques 2013), with local modifiers.

        ``blood_scale`` multiplies the blood volume (spatial field, pressure), ``fat`` is the
        local fat fraction (dilutes blood and myoglobin), ``sto2`` overrides the saturation.
        """
        eps_o2, eps_de = hb_extinction(wavelength_nm)
        s = self.sto2 if sto2 is None else sto2
        lean = 1.0 - fat
        mu = self.bvf * blood_scale * lean * BLOOD_FACTOR * (s * eps_o2 + (1.0 - s) * eps_de)
        if self.mb_mM > 0.0:
            molar = self.mb_mM * 1e-3
            mu = mu + np.log(10.0) * molar * lean * (self.mb_o2 * eps_o2 + (1.0 - self.mb_o2) * eps_de) / 4.0
        if self.water > 0.0:
            mu = mu + self.water * water_absorption_cm(wavelength_nm)
        if self.pigment is not None:
            mu = mu + pigment_scale * self.pigment.mu_a_cm(wavelength_nm)
        return mu + self.mu_a_bg_cm

    def mu_s_reduced_cm(self, wavelength_nm: np.ndarray, *, a_scale: float = 1.0,
                        b_scale: float = 1.0) -> np.ndarray:
        """Reduced scattering ``a (lambda / 500 nm) ** (-b)``, cm⁻¹ (Jacques 2013)."""
        return self.scatter_a_cm * a_scale * (np.asarray(wavelength_nm) / 500.0) ** (-self.scatter_b * b_scale)


#: The four samples of the seed (and ``""``: the bare table when the tip is over nothing).
SAMPLES: dict[str, TissueModel] = {
    # Silicone liver-section phantom: dark red pigment, TiO2-like scattering, no blood.
    # All values **assumption** (REFERENCE.md: pigment, no haemoglobin).
    "liver_phantom": TissueModel(
        name="liver_phantom", scatter_a_cm=12.0, scatter_b=1.0,
        pigment=Pigment(peak_cm=6.0, edge_nm=600.0, width_nm=22.0, flat_cm=0.35),
        variation=Variation(corr_len_mm=12.0, scatter_a_rel=0.05, pigment_rel=0.08),
        pressure=PressureResponse(blood_drop=0.0, scatter_rise=0.06, tau_press_s=0.5, tau_release_s=0.5),
    ),
    # Silicone stomach-section phantom: pink pigment, brighter; the most homogeneous sample.
    "stomach_phantom": TissueModel(
        name="stomach_phantom", scatter_a_cm=15.0, scatter_b=1.1,
        pigment=Pigment(peak_cm=2.5, edge_nm=570.0, width_nm=18.0, flat_cm=0.15),
        variation=Variation(corr_len_mm=15.0, scatter_a_rel=0.03, pigment_rel=0.04),
        pressure=PressureResponse(blood_drop=0.0, scatter_rise=0.05, tau_press_s=0.5, tau_release_s=0.5),
    ),
    # Rump steak: muscle scattering (Jacques 2013: a = 13.0 cm⁻¹, b = 0.926), myoglobin colour
    # (eps_Hb / 4 per heme); the bloomed surface is mostly oxymyoglobin (**assumption** 0.8),
    # myoglobin 0.3 mM per heme (**assumption**, ~5 mg/g), little residual blood, fat marbling.
    "rump_steak": TissueModel(
        name="rump_steak", scatter_a_cm=13.0, scatter_b=0.926, bvf=0.003, sto2=0.6,
        mb_mM=0.30, mb_o2=0.8, water=0.75, mu_a_bg_cm=0.2,
        variation=Variation(corr_len_mm=5.0, blood_rel=0.3, scatter_a_rel=0.08,
                            scatter_b_rel=0.05, fat_max=0.5),
        pressure=PressureResponse(blood_drop=0.4, scatter_rise=0.12, tau_press_s=1.5, tau_release_s=3.0),
    ),
    # Lamb liver (ex vivo): liver scattering (Jacques 2013: a = 9.0 cm⁻¹, b = 0.617), blood
    # volume 4 % (REFERENCE.md range 2–10 %), StO2 0.25 (ex vivo range 0–0.3, **assumption**).
    "lamb_liver": TissueModel(
        name="lamb_liver", scatter_a_cm=9.0, scatter_b=0.617, bvf=0.04, sto2=0.25,
        water=0.75, mu_a_bg_cm=0.4,
        variation=Variation(corr_len_mm=6.0, blood_rel=0.18, sto2_abs=0.06, scatter_a_rel=0.08,
                            scatter_b_rel=0.05),
        pressure=PressureResponse(blood_drop=0.5, scatter_rise=0.15, tau_press_s=2.0, tau_release_s=4.0),
    ),
    # Over nothing: the grey table top (flat, no bands). **Assumption**.
    "": TissueModel(
        name="table", scatter_a_cm=40.0, scatter_b=0.0, mu_a_bg_cm=8.0,
        pressure=PressureResponse(blood_drop=0.0, scatter_rise=0.0),
    ),
}

SAMPLE_IDS: tuple[str, ...] = tuple(k for k in SAMPLES if k)


def tissue_model(sample_id: str) -> TissueModel:
    """The model of ``sample_id`` (unknown names fall back to the table, ``""``)."""
    return SAMPLES.get(sample_id, SAMPLES[""])


# --------------------------------------------------------------------------- Farrell


def effective_reflection(n: float) -> float:
    """Internal reflection parameter ``R_eff`` of a tissue/air boundary (Farrell 1992 fit)."""
    return -1.440 / n**2 + 0.710 / n + 0.668 + 0.0636 * n


def farrell_reflectance(rho_mm: np.ndarray, mu_a_mm: np.ndarray, mu_s_reduced_mm: np.ndarray,
                        n: float = 1.4) -> np.ndarray:
    """Spatially resolved diffuse reflectance ``R(rho)`` (mm⁻²), Farrell, Patterson & Wilson 1992.

    ``rho_mm`` (K,) source–detector distances; ``mu_a_mm`` and ``mu_s_reduced_mm`` (L,) per
    wavelength, mm⁻¹. Returns (K, L). Diffusion theory does not hold at the probe's ~1 mm (one
    transport mean free path): the sim uses the Monte Carlo table (:mod:`.mc_table`); this is
    kept as a check where it holds (far from the source, ``mu_a << mu_s'``).
    """
    return farrell_pointwise(np.asarray(rho_mm, dtype=np.float64)[:, None],
                             np.asarray(mu_a_mm, dtype=np.float64)[None, :],
                             np.asarray(mu_s_reduced_mm, dtype=np.float64)[None, :], n)


def farrell_pointwise(rho_mm: np.ndarray, mu_a_mm: np.ndarray, mu_s_reduced_mm: np.ndarray,
                      n: float = 1.4) -> np.ndarray:
    """Farrell's ``R`` (mm⁻²) at broadcast ``rho``, ``mu_a``, ``mu_s'`` (elementwise)."""
    rho, mu_a, mu_sp = rho_mm, mu_a_mm, mu_s_reduced_mm
    mu_t = mu_a + mu_sp
    albedo = mu_sp / mu_t
    z0 = 1.0 / mu_t
    diff = 1.0 / (3.0 * mu_t)
    mu_eff = np.sqrt(3.0 * mu_a * mu_t)
    r_eff = effective_reflection(n)
    zb = 2.0 * (1.0 + r_eff) / (1.0 - r_eff) * diff
    r1 = np.sqrt(z0**2 + rho**2)
    z2 = z0 + 2.0 * zb
    r2 = np.sqrt(z2**2 + rho**2)
    term1 = z0 * (mu_eff + 1.0 / r1) * np.exp(-mu_eff * r1) / r1**2
    term2 = z2 * (mu_eff + 1.0 / r2) * np.exp(-mu_eff * r2) / r2**2
    return albedo / (4.0 * np.pi) * (term1 + term2)


def fresnel_normal(n: float) -> float:
    """Specular reflectance of a flat air/tissue boundary at normal incidence."""
    return ((n - 1.0) / (n + 1.0)) ** 2


# --------------------------------------------------------------------------- spatial fields


def stable_seed(*parts: object) -> int:
    """A seed that depends only on ``parts`` (not on Python's salted ``hash``)."""
    return zlib.crc32("/".join(str(p) for p in parts).encode("utf-8"))


class SmoothField:
    """A smooth, zero-mean, unit-variance random field over the sample surface.

    Sum of ``n_modes`` random plane waves with wave vectors drawn from a Gaussian of width
    ``1 / corr_len_mm`` (so the covariance is approximately Gaussian with that length).
    Deterministic for ``seed``. Evaluate at ``xy_mm`` (2,) in the sample's own frame.
    """

    def __init__(self, seed: int, corr_len_mm: float, n_modes: int = 32) -> None:
        rng = np.random.default_rng(seed)
        self._k = rng.normal(0.0, 1.0 / max(corr_len_mm, 1e-6), size=(n_modes, 2))
        self._phase = rng.uniform(0.0, 2.0 * np.pi, size=n_modes)
        self._amp = np.sqrt(2.0 / n_modes)

    def __call__(self, xy_mm: np.ndarray) -> float:
        """Field value at ``xy_mm`` (mm)."""
        return float(self._amp * np.cos(self._k @ np.asarray(xy_mm, dtype=np.float64) + self._phase).sum())


@dataclass(frozen=True)
class LocalOptics:
    """Local modifiers of a sample's optics at one surface point (from the spatial fields)."""

    blood_scale: float = 1.0
    sto2: float | None = None
    a_scale: float = 1.0
    b_scale: float = 1.0
    pigment_scale: float = 1.0
    fat: float = 0.0


class SampleFields:
    """The spatial variation of one sample: one :class:`SmoothField` per varied property."""

    _NAMES = ("blood", "sto2", "scatter_a", "scatter_b", "pigment", "fat")

    def __init__(self, model: TissueModel, seed: int) -> None:
        self.model = model
        v = model.variation
        self._fields = {name: SmoothField(stable_seed(seed, model.name, name), v.corr_len_mm)
                        for name in self._NAMES}

    def at(self, xy_mm: np.ndarray) -> LocalOptics:
        """Local modifiers at surface point ``xy_mm`` (mm, sample frame)."""
        v = self.model.variation
        f = {name: fld(xy_mm) for name, fld in self._fields.items()}
        sto2 = None
        if v.sto2_abs > 0.0:
            sto2 = float(np.clip(self.model.sto2 + v.sto2_abs * f["sto2"], 0.0, 1.0))
        fat = 0.0
        if v.fat_max > 0.0:  # marbling: thin streaks where the field is high
            fat = v.fat_max / (1.0 + np.exp(-(f["fat"] - 1.2) / 0.15))
        return LocalOptics(
            blood_scale=float(np.exp(v.blood_rel * f["blood"])),
            sto2=sto2,
            a_scale=float(np.exp(v.scatter_a_rel * f["scatter_a"])) * (1.0 + 1.5 * fat),
            b_scale=float(np.exp(v.scatter_b_rel * f["scatter_b"])),
            pigment_scale=float(np.exp(v.pigment_rel * f["pigment"])),
            fat=float(fat),
        )
