"""Area targets: parsing checks and the boustrophedon raster planner (pure geometry, no bus).

An :class:`~common.schemas.AreaTarget` outlines a region in scene pixels. servo maps it onto the
contact plane (a horizontal plane at the tissue's height, ``z = surface_z_m``) through the scene
camera model (:class:`~services.servo.camera.PinholeCamera`), lays raster rows across it
``spacing_mm`` apart *on that plane*, and joins the rows into *passes*: polylines scanned in
contact without lifting, each row joined to the next by the short segment between their ends
(the straight chord when it stays inside the region, else the walk along the region's boundary).
A row that splits into pieces (a non-convex region) ends a pass where no in-contact join to the
next row exists; servo then lifts and approaches the next pass. The plan goes back to pixels
(the image targets of IBVS) through the same camera.

Frames: world = robot base frame (m); the planner's row frame has ``a`` along the rows and ``b``
across them (m, in the contact plane). Refusals raise :class:`AreaRejected` with a
:class:`~common.schemas.Refusal`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from common.errors import ValidationError
from common.schemas import AreaPlan, AreaTarget, Refusal, RowDirection

from .camera import PinholeCamera
from .config import IMAGE_HEIGHT_PX, IMAGE_WIDTH_PX, AreaConfig, TargetLimits

EPS_M = 1e-7  # geometric tolerance on the contact plane (m)


class AreaRejected(ValidationError):
    """An area target servo refuses; ``refusal`` says which rule it broke."""

    def __init__(self, refusal: Refusal, message: str) -> None:
        super().__init__(message)
        self.refusal = refusal


@dataclass
class Pass:
    """One in-contact polyline of the plan: ``points_xy_m`` (N, 2) on the contact plane and the
    raster row of each of its N-1 segments (-1 for a joining segment)."""

    points_xy_m: np.ndarray
    segment_rows: list[int] = field(default_factory=list)


@dataclass
class Raster:
    """The plan on the contact plane (see :class:`~common.schemas.AreaPlan`)."""

    polygon_xy_m: np.ndarray
    surface_z_m: float
    spacing_mm: float
    rows: int
    area_mm2: float
    passes: list[Pass]

    @property
    def path_mm(self) -> float:
        """Total in-contact path length (rows and joins), mm."""
        return float(sum(np.linalg.norm(np.diff(p.points_xy_m, axis=0), axis=1).sum() for p in self.passes) * 1e3)

    @property
    def row_length_mm(self) -> float:
        """Total length of the raster rows, mm."""
        return float(sum(seg_len for p in self.passes for seg_len, r in zip(_seg_lengths(p), p.segment_rows,
                                                                              strict=True) if r >= 0) * 1e3)


def _seg_lengths(p: Pass) -> np.ndarray:
    return np.linalg.norm(np.diff(p.points_xy_m, axis=0), axis=1)


# ---------------------------------------------------------------------------- checks


def check_area(t: AreaTarget, limits: TargetLimits, area: AreaConfig) -> np.ndarray:
    """Content checks that need no camera: vertex count and values, image bounds, self-crossing,
    spacing, speed and ids. Returns the polygon as an (N, 2) array of pixels."""
    if len(t.polygon_px) > area.max_vertices:
        raise AreaRejected(Refusal.BAD_POLYGON, f"{len(t.polygon_px)} vertices (limit {area.max_vertices})")
    poly = _polygon(t.polygon_px)
    outside = [p for p in poly.tolist() if not (0 <= p[0] < IMAGE_WIDTH_PX and 0 <= p[1] < IMAGE_HEIGHT_PX)]
    if outside:
        bad = outside[0]
        raise AreaRejected(Refusal.OUTSIDE_IMAGE,
                           f"vertex {bad} is outside the {IMAGE_WIDTH_PX}x{IMAGE_HEIGHT_PX} image")
    crossing = first_crossing(poly)
    if crossing is not None:
        raise AreaRejected(Refusal.SELF_CROSSING, f"the polygon crosses itself (edges {crossing[0]} and {crossing[1]})")
    if not (math.isfinite(t.spacing_mm) and area.min_spacing_mm <= t.spacing_mm <= area.max_spacing_mm):
        raise AreaRejected(Refusal.BAD_SPACING, f"spacing_mm {t.spacing_mm} outside "
                                                f"[{area.min_spacing_mm}, {area.max_spacing_mm}]")
    if not (math.isfinite(t.speed_mm_s) and limits.min_speed_mm_s <= t.speed_mm_s <= limits.max_speed_mm_s):
        raise AreaRejected(Refusal.BAD_SPEED, f"speed_mm_s {t.speed_mm_s} outside "
                                              f"[{limits.min_speed_mm_s}, {limits.max_speed_mm_s}]")
    if t.row_direction not in {d.value for d in RowDirection}:
        raise AreaRejected(Refusal.BAD_POLYGON, f"row_direction {t.row_direction!r} is not one of "
                                                f"{[d.value for d in RowDirection]}")
    for name, value in (("line_id", t.line_id), ("sample_id", t.sample_id)):
        if len(value) > limits.max_id_len or not value.isprintable():
            raise AreaRejected(Refusal.BAD_ID, f"{name} longer than {limits.max_id_len} characters or not printable")
    return poly


def _polygon(vertices: list[list[float]]) -> np.ndarray:
    if len(vertices) < 3:
        raise AreaRejected(Refusal.BAD_POLYGON, f"a region needs at least 3 vertices, got {len(vertices)}")
    if any(len(p) != 2 for p in vertices):
        raise AreaRejected(Refusal.BAD_POLYGON, "every vertex must be [u, v]")
    poly = np.asarray(vertices, float)
    if not np.all(np.isfinite(poly)):
        raise AreaRejected(Refusal.BAD_POLYGON, "a vertex is not finite")
    edges = np.linalg.norm(np.roll(poly, -1, axis=0) - poly, axis=1)
    if np.any(edges < 1e-6):
        raise AreaRejected(Refusal.BAD_POLYGON, "the polygon repeats a vertex")
    return poly


def _cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))


def segments_intersect(p1: np.ndarray, p2: np.ndarray, q1: np.ndarray, q2: np.ndarray) -> bool:
    """True when the closed segments p1-p2 and q1-q2 share a point."""
    d1, d2 = _cross(q1, q2, p1), _cross(q1, q2, p2)
    d3, d4 = _cross(p1, p2, q1), _cross(p1, p2, q2)
    if ((d1 > 0) != (d2 > 0)) and ((d3 > 0) != (d4 > 0)) and d1 != 0 and d2 != 0 and d3 != 0 and d4 != 0:
        return True

    def on(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: float) -> bool:
        return d == 0 and min(a[0], b[0]) <= c[0] <= max(a[0], b[0]) and min(a[1], b[1]) <= c[1] <= max(a[1], b[1])

    return on(q1, q2, p1, d1) or on(q1, q2, p2, d2) or on(p1, p2, q1, d3) or on(p1, p2, q2, d4)


def first_crossing(poly: np.ndarray) -> tuple[int, int] | None:
    """The first pair of edges (i, j) of a closed polygon that touch other than at the vertex two
    neighbouring edges share (or that fold back onto each other); None for a simple polygon.
    Edge i runs from vertex i to i+1."""
    n = len(poly)
    for i in range(n):
        for j in range(i + 1, n):
            if j == i + 1 or (i == 0 and j == n - 1):  # neighbours: only a fold back is a crossing
                v = poly[j] if j == i + 1 else poly[0]
                a = poly[i] if j == i + 1 else poly[1]
                b = poly[(j + 1) % n] if j == i + 1 else poly[n - 1]
                if abs(_cross(v, a, b)) < 1e-9 and float(np.dot(a - v, b - v)) > 0:
                    return i, j
                continue
            if segments_intersect(poly[i], poly[(i + 1) % n], poly[j], poly[(j + 1) % n]):
                return i, j
    return None


def polygon_area(poly: np.ndarray) -> float:
    """Unsigned shoelace area of a closed polygon (units of its coordinates squared)."""
    x, y = poly[:, 0], poly[:, 1]
    return float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2)


def point_in_polygon(p: np.ndarray, poly: np.ndarray, tol: float = EPS_M) -> bool:
    """True when ``p`` is inside the closed polygon or within ``tol`` of its boundary."""
    n = len(poly)
    inside = False
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ab = b - a
        t = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-30), 0.0, 1.0))
        if float(np.linalg.norm(p - (a + t * ab))) <= tol:
            return True
        if (a[1] > p[1]) != (b[1] > p[1]):
            x = a[0] + (p[1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1])
            if p[0] < x:
                inside = not inside
    return inside


# ---------------------------------------------------------------------------- pixels <-> plane


def pixels_to_plane(cam: PinholeCamera, px: np.ndarray, z_m: float) -> np.ndarray:
    """World (x, y) (N, 2) where the sight lines of pixels ``px`` (N, 2) meet the plane
    ``z = z_m``; AreaRejected(OFF_SURFACE) when a sight line does not meet it in front."""
    px = np.atleast_2d(np.asarray(px, float))
    rays = np.linalg.solve(cam.K, np.column_stack([px, np.ones(len(px))]).T).T @ cam.R  # world directions
    c = cam.position_m
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (z_m - c[2]) / rays[:, 2]
    if not np.all(np.isfinite(s) & (s > 0)):
        raise AreaRejected(Refusal.OFF_SURFACE, "a vertex's sight line does not meet the contact plane")
    return (c[None, :] + s[:, None] * rays)[:, :2]


def plane_to_pixels(cam: PinholeCamera, xy_m: np.ndarray, z_m: float) -> np.ndarray:
    """Pixels (N, 2) of points (N, 2) on the plane ``z = z_m``."""
    xy = np.atleast_2d(np.asarray(xy_m, float))
    return np.atleast_2d(cam.project(np.column_stack([xy, np.full(len(xy), z_m)])))


# ---------------------------------------------------------------------------- planner


def row_axis(poly_xy: np.ndarray, direction: str, cam: PinholeCamera) -> np.ndarray:
    """Unit direction of the rows on the plane: along the camera's sight line to the region's
    centroid (``view``) or along the region's longest extent (``long``: the rows parallel to the
    convex-hull edge across which the region is narrowest)."""
    if direction == RowDirection.VIEW:
        d = poly_xy.mean(axis=0) - cam.position_m[:2]
        if float(np.linalg.norm(d)) > 1e-6:
            return d / np.linalg.norm(d)
    best, best_w = np.array([1.0, 0.0]), math.inf
    for i in range(len(poly_xy)):
        e = poly_xy[(i + 1) % len(poly_xy)] - poly_xy[i]
        u = e / np.linalg.norm(e)
        nrm = np.array([-u[1], u[0]])
        w = float(np.ptp(poly_xy @ nrm))
        if w < best_w - 1e-12:
            best, best_w = u, w
    return best


@dataclass
class _Piece:
    row: int
    a0: float
    a1: float
    edges: tuple[int, int]  # the polygon edges the piece's ends lie on


def _row_pieces(poly_ab: np.ndarray, b: float, row: int, min_piece_m: float) -> list[_Piece]:
    n = len(poly_ab)
    hits: list[tuple[float, int]] = []
    for i in range(n):
        p, q = poly_ab[i], poly_ab[(i + 1) % n]
        if (p[1] > b) != (q[1] > b):  # half-open: a vertex on the row counts once
            hits.append((float(p[0] + (b - p[1]) * (q[0] - p[0]) / (q[1] - p[1])), i))
    hits.sort()
    return [_Piece(row, hits[k][0], hits[k + 1][0], (hits[k][1], hits[k + 1][1]))
            for k in range(0, len(hits) - 1, 2) if hits[k + 1][0] - hits[k][0] >= min_piece_m]


def _boundary_walk(poly: np.ndarray, p: np.ndarray, ei: int, q: np.ndarray, ej: int) -> np.ndarray:
    """The shorter way along the polygon's boundary from ``p`` (on edge ei) to ``q`` (on edge ej)."""
    n = len(poly)
    fwd = [p] + [poly[(k % n)] for k in range(ei + 1, ei + 1 + (ej - ei) % n)] + [q]
    back = [p] + [poly[k % n] for k in range(ei, ei - (ei - ej) % n, -1)] + [q]

    def length(pts: list[np.ndarray]) -> float:
        return float(sum(np.linalg.norm(b - a) for a, b in zip(pts, pts[1:], strict=False)))

    return np.asarray(fwd if length(fwd) <= length(back) else back)


