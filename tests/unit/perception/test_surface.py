"""The light centre on the tissue plane (services/perception/surface.py): the image of a disc's
centre, which the image centroid of its mask misses under perspective."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import ConfigError
from services.perception.config import PerceptionConfig
from services.perception.pipeline import surface_of
from services.perception.surface import SurfacePlane

Z_M = 0.07


def oblique_plane() -> SurfacePlane:
    """A camera 0.3 m from the disc, looking down at it 55 degrees off vertical (the twin's scene
    camera is ~0.5 m away, 56 degrees)."""
    tilt = np.radians(55.0)
    centre = np.array([0.0, 0.0, Z_M])
    cam = centre + 0.3 * np.array([0.0, -np.sin(tilt), np.cos(tilt)])
    z = (centre - cam) / np.linalg.norm(centre - cam)  # optical axis
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)  # image right
    R = np.stack([x, np.cross(z, x), z])  # image down completes it
    K = np.array([[960.0, 0.0, 320.0], [0.0, 960.0, 240.0], [0.0, 0.0, 1.0]])
    return SurfacePlane.from_camera(K, R, -R @ cam, Z_M)


def disc_mask(plane: SurfacePlane, radius_m: float) -> tuple[np.ndarray, tuple[int, int]]:
    """Pixels whose centres see the plane inside the disc of ``radius_m`` around (0, 0)."""
    origin = (200, 120)
    v, u = np.mgrid[0:240, 0:240]
    xy, _ = plane.to_plane(np.column_stack([u.ravel() + origin[0], v.ravel() + origin[1]]).astype(float))
    return (np.hypot(xy[:, 0], xy[:, 1]) <= radius_m).reshape(u.shape), origin


def test_image_and_plane_round_trip() -> None:
    plane = oblique_plane()
    xy = np.array([[0.0, 0.0], [0.01, -0.02], [-0.03, 0.015]])
    back, area = plane.to_plane(plane.to_image(xy))
    np.testing.assert_allclose(back, xy, atol=1e-12)
    assert np.all(area > 0)


@pytest.mark.parametrize("radius_m", [0.008, 0.012])
def test_plane_centroid_is_the_image_of_the_disc_centre(radius_m: float) -> None:
    plane = oblique_plane()
    mask, origin = disc_mask(plane, radius_m)
    (u0, v0), = plane.to_image(np.zeros((1, 2)))
    v, u = np.nonzero(mask)
    image_centroid = np.array([u.mean() + origin[0], v.mean() + origin[1]])
    centre = np.array(plane.centroid_px(mask, origin))
    assert np.hypot(*(centre - (u0, v0))) < 0.06  # within rasterisation error of the true centre
    assert np.hypot(*(image_centroid - (u0, v0))) > 0.2  # which the image centroid misses
    assert image_centroid[1] - v0 > 0  # towards the camera: the near half is the larger


def test_empty_mask_has_no_centre() -> None:
    assert oblique_plane().centroid_px(np.zeros((4, 4), bool), (0, 0)) is None


def test_configuration_errors_are_named(tmp_path) -> None:
    assert surface_of(PerceptionConfig()) is None  # the default: the seed's image centroid
    assert isinstance(surface_of(PerceptionConfig(light_centre="surface")), SurfacePlane)  # shipped calibration
    with pytest.raises(ConfigError, match="light_centre must be"):
        surface_of(PerceptionConfig(light_centre="middle"))
    with pytest.raises(ConfigError, match="scene camera calibration"):
        surface_of(PerceptionConfig(light_centre="surface", scene_camera_path=str(tmp_path / "none.npz")))
