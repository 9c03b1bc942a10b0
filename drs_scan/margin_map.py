"""The margin map: registered, classified spectra interpolated on a grid of the sample frame,
the estimated tissue boundary as a contour, drawn over the scene image and written as data.

Inputs are what a real system has: the spectra with their registration (sample-frame point,
scene pixel, tip position), the trained tissue classifier, the calibrated scene camera and the
cell description. No simulation truth (the evaluation scores the result against it elsewhere).

Fields on the grid (sample frame, mm): ``intensity`` (mu_i), ``hb_index`` (haemoglobin index:
mean log-reflectance 600-700 nm minus 530-590 nm, the depth of the haem Q bands), ``p_tumour``
(classifier probability of the ``target`` class), ``class_index`` and ``confidence`` (the most
probable class and its probability). Linear interpolation of the spectra that are not OOD;
cells farther than ``mask_mm`` from every such spectrum are empty (NaN). The boundary is the
``p_tumour = 0.5`` contour.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.spectro.classifier import TissueClassifier
from services.spectro.registration import SceneCamera

log = logging.getLogger(__name__)

TARGET_CLASS = "tumour"


class MapError(ValueError):
    """Too few usable spectra for a map."""


@dataclass
class MapConfig:
    """Grid and selection of the map."""

    cell_mm: float = 0.25
    mask_mm: float = 1.6
    """Cells farther than this from every used spectrum are left empty (2 mm spacing: ~0.8 spacing)."""
    pad_mm: float = 1.0
    stages: list[str] = field(default_factory=lambda: ["scan"])
    line_ids: list[str] = field(default_factory=list)
    """Only the spectra of these targets (area ids); empty: every target of the session."""
    target_class: str = TARGET_CLASS
    level: float = 0.5
    smooth_mm: float = 0.8
    """Gaussian (sigma, mm) applied to the tumour probability before the contour: between two
    raster rows the linear interpolation gives a staircase at the mid-line; smoothing across
    about half a spacing turns it into a curve through the rows' crossings (0: no smoothing)."""


@dataclass
class SpectraTable:
    """Registered spectra as arrays (N rows)."""

    wavelength_nm: np.ndarray
    mu: np.ndarray
    xy_mm: np.ndarray
    tip_m: np.ndarray
    tip_px: np.ndarray
    stamp_ns: np.ndarray
    stage: np.ndarray
    line_id: np.ndarray
    sample_frame: str

    @classmethod
    def from_bodies(cls, bodies: list[dict[str, Any]], stages: list[str] | None = None,
                    line_ids: list[str] | None = None) -> SpectraTable:
        """From recorded spectrum bodies (JSON dicts) of one sample frame (the most common one),
        in ``stages`` and of ``line_ids`` (empty: any)."""
        use = [b for b in bodies if b.get("sample_frame") and len(b.get("surface_xy_mm", [])) == 2
               and (not stages or b.get("stage") in stages) and (not line_ids or b.get("line_id") in line_ids)]
        if not use:
            raise MapError("no registered spectra (sample frame and surface point) in the selected stages")
        frames, counts = np.unique([b["sample_frame"] for b in use], return_counts=True)
        frame = str(frames[counts.argmax()])
        use = [b for b in use if b["sample_frame"] == frame]
        wl = np.asarray(use[0]["wavelength_nm"], float)
        px = [b["tip_px"] if len(b.get("tip_px", [])) == 2 else [np.nan, np.nan] for b in use]
        return cls(wl, np.asarray([b["mu_drs"] for b in use], float),
                   np.asarray([b["surface_xy_mm"] for b in use], float),
                   np.asarray([b["tip_pos_m"] for b in use], float), np.asarray(px, float),
                   np.asarray([b["stamp_ns"] for b in use], np.int64), np.asarray([b["stage"] for b in use]),
                   np.asarray([b.get("line_id", "") for b in use]), frame)