def _join(poly_ab: np.ndarray, p: np.ndarray, ep: int, q: np.ndarray, eq: int, max_m: float) -> np.ndarray | None:
    """In-contact path from ``p`` to ``q`` inside the region: the chord if it stays inside, else
    the boundary walk; None when the shortest is longer than ``max_m``."""
    chord = np.array([p, q])
    if all(point_in_polygon(p + f * (q - p), poly_ab, 1e-6) for f in np.linspace(0.05, 0.95, 10)):
        path = chord
    else:
        path = _boundary_walk(poly_ab, p, ep, q, eq)
    length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
    return path if length <= max_m + EPS_M else None


def plan_raster(poly_px: np.ndarray, cam: PinholeCamera, surface_z_m: float, spacing_mm: float,
                direction: str, area: AreaConfig) -> Raster:
    """The boustrophedon plan of a checked polygon (pixels) on the plane ``z = surface_z_m``.

    Rows are spread evenly across the region's extent (``n = ceil(extent / s)`` rows, ``extent /
    n`` apart, the outer ones half that inside, ``s = spacing_mm - 2 area.tracking_margin_mm``,
    at least half the spacing); pieces shorter than
    ``area.min_piece_mm`` are dropped. Raises AreaRejected for a region off the plane, outside
    the workspace, too large or too small."""
    poly = pixels_to_plane(cam, poly_px, surface_z_m)
    lo, hi = np.asarray(area.workspace_min_xy_m), np.asarray(area.workspace_max_xy_m)
    if np.any(poly < lo) or np.any(poly > hi):
        raise AreaRejected(Refusal.TOO_LARGE, f"the region reaches outside servo's workspace "
                                              f"(x, y within {lo.tolist()} .. {hi.tolist()} m)")
    area_mm2 = polygon_area(poly) * 1e6
    if area_mm2 > area.max_area_mm2:
        raise AreaRejected(Refusal.TOO_LARGE, f"the region is {area_mm2:.0f} mm² (limit {area.max_area_mm2:.0f} mm²)")
    u = row_axis(poly, direction, cam)
    frame = np.array([u, [-u[1], u[0]]])  # rows: a along u, b across
    ab = poly @ frame.T
    extent = float(np.ptp(ab[:, 1]))
    if max(extent, float(np.ptp(ab[:, 0]))) * 1e3 > area.max_extent_mm:
        raise AreaRejected(Refusal.TOO_LARGE, f"the region is {max(extent, float(np.ptp(ab[:, 0]))) * 1e3:.0f} mm "
                                              f"across (limit {area.max_extent_mm:.0f} mm)")
    spacing = max(spacing_mm - 2 * area.tracking_margin_mm, 0.5 * spacing_mm) / 1e3
    n = max(1, math.ceil(extent / spacing - 1e-9))
    if n > area.max_rows:
        raise AreaRejected(Refusal.TOO_LARGE, f"{n} rows at {spacing_mm} mm (limit {area.max_rows})")
    step = extent / n
    b_rows = float(ab[:, 1].min()) + (np.arange(n) + 0.5) * step
    pieces = [p for k, b in enumerate(b_rows) for p in _row_pieces(ab, float(b), k, area.min_piece_mm / 1e3)]
    if not any(p.a1 - p.a0 >= area.min_row_mm / 1e3 for p in pieces):
        raise AreaRejected(Refusal.TOO_SMALL, f"no raster row of {area.min_row_mm} mm fits in the region "
                                              f"({area_mm2:.1f} mm², {extent * 1e3:.1f} mm across the rows)")
    passes = _link(pieces, ab, b_rows, area.max_join_mm / 1e3)
    rows_used = sorted({p.row for p in pieces})
    renumber = {r: i for i, r in enumerate(rows_used)}
    out = [Pass(pts @ frame, [renumber[r] if r >= 0 else -1 for r in rows]) for pts, rows in passes]
    return Raster(poly, surface_z_m, step * 1e3, len(rows_used), area_mm2, out)


