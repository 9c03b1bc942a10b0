"""Configuration of the MuJoCo digital twin (one dataclass per component, units in field names).

World frame = robot base frame (x forward, y left, z up), metres. Every figure here that is a
modelling choice rather than a measurement is marked **assumption** and documented in
``docs/twin.md``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

TextureStyle = Literal["silicone", "folds", "marbled", "glossy_liver"]


@dataclass
class SampleConfig:
    """One tissue sample: a spring-mounted block with an uneven, textured top.

    ``offset_xy_m`` is the block centre relative to the platform centre. The block slides
    vertically on a spring (``stiffness_n_m``) so that a probe pushing with force F indents it
    by F/k (**assumption**: k from Sneddon's flat punch, ``k = 2 a E / (1 - nu^2)`` with the
    probe radius a; see ``docs/twin.md``).
    """

    offset_xy_m: tuple[float, float] = (0.0, 0.0)
    size_m: float = 0.070
    """Edge length of the square block (m)."""
    thickness_m: float = 0.018
    """Block thickness below the lowest point of the surface (m)."""
    relief_m: float = 0.005
    """Height range of the uneven surface (m): smooth bumps of a few mm."""
    bump_count: int = 5
    bump_sigma_m: tuple[float, float] = (0.010, 0.022)
    """Range of the Gaussian bump widths (m)."""
    stiffness_n_m: float = 300.0
    """Spring constant of the block (N/m): indentation = force / stiffness."""
    damping_ratio: float = 1.0
    """Damping of the block's spring-mass system relative to critical (**assumption**)."""
    mass_kg: float = 0.1
    colour_rgb: tuple[float, float, float] = (0.6, 0.3, 0.3)
    """Mean albedo of the surface (linear, 0-1)."""
    glow_rgb: tuple[float, float, float] = (1.0, 0.5, 0.4)
    """Hue of light diffusing out of the tissue around the probe (max channel 1)."""
    texture: TextureStyle = "silicone"
    texture_contrast: float = 0.08
    """Relative amplitude of the procedural texture."""
    specular: float = 0.3
    shininess: float = 0.3


def _default_samples() -> dict[str, SampleConfig]:
    # Stiffness (assumption, docs/twin.md): k = 2 a E / (1 - nu^2), a = 3.175 mm, nu = 0.49.
    # E: silicone phantoms 70 / 45 kPa (Ecoflex-class, stiffest), muscle 30 kPa, liver 5 kPa.
    return {
        "liver_phantom": SampleConfig(
            offset_xy_m=(-0.045, 0.045), stiffness_n_m=585.0, colour_rgb=(0.50, 0.17, 0.14),
            glow_rgb=(1.0, 0.42, 0.32), texture="silicone", texture_contrast=0.05, relief_m=0.006,
            bump_count=3, bump_sigma_m=(0.016, 0.028), specular=0.35, shininess=0.4),
        "stomach_phantom": SampleConfig(
            offset_xy_m=(-0.045, -0.045), stiffness_n_m=376.0, colour_rgb=(0.80, 0.48, 0.42),
            glow_rgb=(1.0, 0.62, 0.52), texture="folds", texture_contrast=0.07, relief_m=0.004,
            bump_count=6, bump_sigma_m=(0.008, 0.016), specular=0.3, shininess=0.35),
        "rump_steak": SampleConfig(
            offset_xy_m=(0.045, 0.045), stiffness_n_m=250.0, colour_rgb=(0.55, 0.10, 0.10),
            glow_rgb=(1.0, 0.30, 0.25), texture="marbled", texture_contrast=0.25, relief_m=0.004,
            bump_count=7, bump_sigma_m=(0.008, 0.018), specular=0.25, shininess=0.25),
        "lamb_liver": SampleConfig(
            offset_xy_m=(0.045, -0.045), stiffness_n_m=42.0, colour_rgb=(0.30, 0.08, 0.07),
            glow_rgb=(1.0, 0.28, 0.22), texture="glossy_liver", texture_contrast=0.10, relief_m=0.007,
            bump_count=4, bump_sigma_m=(0.014, 0.026), specular=0.8, shininess=0.8),
    }


@dataclass
class ProbeConfig:
    """The DRS probe: a stainless steel tube in a 3D-printed holder on the flange."""

    tube_diameter_m: float = 0.00635
    """Outer diameter of the steel tube (m): a 1/4-inch probe."""
    tube_length_m: float = 0.150
    holder_length_m: float = 0.030
    """Holder thickness between the flange and the tube (m)."""
    tip_end_length_m: float = 0.010
    """Last part of the tube labelled as the visible tip (m)."""
    tip_friction: float = 0.15
    """Coulomb friction between the steel tip and wet tissue (**assumption**)."""


