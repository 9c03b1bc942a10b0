"""Area scans on a launched twin system, scored with simulation truth: contact through the raster,
coverage of the region and throughput.

:func:`run_area` sends an :class:`~common.schemas.AreaTarget` and records servo status, servo's
plan and simulation truth until servo ends the area (done/aborted) or rejects it.
:func:`score_area` scores the record:

- **contact**: truth's contact height during the scan's rows (``ServoStatus.row >= 0``) against
  ``h*`` (median of the absolute error), and per row whether the probe stayed on the tissue:
  a row's contact is lost when truth's contact height rises above ``lost_above_mm`` (0.5 mm
  of air gap) at any of its samples. (Not truth's ``in_contact``: it is "contact force > 0",
  and the twin's contact solver reports no force in about 40 % of the samples of a probe sliding
  0.1-0.3 mm pressed in, seen on the rump steak);
- **coverage**: the fraction of the region (grid points of the tissue surface whose scene-image
  pixel lies inside the target polygon) within ``radius_mm`` of the tip's in-contact path
  (truth tip positions in the scan stage with the contact height at most ``lost_above_mm``),
  horizontal distance;
- **throughput**: the region's area (the plan's, on the contact plane) per minute of robot time
  from servo's acceptance of the target to its ``done``.

The region's grid needs the tissue's surface and the scene camera's projection: the caller passes
them (the twin's ``surface_z_m`` and ``project_scene_px`` in-process). Robot time comes from
message stamps; the wall-time timeout only guards against a stopped system.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common import codec
from common.clock import NS_PER_S
from common.schemas import AreaPlan, AreaTarget, ServoStatus, SimTruth, Stage

from .client import ClientError, SystemClient

TERMINAL = (Stage.DONE, Stage.ABORTED)
log = logging.getLogger(__name__)


@dataclass
class AreaRecord:
    """What one area scan left on the bus."""

    target: AreaTarget
    final: ServoStatus
    plan: AreaPlan | None
    statuses: list[ServoStatus] = field(default_factory=list)
    truth: list[SimTruth] = field(default_factory=list)

    @property
    def accepted_ns(self) -> int:
        """Robot time of servo's first status on this area (its acceptance)."""
        return min(s.stamp_ns for s in self.statuses if s.line_id == self.target.line_id)


def run_area(client: SystemClient, target: AreaTarget, timeout_s: float = 300.0) -> AreaRecord:
    """Publish ``target`` and follow it to its end (ClientError when rejected or timed out)."""
    bus, keys = client.bus, client.keys
    status = bus.subscribe(keys.servo_status, capacity=100000)
    plans = bus.subscribe(keys.servo_plan, capacity=64)
    truth_box = client.truth_inbox()
    truth_box.drain()
    decoder = codec.DecodeCounter()
    rec: AreaRecord | None = None
    statuses: list[ServoStatus] = []
    truth: list[SimTruth] = []
    plan: AreaPlan | None = None
    try:
        bus.publish(keys.target, target)
        started = False
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and rec is None:
            rx = status.recv(timeout_s=0.2)
            batch = ([rx] if rx is not None else []) + status.drain()
            truth += [m for m in (decoder.decode(r.key, r.payload, SimTruth) for r in truth_box.drain()) if m]
            for r in plans.drain():
                p = decoder.decode(r.key, r.payload, AreaPlan)
                if p is not None and p.line_id == target.line_id:
                    plan = p
            for r in batch:
                s = decoder.decode(r.key, r.payload, ServoStatus)
                if s is None:
                    continue
                if s.refuses(target.line_id):
                    raise ClientError(f"servo rejected {target.line_id}: {s.reason} ({s.refusal})")
                if s.line_id != target.line_id:
                    continue
                statuses.append(s)
                started = started or s.stage not in TERMINAL
                if started and s.stage in TERMINAL:
                    rec = AreaRecord(target, s, plan, statuses, truth)
                    break
        if rec is None:
            raise ClientError(f"area {target.line_id}: no outcome within {timeout_s:.0f} s (wall)")
        _truth_until(client, decoder, rec)
        return rec
    finally:
        status.close()
        plans.close()


def _truth_until(client: SystemClient, decoder: codec.DecodeCounter, rec: AreaRecord, timeout_s: float = 10.0) -> None:
    box = client.truth_inbox()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and (not rec.truth or rec.truth[-1].stamp_ns < rec.final.stamp_ns):
        rx = box.recv(timeout_s=0.2)
        for r in ([rx] if rx is not None else []) + box.drain():
            m = decoder.decode(r.key, r.payload, SimTruth)
            if m is not None:
                rec.truth.append(m)


def region_grid(polygon_px: list[list[float]], surface_z_m: Callable[[float, float], float],
                project_px: Callable[[np.ndarray], np.ndarray], bbox_xy_m: tuple[float, float, float, float],
                step_m: float = 2.5e-4) -> np.ndarray:
    """Grid points (N, 2) (world x, y, m) of the tissue surface inside ``bbox_xy_m`` = (x0, y0,
    x1, y1) whose scene pixel (``project_px`` of the surface point) lies inside the polygon."""
    x0, y0, x1, y1 = bbox_xy_m
    xs, ys = np.meshgrid(np.arange(x0, x1, step_m), np.arange(y0, y1, step_m))
    xy = np.column_stack([xs.ravel(), ys.ravel()])
    z = np.array([surface_z_m(float(x), float(y)) for x, y in xy])
    px = project_px(np.column_stack([xy, z]))
    return xy[inside_polygon(px, np.asarray(polygon_px, float))]