def _link(pieces: list[_Piece], poly_ab: np.ndarray, b_rows: np.ndarray,
          max_join_m: float) -> list[tuple[np.ndarray, list[int]]]:
    """Greedy boustrophedon: from the end of a row piece, go on to the piece of the same or the
    next row with the shortest in-contact join (entering it at that end); a pass ends where
    none joins in contact, and the next starts at the first row left."""
    left = sorted(pieces, key=lambda p: (p.row, p.a0))
    passes: list[tuple[np.ndarray, list[int]]] = []
    pos: np.ndarray | None = None
    while left:
        first_row = left[0].row
        cands = [p for p in left if p.row == first_row]
        piece = min(cands, key=lambda p: 0.0 if pos is None else
                    min(np.linalg.norm(_end(p, b_rows, 0) - pos), np.linalg.norm(_end(p, b_rows, 1) - pos)))
        start = 0 if pos is None or np.linalg.norm(_end(piece, b_rows, 0) - pos) <= \
            np.linalg.norm(_end(piece, b_rows, 1) - pos) else 1
        pts, rows = [_end(piece, b_rows, start)], []
        while True:
            left.remove(piece)
            end = 1 - start
            pts.append(_end(piece, b_rows, end))
            rows.append(piece.row)
            best: tuple[float, _Piece, int, np.ndarray] | None = None
            for nxt in (p for p in left if p.row in (piece.row, piece.row + 1)):
                for side in (0, 1):
                    path = _join(poly_ab, pts[-1], piece.edges[end], _end(nxt, b_rows, side), nxt.edges[side],
                                 max_join_m)
                    if path is not None:
                        length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
                        if best is None or length < best[0]:
                            best = (length, nxt, side, path)
            if best is None:
                break
            _, piece, start, path = best
            for q in path[1:]:
                pts.append(q)
                rows.append(-1)
        arr, seg_rows = _drop_short(np.asarray(pts), rows)
        passes.append((arr, seg_rows))
        pos = arr[-1]
    return passes


