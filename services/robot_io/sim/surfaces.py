"""Procedural surfaces of the tissue samples: height fields (smooth bumps) and textures.

Everything is generated from a seed with numpy, so the same seed gives the same samples.
Height fields are returned normalised to [0, 1] (MuJoCo's ``hfield_data`` convention: row r is
at y = -size + r * step, column c at x = -size + c * step); textures are tileable (built by
filtering white noise in the Fourier domain) so a texture repeat other than 1 shows no seam.
"""

from __future__ import annotations

import numpy as np

from .config import SampleConfig

HFIELD_N = 65
"""Rows = columns of every sample's height field (1.1 mm spacing on a 70 mm block)."""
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


def bilinear(field: np.ndarray, half_size_m: float, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of a height field (rows along y) at local coordinates (m).

    Points outside are clamped to the edge. Used for decal placement, not for contact truth
    (which ray-casts MuJoCo's own triangulation).
    """
    n = field.shape[0]
    step = 2 * half_size_m / (n - 1)
    fx = np.clip((np.asarray(x_m) + half_size_m) / step, 0, n - 1 - 1e-9)
    fy = np.clip((np.asarray(y_m) + half_size_m) / step, 0, n - 1 - 1e-9)
    c0, r0 = np.floor(fx).astype(int), np.floor(fy).astype(int)
    tx, ty = fx - c0, fy - r0
    z00, z01 = field[r0, c0], field[r0, c0 + 1]
    z10, z11 = field[r0 + 1, c0], field[r0 + 1, c0 + 1]
    return (z00 * (1 - tx) + z01 * tx) * (1 - ty) + (z10 * (1 - tx) + z11 * tx) * ty