@dataclass
class LightConfig:
    """Halogen light leaving the fibre, drawn as an emissive decal on the surface.

    Out of contact the spot has radius ``r_tip + h tan(asin(NA))`` and its irradiance falls as
    the inverse square of that radius (~1/h^2 far away); light diffusing in the tissue makes a
    halo ``halo_width_mm`` wide. Pressed in by d mm, the halo narrows by ``press_shrink_per_mm``
    and brightens by ``press_gain_per_mm`` per mm, and a dimple ring of radius
    ``r_tip + dimple_radius_per_mm * d`` appears (**assumption** throughout).
    """

    fibre_na: float = 0.22
    core_gain: float = 6.0
    """Core brightness at the tip (1 = just saturated); falls with (r_tip/r_spot)^2."""
    halo_gain: float = 1.6
    halo_width_mm: float = 3.0
    press_shrink_per_mm: float = 0.05
    press_gain_per_mm: float = 0.08
    dimple_radius_per_mm: float = 1.2
    dimple_darkness_per_mm: float = 0.03
    mask_relative_level: float = 0.3
    """A halo ring belongs to the labelled illuminated area if its level is >= this times the
    level at the spot edge."""
    max_range_m: float = 0.25
    """Beyond this distance along the probe axis no spot is drawn."""
    scene_decal_on_sight_line: bool = True
    """The flat decal floats above bumpy tissue (so the surface does not poke through it), which
    would show the scene camera the spot up to ~1.5 px away from where the probe axis meets the
    tissue. With this on, the scene camera's decal slides along that camera's line of sight to
    the true centre, so it is seen where the light meets the tissue (the wrist camera keeps the
    decal along the surface normal)."""


@dataclass
class SceneCameraConfig:
    """Third-person RGB camera beside the robot, looking obliquely at the platform."""

    width_px: int = 640
    height_px: int = 480
    fovy_deg: float = 28.0
    pos_m: tuple[float, float, float] = (0.59, -0.40, 0.40)
    target_m: tuple[float, float, float] = (0.60, 0.0, 0.13)
    """Aim point: above the platform, so the samples fill the lower half and the probe, its
    holder and the flange the upper half (0.50-0.58 mm per pixel across the samples)."""
    msaa_samples: int = 0
    """Multisample anti-aliasing of this camera's renders (0 halves the render time here)."""
    jitter_pos_m: float = 0.003
    """Randomisation: uniform position jitter per axis (m)."""
    jitter_rot_deg: float = 0.3
    """Randomisation: uniform rotation jitter per axis (deg)."""


@dataclass
class WristCameraConfig:
    """Grey-scale camera on the probe holder looking at the tip (seed Fig. 4)."""

    width_px: int = 160
    height_px: int = 120
    fovy_deg: float = 17.0
    """Vertical field of view: 67 mm wide at the tip, as the seed's wrist camera (Fig. 4)."""
    offset_m: float = 0.045
    """Lateral offset of the camera from the probe axis, along the flange x axis (m)."""
    aim_beyond_tip_m: float = 0.012
    """The optical axis meets the probe axis this far beyond the tip (m)."""
    msaa_samples: int = 4
    exposure: float = 0.10
    """Gain applied to the scene lights in this camera (low: dark tissue, bright spot)."""


@dataclass
class LightingConfig:
    """Room lighting of the scene (randomised for data sets)."""

    key_pos_m: tuple[float, float, float] = (0.9, -0.3, 1.4)
    key_diffuse: float = 0.65
    key_ambient: float = 0.15
    key_specular: float = 0.25
    headlight_diffuse: float = 0.25
    headlight_ambient: float = 0.10
    intensity_range: tuple[float, float] = (0.6, 1.4)
    direction_jitter_m: float = 0.4
    tint_range: float = 0.10
    """Randomisation: samples' colour multipliers in 1 +- tint_range."""
    texture_scale_range: tuple[float, float] = (0.8, 1.3)


@dataclass
class TwinConfig:
    """The MuJoCo digital twin of the DRS scanning cell."""

    seed: int = 0
    """Seeds the sample surfaces and textures and the twin's random generator."""
    control_period_s: float = 0.005
    """Robot time advanced by one :meth:`MujocoTwin.step` (s)."""
    physics_dt_s: float = 0.001
    """MuJoCo time step (s); control_period_s must be a multiple of it."""
    platform_centre_m: tuple[float, float, float] = (0.60, 0.0, 0.05)
    """Centre of the platform's top face (m)."""
    home_height_m: float = 0.085
    """Height of the tip above the platform's top face at its centre in the home pose (m):
    about 60 mm above the samples."""
    above_sample_height_m: float = 0.030
    """Height of the tip above a sample's centre after :meth:`MujocoTwin.set_sample` (m)."""
    home_seed_q_deg: tuple[float, ...] = (0.0, 45.0, 0.0, -90.0, 0.0, 45.0, 0.0)
    """Start of the IK search for the home pose (the data sheet's common home, wrist pitched)."""
    contact_timeconst_s: float = 0.003
    settle_time_s: float = 0.2
    """Physics time run (arm held) after a teleport so the tissue settles in contact (s)."""
    render_threads: bool = True
    """Render each camera in its own worker thread on a copy of the model."""
    probe: ProbeConfig = field(default_factory=ProbeConfig)
    light: LightConfig = field(default_factory=LightConfig)
    scene_camera: SceneCameraConfig = field(default_factory=SceneCameraConfig)
    wrist_camera: WristCameraConfig = field(default_factory=WristCameraConfig)
    lighting: LightingConfig = field(default_factory=LightingConfig)
    samples: dict[str, SampleConfig] = field(default_factory=_default_samples)


def shifted_layout(samples: dict[str, SampleConfig], shift: int) -> dict[str, SampleConfig]:
    """The same samples with their places on the platform rotated: the ``i``-th sample (in the
    mapping's order) takes the ``offset_xy_m`` of the ``(i + shift) % n``-th. Data sets use it so
    that every place the scene camera sees tissue at is covered by the training samples too."""
    names = list(samples)
    n = len(names)
    return {
        name: replace(samples[name], offset_xy_m=samples[names[(i + shift) % n]].offset_xy_m)
        for i, name in enumerate(names)
    }