def inside_polygon(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd rule: which of ``pts`` (N, 2) lie inside the closed polygon (M, 2)."""
    inside = np.zeros(len(pts), bool)
    for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        crosses = (a[1] > pts[:, 1]) != (b[1] > pts[:, 1])
        with np.errstate(divide="ignore", invalid="ignore"):
            x = a[0] + (pts[:, 1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1])
        inside ^= crosses & (pts[:, 0] < x)
    return inside


def distance_to_path(pts: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance of each point (N, 2) to the polyline ``path`` (K, 2) (inf for an empty path)."""
    best = np.full(len(pts), np.inf)
    if len(path) == 1:
        return np.linalg.norm(pts - path[0], axis=1)
    for a, b in zip(path[:-1], path[1:], strict=True):
        ab = b - a
        t = np.clip(((pts - a) @ ab) / max(float(ab @ ab), 1e-18), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(pts - (a + t[:, None] * ab), axis=1))
    return best


def _status_at(statuses: list[ServoStatus], stamps_ns: np.ndarray) -> list[ServoStatus | None]:
    st = sorted(statuses, key=lambda s: s.stamp_ns)
    st_ns = np.array([s.stamp_ns for s in st], np.int64)
    idx = np.searchsorted(st_ns, stamps_ns, side="right") - 1
    return [st[i] if i >= 0 else None for i in idx]


def score_area(rec: AreaRecord, h_star_mm: float, region_xy_m: np.ndarray, radius_mm: float = 1.0,
               lost_above_mm: float = 0.5) -> dict[str, Any]:
    """Contact, coverage and throughput of an area scan (module doc); ``region_xy_m`` from
    :func:`region_grid`."""
    truth = sorted((t for t in rec.truth if rec.accepted_ns <= t.stamp_ns <= rec.final.stamp_ns),
                   key=lambda t: t.stamp_ns)
    at = _status_at(rec.statuses, np.array([t.stamp_ns for t in truth], np.int64))
    on_row = [(t, s) for t, s in zip(truth, at, strict=True) if s is not None and s.stage == Stage.SCAN and s.row >= 0]
    h_err = np.array([t.contact_height_mm - h_star_mm for t, _ in on_row], float)
    rows: dict[int, list[bool]] = {}
    for t, s in on_row:
        rows.setdefault(s.row, []).append(t.contact_height_mm <= lost_above_mm)
    in_contact = [t for t, s in zip(truth, at, strict=True)
                  if s is not None and s.stage == Stage.SCAN and t.contact_height_mm <= lost_above_mm]
    path = np.array([t.tip_pos_m[:2] for t in in_contact], float).reshape(-1, 2)
    d = distance_to_path(region_xy_m, path) if len(path) else np.full(len(region_xy_m), np.inf)
    robot_min = (rec.final.stamp_ns - rec.accepted_ns) / NS_PER_S / 60.0
    area_mm2 = rec.plan.area_mm2 if rec.plan is not None else float("nan")
    planned = rec.plan.rows if rec.plan is not None else 0
    return {
        "final_stage": rec.final.stage, "reason": rec.final.reason,
        "rows_planned": planned, "rows_scanned": len(rows), "passes": len(rec.plan.passes_px) if rec.plan else 0,
        "spacing_mm": rec.plan.spacing_mm if rec.plan else float("nan"),
        "height_err_mm": {"median": float(np.median(np.abs(h_err))) if len(h_err) else float("nan"),
                          "p90": float(np.percentile(np.abs(h_err), 90)) if len(h_err) else float("nan")},
        "contact_lost_rows": int(sum(not all(v) for v in rows.values())),
        "pressed_fraction_on_rows": float(np.mean([t.contact_height_mm <= 0.0 for t, _ in on_row])) if on_row else 0.0,
        "max_height_on_rows_mm": float(max((t.contact_height_mm for t, _ in on_row), default=float("nan"))),
        "coverage": float(np.mean(d <= radius_mm / 1e3)) if len(d) else 0.0,
        "coverage_radius_mm": radius_mm, "region_points": int(len(region_xy_m)),
        "area_mm2": float(area_mm2), "robot_time_s": robot_min * 60.0,
        "cm2_per_min": float(area_mm2 / 100.0 / robot_min) if robot_min > 0 else float("nan"),
        "area_done": float(max((s.area_done for s in rec.statuses), default=0.0)),
    }


@dataclass
class AreaBenchConfig:
    """``drs bench area``: rectangles of ``size_mm`` (x, y on the tissue) at random places on the
    samples (``margin_mm`` inside each sample's edge), the tip placed ``start_height_mm`` above
    the region's centre before each."""

    trials: int = 4
    seed: int = 2
    samples: list[str] = field(default_factory=lambda: ["rump_steak", "liver_phantom", "lamb_liver",
                                                         "stomach_phantom"])
    size_mm: tuple[float, float] = (20.0, 15.0)
    spacing_mm: float = 2.0
    speed_mm_s: float = 5.0
    start_height_mm: float = 10.0
    sample_half_mm: float = 35.0
    margin_mm: float = 8.0


def rectangle_target(twin: Any, centre_xy_m: tuple[float, float], size_mm: tuple[float, float], spacing_mm: float,
                     speed_mm_s: float, line_id: str, sample_id: str) -> tuple[AreaTarget, tuple[float, ...]]:
    """An area target outlining a rectangle of the tissue (its corners' scene pixels, from the
    twin's camera and surface) and the rectangle's bounds (x0, y0, x1, y1)."""
    cx, cy = centre_xy_m
    hx, hy = size_mm[0] / 2e3, size_mm[1] / 2e3
    corners = [(cx - hx, cy - hy), (cx + hx, cy - hy), (cx + hx, cy + hy), (cx - hx, cy + hy)]
    pts = np.array([[x, y, twin.surface_z_m(x, y)] for x, y in corners])
    poly = twin.project_scene_px(pts).round(2).tolist()
    return AreaTarget(poly, spacing_mm, speed_mm_s, line_id, sample_id), (cx - hx, cy - hy, cx + hx, cy + hy)


def area_benchmark(cfg: AreaBenchConfig,
                   progress: Callable[[dict[str, Any]], object] | None = None) -> dict[str, Any]:
    """Area scans on the in-process twin rig (:mod:`drs_scan.twin_rig`, oracle perception), each
    scored with :func:`score_area`; the medians over the trials. ``progress`` gets the summary
    of the trials so far after each one."""
    from services.servo.config import ServoConfig

    from .twin_rig import twin_system

    rng = np.random.default_rng(cfg.seed)
    mixer = ServoConfig().mixer
    rows: list[dict[str, Any]] = []
    with twin_system() as (client, twin):
        features, height = (client.bus.subscribe(k, capacity=64) for k in (client.keys.features, client.keys.height))
        for i in range(cfg.trials):
            sample = cfg.samples[i % len(cfg.samples)]
            centre = client.robot("sample", id=sample)["tip_pos_m"][:2]
            room = (cfg.sample_half_mm - cfg.margin_mm - np.asarray(cfg.size_mm) / 2) / 1e3
            c = (float(centre[0] + rng.uniform(-room[0], room[0])), float(centre[1] + rng.uniform(-room[1], room[1])))
            target, (x0, y0, x1, y1) = rectangle_target(twin, c, cfg.size_mm, cfg.spacing_mm, cfg.speed_mm_s,
                                                        f"bench-area-s{cfg.seed}-{i:02d}", sample)
            placed = client.robot("place", x_m=c[0], y_m=c[1], height_mm=cfg.start_height_mm)
            client.wait_perception_locked(features, height, int(placed["time_ns"]), 30.0)
            rec = run_area(client, target, timeout_s=600.0)
            region = region_grid(target.polygon_px, twin.surface_z_m, twin.project_scene_px,
                                 (x0 - 0.004, y0 - 0.004, x1 + 0.004, y1 + 0.004))
            rows.append({"line_id": target.line_id, "sample": sample, "centre_xy_m": list(c),
                         **score_area(rec, mixer.tuning_for(sample).h_star_mm, region)})
            log.info("area trial %d/%d on %s: %s, %.2f cm²/min, coverage %.3f, height err %.2f mm, %d rows lost",
                     i + 1, cfg.trials, sample, rows[-1]["final_stage"], rows[-1]["cm2_per_min"],
                     rows[-1]["coverage"], rows[-1]["height_err_mm"]["median"], rows[-1]["contact_lost_rows"])
            if progress is not None:
                progress(_bench_summary(cfg, rows))
    return _bench_summary(cfg, rows)


def _bench_summary(cfg: AreaBenchConfig, rows: list[dict[str, Any]]) -> dict[str, Any]:
    def med(key: str) -> float:
        return float(np.median([r[key] for r in rows]))

    return {
        "config": {**cfg.__dict__, "size_mm": list(cfg.size_mm)},
        "rig": "drs_scan.twin_rig: robot_io on the MuJoCo twin (real time), oracle perception "
               "(0.5 px, 0.05 mm noise, 40 ms latency), servo with the shipped GMM-LLS model, real Zenoh",
        "done": sum(r["final_stage"] == Stage.DONE for r in rows), "trials": len(rows),
        "trials_planned": cfg.trials,
        "cm2_per_min": {"median": med("cm2_per_min"), "min": float(min(r["cm2_per_min"] for r in rows))},
        "coverage": {"median": med("coverage"), "min": float(min(r["coverage"] for r in rows))},
        "height_err_mm_median": float(np.median([r["height_err_mm"]["median"] for r in rows])),
        "contact_lost_rows": int(sum(r["contact_lost_rows"] for r in rows)),
        "robot_time_s_median": med("robot_time_s"),
        "rows": rows,
    }
