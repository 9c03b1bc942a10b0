"""``drs eval --area``: a campaign of area scans with randomised regions over the margin scene,
each spectrum classified and mapped as ``drs map`` does, scored against the twin's truth.

Regions: random convex quadrilaterals across the margin scene's true boundary (sample frame),
``region_mm`` wide. Per trial the map is built from the registered spectra only (classifier,
camera, cell description); the truth (inclusion geometry, contact heights) only scores it:

- ``coverage``: share of the region within 1 mm of an in-contact scan spectrum;
- ``boundary_err_mm``: distance from the estimated boundary (inside the region) to the true one,
  pooled over trials (median, p90);
- ``class_accuracy_far``: in-contact scan spectra more than 2 mm from the true boundary classed
  as their true tissue and not flagged OOD;
- ``ood_recall``: spectra taken with the probe 3 mm or more above the surface flagged OOD;
- ``height_err_mm.median``: |contact height - h*| over scan spectra;
- ``contact_lost_lines``: raster rows on which contact was lost (truth);
- ``cm2_per_min``: region area per minute of robot time from the first to the last scan spectrum.

``mode``: ``servo`` runs the raster on a launched twin system (servo's area target);
``scripted`` moves a scripted tip (boustrophedon in contact, approach from 30 mm and lift at the
end) through the sim spectrometer directly, for the map and classifier without servo; its
coverage, contact and throughput figures describe the script, not servo.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from common.errors import ConfigError
from services.spectro import margin
from services.spectro.classifier import TissueClassifier
from services.spectro.config import MarginConfig, RegistrationConfig, SimSpectrometerConfig
from services.spectro.registration import Registrar

from .area_trials import inside_polygon
from .margin_map import MapConfig, MarginMap, SpectraTable, build_map

log = logging.getLogger(__name__)


@dataclass
class AreaEvalConfig:
    """The area campaign (``drs eval --area --help``)."""

    trials: int = 3
    seed: int = 0
    mode: str = "servo"
    sample_id: str = "lamb_liver"
    region_mm: list[float] = field(default_factory=lambda: [14.0, 20.0])
    """Range of the region's side (mm, sample frame)."""
    spacing_mm: float = 2.0
    speed_mm_s: float = 5.0
    rate_hz: float = 20.0
    h_star_mm: float = 0.0
    height_noise_mm: float = 0.2
    """Scripted mode: contact height jitter (1 sigma, mm) along the raster."""
    model_path: str = "models/tissue/classifier.npz"
    perception: str = "oracle"
    """Servo mode: ``oracle`` (truth + noise, cameras off: cheap) or ``real`` (the trained networks)."""
    start_height_mm: float = 15.0
    """Servo mode: the tip is placed this far above the region's centre before each trial."""
    trial_timeout_s: float = 300.0
    run_dir: str = "runs/eval-area"
    """Where the launched systems run (servo mode) and each trial's map is written."""
    far_mm: float = 2.0
    lifted_mm: float = 3.0
    map: MapConfig = field(default_factory=MapConfig)


# --------------------------------------------------------------------------- geometry


def random_region(rng: np.random.Generator, inc: margin.Inclusion, size_mm: tuple[float, float]) -> np.ndarray:
    """A convex quadrilateral (4, 2) in the sample frame (mm) centred near the true boundary."""
    line = inc.polyline_mm(512)
    c = line[rng.integers(len(line) - 1)] + rng.normal(0.0, 2.0, 2)
    a, b = rng.uniform(*size_mm, 2) / 2
    th = rng.uniform(0, math.pi)
    corners = np.array([[-a, -b], [a, -b], [a, b], [-a, b]]) * rng.uniform(0.85, 1.0, (4, 1))
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    return c + corners @ rot.T


def polygon_area_mm2(poly: np.ndarray) -> float:
    """Shoelace area of a simple polygon (mm²)."""
    x, y = poly[:, 0], poly[:, 1]
    return float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2)


