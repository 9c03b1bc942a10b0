"""The light-spot model (pure function of the height along the probe axis)."""

from __future__ import annotations

import numpy as np
import pytest

from services.robot_io.sim import LightConfig
from services.robot_io.sim.light import decal_layout

R_TIP = 0.003175
GLOW = (1.0, 0.4, 0.3)


def test_spot_radius_follows_the_fibre_cone() -> None:
    cfg = LightConfig()
    for h in (1.0, 10.0, 40.0):
        lay = decal_layout(h, R_TIP, GLOW, cfg)
        expected = R_TIP + h / 1000 * np.tan(np.arcsin(0.22))
        assert lay.spot_radius_m == pytest.approx(expected)
        assert lay.radii_m[-1] == pytest.approx(expected)  # the core disc
        assert not lay.in_contact


def test_far_spot_dims_as_inverse_square_and_saturates_near() -> None:
    cfg = LightConfig()
    near = decal_layout(1.0, R_TIP, GLOW, cfg)
    np.testing.assert_allclose(near.rgba[-1], [1, 1, 1, 1])  # overexposed white core
    a, b = decal_layout(60.0, R_TIP, GLOW, cfg), decal_layout(120.0, R_TIP, GLOW, cfg)
    ratio = a.rgba[-1, 3] / b.rgba[-1, 3]  # dim cores: level = alpha
    ra, rb = a.spot_radius_m, b.spot_radius_m
    assert ratio == pytest.approx((rb / ra) ** 2, rel=1e-9)
    assert 3.0 < ratio < 4.0  # ~1/h^2 far away


def test_pressing_narrows_and_brightens_the_halo_and_opens_a_dimple() -> None:
    cfg = LightConfig()
    levels, widths, dimples = [], [], []
    for d in (0.0, 2.0, 5.0, 10.0):
        lay = decal_layout(-d, R_TIP, GLOW, cfg)
        assert lay.spot_radius_m == pytest.approx(R_TIP)
        halo = lay.radii_m[1:-1]  # outermost first
        widths.append(halo[0] - R_TIP)
        levels.append(lay.rgba[-2, :3].sum())  # innermost halo ring
        dimples.append((lay.radii_m[0], lay.rgba[0, 3]))
    assert all(np.diff(widths) < 0)
    assert all(np.diff(levels) >= 0) and levels[-1] > levels[0]
    assert dimples[0][1] == 0.0
    assert all(np.diff([r for r, _ in dimples[1:]]) > 0) and all(np.diff([a for _, a in dimples]) > 0)


def test_mask_is_the_core_and_the_bright_inner_halo() -> None:
    lay = decal_layout(10.0, R_TIP, GLOW, LightConfig())
    assert lay.lit[-1] and not lay.lit[0]  # core yes, dimple disc no
    lit_radii = lay.radii_m[lay.lit]
    unlit_halo = lay.radii_m[1:-1][~lay.lit[1:-1]]
    assert lit_radii.max() < unlit_halo.min()  # a solid disc, not a ring
