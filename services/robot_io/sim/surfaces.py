"""Procedural surfaces of the tissue samples: height fields (smooth bumps) and textures.

Everything is generated from a seed with numpy, so the same seed gives the same samples.
Height fields are returned normalised to [0, 1] (MuJoCo's ``hfield_data`` convention: row r is
at y = -size + r * step, column c at x = -size + c * step); textures are tileable (built by
filtering white noise in the Fourier domain) so a texture repeat other than 1 shows no seam.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import SampleConfig

HFIELD_N = 41
"""Rows = columns of every sample's height field: 1.75 mm spacing on a 70 mm block, fine enough
for the smooth bumps (65 rows doubled the render cost of the wrist camera)."""
TEXTURE_N = 256
"""Width = height of every sample's texture (0.27 mm per texel on a 70 mm block)."""


def _sample_rng(seed: int, index: int, purpose: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), int(index), int(purpose)])


def height_field(spec: SampleConfig, seed: int, index: int) -> np.ndarray:
    """Surface relief of one sample, (HFIELD_N, HFIELD_N) in [0, 1] (times ``relief_m`` = metres).

    A sum of smooth Gaussian bumps and dents plus a gentle tilt; "folds" samples add low ridges.
    """
    rng = _sample_rng(seed, index, 1)
    half = spec.size_m / 2
    axis = np.linspace(-half, half, HFIELD_N)
    x, y = np.meshgrid(axis, axis)  # rows along y, columns along x
    z = 0.15 * (rng.uniform(-1, 1) * x + rng.uniform(-1, 1) * y) / half
    for _ in range(spec.bump_count):
        cx, cy = rng.uniform(-0.8 * half, 0.8 * half, size=2)
        sigma = rng.uniform(*spec.bump_sigma_m)
        amp = rng.uniform(0.4, 1.0) * rng.choice([-1.0, 1.0], p=[0.3, 0.7])
        z += amp * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma**2))
    if spec.texture == "folds":
        angle = rng.uniform(0, np.pi)
        u = np.cos(angle) * x + np.sin(angle) * y
        z += 0.25 * np.sin(2 * np.pi * u / 0.018 + 0.6 * np.sin(2 * np.pi * (x - y) / 0.05))
    z -= z.min()
    return z / max(float(z.max()), 1e-9)


def _periodic_noise(rng: np.random.Generator, n: int, scale_px: float, anisotropy: float = 1.0,
                    angle_rad: float = 0.0) -> np.ndarray:
    """Tileable Gaussian-filtered noise, zero mean, unit standard deviation, (n, n)."""
    white = rng.standard_normal((n, n))
    f = np.fft.fftfreq(n)
    fx, fy = np.meshgrid(f, f)
    ca, sa = np.cos(angle_rad), np.sin(angle_rad)
    fu, fv = ca * fx + sa * fy, -sa * fx + ca * fy
    sigma_f = 1.0 / (2 * np.pi * scale_px)
    filt = np.exp(-0.5 * ((fu * anisotropy) ** 2 + fv**2) / sigma_f**2)
    out = np.real(np.fft.ifft2(np.fft.fft2(white) * filt))
    out -= out.mean()
    return out / max(float(out.std()), 1e-12)


