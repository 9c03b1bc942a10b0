"""The light spot of the DRS probe, drawn as an emissive decal (MuJoCo lights are per vertex).

:func:`decal_layout` turns the probe's height over the surface into the radii and colours of
the decal's concentric discs (:data:`~services.robot_io.sim.mjcf.DECAL_GEOMS`, bottom to top):

- out of contact (height h > 0 mm along the probe axis): a core disc of radius
  ``r_tip + h tan(asin(NA))`` whose level falls as ``(r_tip / r_spot)^2`` (~1/h^2 far away),
  surrounded by a halo of light diffusing in the tissue (exponential falloff, tissue-tinted);
- in contact, pressed in by d mm: the core stays under the tip, the halo narrows and brightens
  with d, and a darker dimple ring of radius growing with d appears around it.

A level L >= 1 is an opaque disc of colour ``min(1, L * glow)`` (saturating to white); L < 1 is
the glow colour blended over the tissue with alpha L, so a dim spot adds light to the tissue
rather than darkening it. All figures are **assumptions** (``LightConfig``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import LightConfig
from .mjcf import HALO_RINGS

HALO_STEPS = (0.25, 0.55, 0.9, 1.3, 1.8, 2.4, 3.1, 4.0)
"""Outer radius of halo ring j (1 = innermost) beyond the spot edge, in halo widths."""
assert len(HALO_STEPS) == HALO_RINGS


@dataclass(frozen=True)
class DecalLayout:
    """Radii (m) and RGBA of the decal discs, bottom (dimple) to top (core), and which of them
    form the labelled illuminated area."""

    radii_m: np.ndarray
    rgba: np.ndarray
    lit: np.ndarray
    """bool per disc: part of the illuminated area (scene light mask)."""
    spot_radius_m: float
    in_contact: bool


def _disc_colour(level: float, glow_rgb: np.ndarray) -> np.ndarray:
    if level >= 1.0:
        return np.append(np.minimum(1.0, level * glow_rgb), 1.0)
    return np.append(glow_rgb, max(level, 0.0))


def decal_layout(height_mm: float, tip_radius_m: float, glow_rgb: tuple[float, float, float],
                 cfg: LightConfig) -> DecalLayout:
    """Decal of the light spot for the tip ``height_mm`` above the surface along the probe axis
    (negative: pressed in by that much)."""
    glow = np.asarray(glow_rgb, dtype=float)
    r_tip_mm = tip_radius_m * 1000.0
    if height_mm > 0.0:
        pressed = 0.0
        spot_mm = r_tip_mm + height_mm * np.tan(np.arcsin(cfg.fibre_na))
        irradiance = (r_tip_mm / spot_mm) ** 2
        width_mm = cfg.halo_width_mm
    else:
        pressed = -height_mm
        spot_mm = r_tip_mm
        irradiance = 1.0 + cfg.press_gain_per_mm * pressed
        width_mm = cfg.halo_width_mm * max(0.3, 1.0 - cfg.press_shrink_per_mm * pressed)
    steps = np.asarray(HALO_STEPS)
    inner = np.concatenate([[0.0], steps[:-1]])
    halo_radii = spot_mm + width_mm * steps  # ring 1 .. HALO_RINGS
    halo_levels = cfg.halo_gain * irradiance * np.exp(-inner)
    dimple_mm = r_tip_mm + width_mm + cfg.dimple_radius_per_mm * pressed
    dimple_alpha = min(0.3, cfg.dimple_darkness_per_mm * pressed)

    radii = [dimple_mm if pressed > 0 else 0.01, *halo_radii[::-1], spot_mm]
    rgba = [np.array([0.0, 0.0, 0.0, dimple_alpha]),
            *(_disc_colour(float(lv), glow) for lv in halo_levels[::-1]),
            _disc_colour(cfg.core_gain * irradiance, glow)]
    lit = [False, *(np.exp(-inner[::-1]) >= cfg.mask_relative_level), True]
    return DecalLayout(np.asarray(radii) / 1000.0, np.asarray(rgba), np.asarray(lit, dtype=bool),
                       spot_mm / 1000.0, pressed > 0)