def raster_rows(poly: np.ndarray, spacing_mm: float) -> list[np.ndarray]:
    """Boustrophedon rows (each (2, 2): start, end) along x across a convex polygon, spaced
    ``spacing_mm`` in y (rows spread evenly, first and last half a spacing or less inside)."""
    y0, y1 = poly[:, 1].min(), poly[:, 1].max()
    n = max(1, math.ceil((y1 - y0) / spacing_mm))
    ys = y0 + (np.arange(n) + 0.5) * (y1 - y0) / n
    rows = []
    for i, y in enumerate(ys):
        xs = []
        for p, q in zip(poly, np.roll(poly, -1, axis=0), strict=True):
            if (p[1] - y) * (q[1] - y) <= 0 and p[1] != q[1]:
                xs.append(p[0] + (y - p[1]) * (q[0] - p[0]) / (q[1] - p[1]))
        if len(xs) >= 2:
            a, b = min(xs), max(xs)
            rows.append(np.array([[a, y], [b, y]]) if i % 2 == 0 else np.array([[b, y], [a, y]]))
    return rows


# --------------------------------------------------------------------------- scripted trials


@dataclass
class TrialSpectra:
    """A trial's spectra as recorded bodies, with the truth to score them."""

    bodies: list[dict[str, Any]]
    truth_xy_mm: np.ndarray
    truth_height_mm: np.ndarray
    truth_row: np.ndarray
    robot_s: float
    extra: dict[str, Any] = field(default_factory=dict)


def scripted_trial(cfg: AreaEvalConfig, region: np.ndarray, rng: np.random.Generator,
                   sim_cfg: SimSpectrometerConfig, reg_cfg: RegistrationConfig) -> TrialSpectra:
    """The tip scripted through an approach (30 mm → contact), the raster in contact and a lift,
    spectra from the sim spectrometer at ``rate_hz``, each registered as the service does."""
    from services.spectro.scenarios import calibrated_sim, indentation_force_n

    cs = calibrated_sim(cfg.seed, cfg=sim_cfg)
    registrar = Registrar(reg_cfg)
    cx, cy, _ = reg_cfg.samples[cfg.sample_id]
    step = cfg.speed_mm_s / cfg.rate_hz
    rows = raster_rows(region, cfg.spacing_mm)
    path: list[tuple[float, float, float, str, int]] = []  # x, y, height, stage, row
    start = rows[0][0]
    for h in np.arange(30.0, 0.0, -step):
        path.append((start[0], start[1], float(h), "approach", -1))
    prev = None
    for k, row in enumerate(rows):
        if prev is not None:  # slide in contact to the next row's start
            seg = np.linspace(prev, row[0], max(2, int(np.linalg.norm(row[0] - prev) / step) + 1))
            path += [(p[0], p[1], 0.0, "scan", -1) for p in seg[1:-1]]
        seg = np.linspace(row[0], row[1], max(2, int(np.linalg.norm(row[1] - row[0]) / step) + 1))
        path += [(p[0], p[1], 0.0, "scan", k) for p in seg]
        prev = row[1]
    end = rows[-1][1]
    for h in np.arange(step, 30.0, step):
        path.append((end[0], end[1], float(h), "lift", -1))
    bodies, xy, hs, rws = [], [], [], []
    z0 = 0.07  # nominal contact plane (m): the registration needs a tip z, the map only its spread
    for i, (x, y, h, stage, k) in enumerate(path):
        if stage == "scan":
            h = h + float(rng.normal(cfg.h_star_mm, cfg.height_noise_mm))
        force = indentation_force_n(cfg.sample_id, h)
        proc = cs.spectrum(cfg.sample_id, h, force, (x, y))
        tip = [cx + x / 1000.0, cy + y / 1000.0, z0 + h / 1000.0]
        r = registrar.register(tip)
        bodies.append({"stamp_ns": int(i * 1e9 / cfg.rate_hz), "wavelength_nm": proc.wavelength_nm,
                       "mu_drs": proc.mu_drs[0], "stage": stage, "line_id": f"row{k}", "tip_pos_m": tip,
                       "tip_px": r.tip_px, "sample_frame": r.sample_frame, "surface_xy_mm": r.surface_xy_mm})
        xy.append((x, y))
        hs.append(h)
        rws.append(k)
    n_scan = sum(1 for p in path if p[3] == "scan")
    return TrialSpectra(bodies, np.asarray(xy), np.asarray(hs), np.asarray(rws), n_scan / cfg.rate_hz)