def _pattern(spec: SampleConfig, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(brightness modulation (n, n) around 0, fat/highlight mask (n, n) in [0, 1])."""
    coarse = _periodic_noise(rng, n, n / 10)
    fine = _periodic_noise(rng, n, 1.5)
    none = np.zeros((n, n))
    if spec.texture == "silicone":
        return 0.7 * coarse + 0.3 * fine, none
    if spec.texture == "folds":
        ridges = np.sin(2 * np.pi * (9 * np.arange(n)[None, :] / n + 0.25 * coarse))
        return 0.5 * ridges + 0.4 * coarse + 0.2 * fine, none
    if spec.texture == "marbled":
        angle = rng.uniform(0, np.pi)
        fibres = _periodic_noise(rng, n, 1.2, anisotropy=12.0, angle_rad=angle)
        warp = _periodic_noise(rng, n, n / 14)
        veins = np.abs(_periodic_noise(rng, n, n / 18) + 0.35 * warp)
        fat = np.clip(1.0 - veins / 0.16, 0.0, 1.0) ** 1.5
        speckle = np.clip(_periodic_noise(rng, n, 2.5) - 2.2, 0.0, 1.0)
        return 0.35 * fibres + 0.4 * coarse, np.clip(fat + speckle, 0.0, 1.0)
    # glossy_liver: lobular mottling
    lobules = _periodic_noise(rng, n, 4.0)
    return 0.5 * coarse + 0.5 * np.tanh(lobules), none


def texture_rgb(spec: SampleConfig, seed: int, index: int, n: int = TEXTURE_N) -> np.ndarray:
    """Albedo texture of one sample, uint8 (n, n, 3) RGB, tileable."""
    rng = _sample_rng(seed, index, 2)
    modulation, fat = _pattern(spec, rng, n)
    base = np.asarray(spec.colour_rgb, dtype=float)
    rgb = base[None, None, :] * (1.0 + spec.texture_contrast * modulation[..., None])
    fat_rgb = np.array([0.92, 0.86, 0.72])
    rgb = rgb * (1.0 - fat[..., None]) + fat_rgb * fat[..., None]
    return (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def triangulated(field: np.ndarray, half_size_m: float, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
    """Height-field value (0-1) at local coordinates (m), interpolated on MuJoCo's own
    triangulation (each cell split along its (r, c)-(r+1, c+1) diagonal), so it agrees with the
    contact geometry to machine precision. Points outside are clamped to the edge."""
    n = field.shape[0]
    step = 2 * half_size_m / (n - 1)
    fx = np.clip((np.asarray(x_m, dtype=float) + half_size_m) / step, 0, n - 1 - 1e-9)
    fy = np.clip((np.asarray(y_m, dtype=float) + half_size_m) / step, 0, n - 1 - 1e-9)
    c0, r0 = np.floor(fx).astype(int), np.floor(fy).astype(int)
    tx, ty = fx - c0, fy - r0
    z00, z01 = field[r0, c0], field[r0, c0 + 1]
    z10, z11 = field[r0 + 1, c0], field[r0 + 1, c0 + 1]
    lower = z00 + (z01 - z00) * tx + (z11 - z01) * ty  # triangle (r,c), (r,c+1), (r+1,c+1)
    upper = z00 + (z10 - z00) * ty + (z11 - z10) * tx  # triangle (r,c), (r+1,c), (r+1,c+1)
    return np.where(tx >= ty, lower, upper)


def _triangulated_scalar(field: np.ndarray, half_size_m: float, x_m: float, y_m: float) -> float:
    """:func:`triangulated` for one point, in plain floats (no array overhead)."""
    n = field.shape[0]
    step = 2 * half_size_m / (n - 1)
    fx = min(max((x_m + half_size_m) / step, 0.0), n - 1 - 1e-9)
    fy = min(max((y_m + half_size_m) / step, 0.0), n - 1 - 1e-9)
    c0, r0 = int(fx), int(fy)
    tx, ty = fx - c0, fy - r0
    z00, z01 = float(field[r0, c0]), float(field[r0, c0 + 1])
    z10, z11 = float(field[r0 + 1, c0]), float(field[r0 + 1, c0 + 1])
    if tx >= ty:
        return z00 + (z01 - z00) * tx + (z11 - z01) * ty
    return z00 + (z10 - z00) * ty + (z11 - z10) * tx


@dataclass(frozen=True)
class SurfacePatch:
    """One sample's rest surface: a height field over a square footprint (world, m)."""

    sample_id: str
    centre_xy_m: tuple[float, float]
    half_size_m: float
    base_z_m: float
    relief_m: float
    field: np.ndarray

    def contains(self, x_m: np.ndarray | float, y_m: np.ndarray | float) -> np.ndarray:
        """bool: (x, y) lies on this patch."""
        return ((np.abs(np.asarray(x_m) - self.centre_xy_m[0]) <= self.half_size_m)
                & (np.abs(np.asarray(y_m) - self.centre_xy_m[1]) <= self.half_size_m))

    def height(self, x_m: np.ndarray | float, y_m: np.ndarray | float) -> np.ndarray:
        """Rest surface height (m) at world (x, y) (clamped at the patch edges)."""
        local_x = np.asarray(x_m) - self.centre_xy_m[0]
        local_y = np.asarray(y_m) - self.centre_xy_m[1]
        return self.base_z_m + self.relief_m * triangulated(self.field, self.half_size_m, local_x, local_y)


class SurfaceMap:
    """The rest surface of the cell: sample patches on a square platform on a table at z = 0."""

    def __init__(self, patches: list[SurfacePatch], platform_centre_m: tuple[float, float, float],
                 platform_half_m: float) -> None:
        self.patches = {p.sample_id: p for p in patches}
        self._platform = (float(platform_centre_m[0]), float(platform_centre_m[1]), float(platform_centre_m[2]))
        self._platform_half = float(platform_half_m)

    def sample_at(self, x_m: float, y_m: float) -> str:
        """Id of the sample whose footprint contains (x, y), "" if none."""
        for sid, patch in self.patches.items():
            if bool(patch.contains(x_m, y_m)):
                return sid
        return ""

    def heights(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        """Rest surface height (m) at each (x, y): sample, platform top or table."""
        x, y = np.broadcast_arrays(np.asarray(x_m, dtype=float), np.asarray(y_m, dtype=float))
        px, py, pz = self._platform
        on_platform = (np.abs(x - px) <= self._platform_half) & (np.abs(y - py) <= self._platform_half)
        z = np.where(on_platform, pz, 0.0)
        for patch in self.patches.values():
            inside = patch.contains(x, y)
            if inside.any():
                z = np.where(inside, patch.height(x, y), z)
        return z

    def height(self, x_m: float, y_m: float) -> float:
        """Rest surface height (m) at one point (a scalar fast path of :meth:`heights`)."""
        x, y = float(x_m), float(y_m)
        for patch in self.patches.values():
            cx, cy = patch.centre_xy_m
            if abs(x - cx) <= patch.half_size_m and abs(y - cy) <= patch.half_size_m:
                return patch.base_z_m + patch.relief_m * _triangulated_scalar(
                    patch.field, patch.half_size_m, x - cx, y - cy)
        px, py, pz = self._platform
        return pz if abs(x - px) <= self._platform_half and abs(y - py) <= self._platform_half else 0.0

    def axis_hit(self, origin_m: np.ndarray, direction: np.ndarray, back_m: float = 0.25,
                 iterations: int = 8) -> float | None:
        """Signed distance (m) along the unit ``direction`` from ``origin_m`` to the rest surface
        (negative: the origin is below it), for a downward-pointing axis; None if the axis points
        up or does not settle on the surface (fixed-point iteration of t = (z0 - S(xy(t))) / -dz)."""
        dz = float(direction[2])
        if dz > -0.2:
            return None
        t = 0.0
        for _ in range(iterations):
            p = origin_m + direction * t
            t = (float(origin_m[2]) - self.height(p[0], p[1])) / -dz
        p = origin_m + direction * t
        if t < -back_m or abs(p[2] - self.height(p[0], p[1])) > 1e-6:
            return None
        return t