def hb_index(wavelength_nm: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """Haemoglobin index per spectrum: mean ln(mu) over 600-700 nm minus over 530-590 nm."""
    wl = np.asarray(wavelength_nm)
    lm = np.log(np.clip(np.atleast_2d(mu), 1e-4, None))
    red = (wl >= 600) & (wl <= 700)
    green = (wl >= 530) & (wl <= 590)
    return lm[:, red].mean(1) - lm[:, green].mean(1)


@dataclass
class MarginMap:
    """The map: grid axes (mm), fields (ny, nx), per-spectrum results, boundary polylines."""

    sample_frame: str
    x_mm: np.ndarray
    y_mm: np.ndarray
    fields: dict[str, np.ndarray]
    classes: list[str]
    points: dict[str, np.ndarray]
    boundary_mm: list[np.ndarray]
    boundary_px: list[np.ndarray] = field(default_factory=list)
    grid_px: np.ndarray | None = None
    """(ny, nx, 2) pixel of each grid node (NaN where unknown), for drawing over the image."""

    def geojson(self) -> dict[str, Any]:
        """The boundary as GeoJSON: one MultiLineString in the sample frame (mm), one in scene pixels."""
        def feature(lines: list[np.ndarray], frame: str, units: str) -> dict[str, Any]:
            return {"type": "Feature", "properties": {"frame": frame, "units": units, "name": "boundary",
                                                      "class": "tumour margin (p = 0.5)"},
                    "geometry": {"type": "MultiLineString",
                                 "coordinates": [np.round(ln, 3).tolist() for ln in lines]}}
        feats = [feature(self.boundary_mm, f"sample:{self.sample_frame}", "mm")]
        if self.boundary_px:
            feats.append(feature(self.boundary_px, "scene_image", "px"))
        return {"type": "FeatureCollection", "features": feats}


def _interp(xy: np.ndarray, values: np.ndarray, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    from scipy.interpolate import griddata

    if len(xy) < 3:
        return np.full(gx.shape, np.nan)
    try:
        return griddata(xy, values, (gx, gy), method="linear")
    except Exception as exc:  # qhull refuses collinear points: fall back to the nearest value
        log.warning("linear interpolation failed (%s): nearest", exc)
        return griddata(xy, values, (gx, gy), method="nearest")


def _smooth(z: np.ndarray, sigma_cells: float) -> np.ndarray:
    """Normalised Gaussian smoothing of a field with empty (NaN) cells (they stay empty)."""
    from scipy.ndimage import gaussian_filter

    if sigma_cells <= 0:
        return z
    ok = np.isfinite(z)
    num = gaussian_filter(np.where(ok, z, 0.0), sigma_cells, mode="constant")
    den = gaussian_filter(ok.astype(float), sigma_cells, mode="constant")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(ok, num / den, np.nan)


def contours(x: np.ndarray, y: np.ndarray, z: np.ndarray, level: float) -> list[np.ndarray]:
    """Iso-lines of ``z`` (ny, nx) on axes ``x``, ``y`` at ``level`` (NaN cells excluded)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    z = np.ma.masked_invalid(z)
    if z.count() < 4 or not (z.min() < level < z.max()):
        return []
    fig, ax = plt.subplots()
    try:
        segs = ax.contour(x, y, z, [level]).allsegs[0]
    finally:
        plt.close(fig)
    return [np.asarray(ln) for ln in segs if len(ln) >= 2]


def build_map(table: SpectraTable, model: TissueClassifier, cfg: MapConfig | None = None,
              camera: SceneCamera | None = None, centre_m: tuple[float, float] | None = None) -> MarginMap:
    """Classify the spectra, interpolate the fields on the grid, find the boundary; with a camera
    and the sample centre (cell description), also the boundary and grid in scene pixels."""
    from scipy.spatial import cKDTree

    cfg = cfg or MapConfig()
    pred = model.predict(table.wavelength_nm, table.mu)
    if cfg.target_class in model.classes:
        p_t = pred.proba[:, model.classes.index(cfg.target_class)]
    else:
        p_t = np.zeros(len(table.mu))
    hb = hb_index(table.wavelength_nm, table.mu)
    intensity = table.mu.mean(1)
    ok = ~pred.ood
    if ok.sum() < 3:
        raise MapError(f"only {int(ok.sum())} of {len(ok)} spectra are in distribution: no map")
    xy = table.xy_mm[ok]
    lo = xy.min(0) - cfg.pad_mm
    hi = xy.max(0) + cfg.pad_mm
    gxa = np.arange(lo[0], hi[0] + cfg.cell_mm / 2, cfg.cell_mm)
    gya = np.arange(lo[1], hi[1] + cfg.cell_mm / 2, cfg.cell_mm)
    gx, gy = np.meshgrid(gxa, gya)
    dist, _ = cKDTree(xy).query(np.stack([gx.ravel(), gy.ravel()], 1))
    mask = (dist <= cfg.mask_mm).reshape(gx.shape)
    k = np.array([model.classes.index(c) for c in pred.label])
    proba_grid = np.stack([_interp(xy, pred.proba[ok, j], gx, gy) for j in range(len(model.classes))])
    fields = {
        "intensity": _interp(xy, intensity[ok], gx, gy),
        "hb_index": _interp(xy, hb[ok], gx, gy),
        "p_tumour": _interp(xy, p_t[ok], gx, gy),
        "tip_z_m": _interp(xy, table.tip_m[ok, 2], gx, gy),
    }
    with np.errstate(invalid="ignore"):
        cls_grid = np.where(np.isfinite(proba_grid).all(0), np.nan_to_num(proba_grid, nan=-1).argmax(0), -1)
    fields["class_index"] = cls_grid.astype(float)
    fields["confidence"] = np.nanmax(np.where(np.isfinite(proba_grid), proba_grid, -np.inf), axis=0)
    for name, arr in fields.items():
        fields[name] = np.where(mask & np.isfinite(arr), arr, np.nan)
    fields["class_index"] = np.where(np.isfinite(fields["class_index"]), fields["class_index"], -1)
    fields["p_tumour_smooth"] = _smooth(fields["p_tumour"], cfg.smooth_mm / cfg.cell_mm)
    boundary = contours(gxa, gya, fields["p_tumour_smooth"], cfg.level)
    points = {"xy_mm": table.xy_mm, "tip_px": table.tip_px, "tip_m": table.tip_m, "stamp_ns": table.stamp_ns,
              "class_index": k, "probability": pred.probability, "p_tumour": p_t, "ood": pred.ood,
              "hb_index": hb, "intensity": intensity, "line_id": table.line_id}
    m = MarginMap(table.sample_frame, gxa, gya, fields, list(model.classes), points, boundary)
    if camera is not None and centre_m is not None:
        z = fields["tip_z_m"]
        z_fill = np.where(np.isfinite(z), z, np.nanmedian(table.tip_m[:, 2]))
        world = np.stack([centre_m[0] + gx / 1000.0, centre_m[1] + gy / 1000.0, z_fill], -1)
        m.grid_px = camera.project(world.reshape(-1, 3)).reshape(gx.shape + (2,))
        m.boundary_px = [_boundary_px(ln, gxa, gya, z_fill, camera, centre_m) for ln in boundary]
    return m


def _boundary_px(line_mm: np.ndarray, gxa: np.ndarray, gya: np.ndarray, z: np.ndarray, camera: SceneCamera,
                 centre_m: tuple[float, float]) -> np.ndarray:
    from scipy.interpolate import RegularGridInterpolator

    zi = RegularGridInterpolator((gya, gxa), z, bounds_error=False, fill_value=float(np.nanmedian(z)))
    zz = zi(np.stack([line_mm[:, 1], line_mm[:, 0]], 1))
    world = np.stack([centre_m[0] + line_mm[:, 0] / 1000.0, centre_m[1] + line_mm[:, 1] / 1000.0, zz], 1)
    return camera.project(world)


def save_npz(m: MarginMap, path: Any) -> None:
    """The map as arrays: grid axes, every field, per-spectrum results, class names."""
    arrays: dict[str, Any] = {"x_mm": m.x_mm, "y_mm": m.y_mm, "classes": np.asarray(m.classes),
                              "sample_frame": np.asarray(m.sample_frame)}
    arrays.update({f"field_{k}": v for k, v in m.fields.items()})
    arrays.update({f"spectrum_{k}": v for k, v in m.points.items()})
    if m.grid_px is not None:
        arrays["grid_px"] = m.grid_px
    np.savez_compressed(path, **arrays)