def _end(p: _Piece, b_rows: np.ndarray, side: int) -> np.ndarray:
    return np.array([p.a0 if side == 0 else p.a1, float(b_rows[p.row])])


def _drop_short(pts: np.ndarray, rows: list[int], min_m: float = 1e-6) -> tuple[np.ndarray, list[int]]:
    """Drop joining segments of (nearly) no length (rows are kept)."""
    keep_pts, keep_rows = [pts[0]], []
    for q, r in zip(pts[1:], rows, strict=True):
        if r < 0 and float(np.linalg.norm(q - keep_pts[-1])) < min_m:
            continue
        keep_pts.append(q)
        keep_rows.append(r)
    return np.asarray(keep_pts), keep_rows


def to_plan(t: AreaTarget, r: Raster, cam: PinholeCamera, *, stamp_ns: int, seq: int) -> AreaPlan:
    """The wire form of a raster plan (pixels through ``cam``)."""
    passes_px = [plane_to_pixels(cam, p.points_xy_m, r.surface_z_m).ravel().tolist() for p in r.passes]
    return AreaPlan(
        stamp_ns=stamp_ns, seq=seq, line_id=t.line_id, sample_id=t.sample_id,
        polygon_px=[[float(u), float(v)] for u, v in t.polygon_px],
        polygon_xy_m=r.polygon_xy_m.tolist(), surface_z_m=float(r.surface_z_m), spacing_mm=float(r.spacing_mm),
        speed_mm_s=float(t.speed_mm_s), rows=int(r.rows), area_mm2=float(r.area_mm2), path_mm=r.path_mm,
        passes_px=[[float(x) for x in p] for p in passes_px],
        passes_xy_m=[[float(x) for x in p.points_xy_m.ravel()] for p in r.passes],
        segment_rows=[list(p.segment_rows) for p in r.passes], row_direction=t.row_direction,
    )