# --------------------------------------------------------------------------- scoring


def score_trial(cfg: AreaEvalConfig, m: MarginMap, trial: TrialSpectra, region: np.ndarray,
                inc: margin.Inclusion, model: TissueClassifier) -> dict[str, Any]:
    """Every figure of one trial (see the module doc)."""
    from scipy.spatial import cKDTree

    stage = np.asarray([b["stage"] for b in trial.bodies])
    contact = (stage == "scan") & (trial.truth_height_mm <= 0.5) & np.isfinite(trial.truth_xy_mm).all(1)
    # coverage: region cells within 1 mm of an in-contact scan spectrum
    lo, hi = region.min(0), region.max(0)
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0], 0.25), np.arange(lo[1], hi[1], 0.25))
    cells = np.stack([gx.ravel(), gy.ravel()], 1)
    cells = cells[inside_polygon(cells, region)]
    d, _ = cKDTree(trial.truth_xy_mm[contact]).query(cells) if contact.any() else (np.full(len(cells), np.inf), None)
    coverage = float((d <= 1.0).mean())
    # boundary: estimated contour points inside the region, resampled at 0.25 mm
    est = [_resample(ln, 0.25) for ln in m.boundary_mm]
    est_pts = np.vstack(est) if est else np.zeros((0, 2))
    est_pts = est_pts[inside_polygon(est_pts, region)] if len(est_pts) else est_pts
    true_line = inc.polyline_mm(4096)
    err = margin.polyline_distance_mm(est_pts, true_line) if len(est_pts) else np.zeros(0)
    true_in = true_line[inside_polygon(true_line, region)]
    missed = (margin.polyline_distance_mm(true_in, est_pts) if len(est_pts) >= 2 and len(true_in)
              else np.full(len(true_in), np.inf))
    # classification far from the boundary
    pred = model.predict(np.asarray(trial.bodies[0]["wavelength_nm"]), np.asarray([b["mu_drs"] for b in trial.bodies]))
    xy = np.nan_to_num(trial.truth_xy_mm, nan=1e6)  # off the sample: far from everything, not scored
    truth_label = np.where(inc.inside(xy), margin.TUMOUR_ID, cfg.sample_id)
    far = contact & (inc.distance_mm(xy) > cfg.far_mm)
    correct = (pred.label == truth_label) & ~pred.ood
    lifted = trial.truth_height_mm >= cfg.lifted_mm
    scan = stage == "scan"
    rows = trial.truth_row
    lost_rows = {int(k) for k in np.unique(rows[rows >= 0]) if (trial.truth_height_mm[rows == k] > 0.5).any()}
    return {
        "region_mm": np.round(region, 2).tolist(), "area_mm2": polygon_area_mm2(region),
        "spectra": len(trial.bodies), "scan_spectra": int(scan.sum()),
        "coverage": coverage,
        "boundary_points": int(len(err)),
        "boundary_err_mm": err,
        "boundary_missed_frac": float((missed > 1.0).mean()) if len(missed) else 0.0,
        "far": int(far.sum()), "far_correct": int((correct & far).sum()),
        "lifted": int(lifted.sum()), "lifted_ood": int((pred.ood & lifted).sum()),
        "height_err_mm": np.abs(trial.truth_height_mm[scan] - cfg.h_star_mm),
        "rows": int(len(np.unique(rows[rows >= 0]))), "contact_lost_rows": len(lost_rows),
        "robot_s": trial.robot_s,
        **trial.extra,
    }


def _resample(line: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return line[:1]
    t = np.arange(0.0, s[-1] + 1e-9, step)
    return np.stack([np.interp(t, s, line[:, 0]), np.interp(t, s, line[:, 1])], 1)


def summarise(cfg: AreaEvalConfig, rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The ``area`` block of the JSON from the trial rows."""
    err = np.concatenate([r["boundary_err_mm"] for r in rows]) if rows else np.zeros(0)
    h = np.concatenate([r["height_err_mm"] for r in rows]) if rows else np.zeros(0)
    far = sum(r["far"] for r in rows)
    lifted = sum(r["lifted"] for r in rows)
    area = sum(r["area_mm2"] for r in rows)
    robot_s = sum(r["robot_s"] for r in rows)
    return {
        "mode": cfg.mode, "seed": cfg.seed, "sample_id": cfg.sample_id, "trials": len(rows),
        "spacing_mm": cfg.spacing_mm, "speed_mm_s": cfg.speed_mm_s,
        "coverage": float(np.mean([r["coverage"] for r in rows])) if rows else None,
        "coverage_min": float(np.min([r["coverage"] for r in rows])) if rows else None,
        "boundary_err_mm": {"median": _q(err, 0.5), "p90": _q(err, 0.9), "n": int(len(err))},
        "boundary_missed_frac": float(np.mean([r["boundary_missed_frac"] for r in rows])) if rows else None,
        "class_accuracy_far": sum(r["far_correct"] for r in rows) / far if far else None,
        "far_spectra": far,
        "ood_recall": sum(r["lifted_ood"] for r in rows) / lifted if lifted else None,
        "lifted_spectra": lifted,
        "height_err_mm": {"median": _q(h, 0.5), "p90": _q(h, 0.9)},
        "contact_lost_lines": sum(r["contact_lost_rows"] for r in rows),
        "lines": sum(r["rows"] for r in rows),
        "cm2_per_min": (area / 100.0) / (robot_s / 60.0) if robot_s > 0 else None,
    }


def _q(a: np.ndarray, q: float) -> float | None:
    return float(np.quantile(a, q)) if len(a) else None


def run_area_campaign(cfg: AreaEvalConfig,
                      progress: Callable[[dict[str, Any]], object] | None = None) -> dict[str, Any]:
    """Run the campaign; returns ``{"area": summary, "trials": rows}`` (rows JSON-friendly).
    ``progress`` gets the same for the trials done so far after each trial."""
    model = TissueClassifier.load(cfg.model_path)
    mcfg = replace(MarginConfig(), enabled=True, sample_id=cfg.sample_id)
    inc = margin.Inclusion.from_config(mcfg)
    sim_cfg = replace(SimSpectrometerConfig(), margin=mcfg)
    reg_cfg = RegistrationConfig()
    rng = np.random.default_rng([cfg.seed, 24])
    regions = [random_region(rng, inc, (cfg.region_mm[0], cfg.region_mm[1])) for _ in range(cfg.trials)]
    rows: list[dict[str, Any]] = []

    def done(row: dict[str, Any]) -> None:
        rows.append(row)
        if progress is not None:
            progress(_result(cfg, rows))

    if cfg.mode == "scripted":
        for i, region in enumerate(regions):
            trial = scripted_trial(replace(cfg, seed=cfg.seed * 1000 + i), region, rng, sim_cfg, reg_cfg)
            done(_scored(cfg, i, trial, region, inc, model))
    elif cfg.mode == "servo":
        from .area_servo import AreaSystem

        with AreaSystem(cfg, cfg.run_dir) as system:
            scfg = replace(cfg, h_star_mm=system.h_star_mm)
            for i, region in enumerate(regions):
                done(_scored(scfg, i, system.trial(i, region), region, inc, model))
    else:
        raise ConfigError(f"area eval mode {cfg.mode!r}: want servo or scripted")
    return _result(cfg, rows)


def _result(cfg: AreaEvalConfig, rows: list[dict[str, Any]]) -> dict[str, Any]:
    out_rows = [{k: (_brief(v) if isinstance(v, np.ndarray) else v) for k, v in r.items()} for r in rows]
    return {"area": summarise(cfg, rows), "trials": out_rows}


def _scored(cfg: AreaEvalConfig, i: int, trial: TrialSpectra, region: np.ndarray, inc: margin.Inclusion,
            model: TissueClassifier) -> dict[str, Any]:
    """Map one trial's spectra (as ``drs map`` does), write it to ``run_dir/trial-<i>/`` with the
    true boundary, and score it against the truth."""
    from pathlib import Path

    from .map_output import write_map_outputs

    table = SpectraTable.from_bodies(trial.bodies, cfg.map.stages)
    reg = RegistrationConfig()
    cx, cy, _ = reg.samples[cfg.sample_id]
    m = build_map(table, model, cfg.map, Registrar(reg).camera, (cx, cy))
    out = Path(cfg.run_dir) / f"{cfg.mode}-seed{cfg.seed}" / f"trial-{i}"
    write_map_outputs(m, out, None, title=f"trial {i}", truth_mm=inc.polyline_mm(1024), region_mm=region)
    row = score_trial(cfg, m, trial, region, inc, model)
    log.info("area trial %d: coverage %.3f, boundary median %.2f mm", i, row["coverage"],
             float(np.median(row["boundary_err_mm"])) if len(row["boundary_err_mm"]) else float("nan"))
    return row


def _brief(a: np.ndarray) -> dict[str, Any]:
    return {"n": int(len(a)), "median": _q(a, 0.5), "p90": _q(a, 0.9)}


def area_tables(result: dict[str, Any]) -> str:
    """Markdown: the must-reach figures beside ours, and one row per trial."""
    a = result["area"]

    def f(v: Any, d: int = 3) -> str:
        return "–" if v is None else (f"{v:.{d}f}" if isinstance(v, float) else str(v))

    lines = [f"### Area scans ({a['mode']}, seed {a['seed']}, {a['trials']} trials on {a['sample_id']})", "",
             "| figure | must reach | ours |", "|---|---|---|",
             f"| coverage (within 1 mm, {a['spacing_mm']} mm spacing) | >= 0.95 | {f(a['coverage'])} |",
             f"| boundary error median (mm) | <= 1.0 | {f(a['boundary_err_mm']['median'], 2)} |",
             f"| boundary error p90 (mm) | <= 2.0 | {f(a['boundary_err_mm']['p90'], 2)} |",
             f"| class accuracy > 2 mm from the boundary | >= 0.95 | {f(a['class_accuracy_far'])} "
             f"(n={a['far_spectra']}) |",
             f"| OOD recall, lifted >= 3 mm | >= 0.95 | {f(a['ood_recall'])} (n={a['lifted_spectra']}) |",
             f"| height error median (mm) | <= 0.5 | {f(a['height_err_mm']['median'], 2)} |",
             f"| lines with contact lost | 0 | {a['contact_lost_lines']} of {a['lines']} |",
             f"| throughput (cm²/min) | >= 2 | {f(a['cm2_per_min'], 2)} |", "",
             "| trial | area mm² | spectra | coverage | boundary median / p90 (mm) | far correct | lifted OOD |",
             "|---|---|---|---|---|---|---|"]
    for i, r in enumerate(result["trials"]):
        b = r["boundary_err_mm"]
        lines.append(f"| {i} | {r['area_mm2']:.0f} | {r['spectra']} | {r['coverage']:.3f} | "
                     f"{f(b['median'], 2)} / {f(b['p90'], 2)} | {r['far_correct']}/{r['far']} | "
                     f"{r['lifted_ood']}/{r['lifted']} |")
    return "\n".join(lines)
