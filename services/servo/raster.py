"""Execution state of an area scan: which pass and segment of the plan servo is on, and how
much of the raster is done. Pure bookkeeping; :class:`~services.servo.controller.ServoController`
drives it (it scans each segment as it scans a line, sliding on to the next segment in contact
and lifting between passes)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.schemas import AreaPlan, AreaTarget, ServoStatus

from .area import Raster, check_area, plan_raster, to_plan
from .camera import PinholeCamera
from .config import ServoConfig


@dataclass
class AreaRun:
    """An accepted area target, its plan (on the plane and on the wire) and its progress."""

    target: AreaTarget
    raster: Raster
    plan: AreaPlan
    pass_index: int = 0
    segment: int = 0
    rows_done_mm: float = 0.0

    @classmethod
    def start(cls, t: AreaTarget, cfg: ServoConfig, camera: PinholeCamera, surface_z_m: float, *,
             stamp_ns: int, seq: int) -> AreaRun:
        """Check and plan ``t`` on the plane ``z = surface_z_m`` (AreaRejected if it cannot be)."""
        poly = check_area(t, cfg.targets, cfg.area)
        raster = plan_raster(poly, camera, surface_z_m, t.spacing_mm, t.row_direction, cfg.area)
        return cls(t, raster, to_plan(t, raster, camera, stamp_ns=stamp_ns, seq=seq))

    def fill_status(self, st: ServoStatus, scanning: bool, segment_fraction: float) -> None:
        """Write the area's progress into a status (``scanning``: in stage scan)."""
        st.row = self.current_row() if scanning else -1
        st.rows, st.passes, st.pass_index = self.raster.rows, self.passes, self.pass_index
        st.area_done = self.area_done(segment_fraction if scanning else 0.0)
        st.plan_seq = self.plan.seq

    def __post_init__(self) -> None:
        self._px = [np.asarray(p, float).reshape(-1, 2) for p in self.plan.passes_px]
        self._mm = [np.linalg.norm(np.diff(p.points_xy_m, axis=0), axis=1) * 1e3 for p in self.raster.passes]
        self._rows_mm = max(self.raster.row_length_mm, 1e-9)

    @property
    def passes(self) -> int:
        """Number of passes in the plan."""
        return len(self._px)

    def segment_px(self) -> tuple[np.ndarray, np.ndarray]:
        """Start and end pixel of the current segment."""
        pts = self._px[self.pass_index]
        return pts[self.segment], pts[self.segment + 1]

    def segment_world_dir(self) -> np.ndarray | None:
        """Unit direction (world x, y, 0) of the current segment on the contact plane (None for a
        segment of no length)."""
        pts = self.raster.passes[self.pass_index].points_xy_m
        d = pts[self.segment + 1] - pts[self.segment]
        n = float(np.linalg.norm(d))
        return np.array([d[0] / n, d[1] / n, 0.0]) if n > 1e-9 else None

    def row(self) -> int:
        """Raster row of the current segment (-1: a joining segment)."""
        return int(self.plan.segment_rows[self.pass_index][self.segment])

    def last_in_pass(self) -> bool:
        """True on the last segment of the current pass."""
        return self.segment >= len(self.plan.segment_rows[self.pass_index]) - 1

    def has_next_pass(self) -> bool:
        """True when another pass follows the current one."""
        return self.pass_index + 1 < self.passes

    def _count_segment(self) -> None:
        if self.row() >= 0:
            self.rows_done_mm += float(self._mm[self.pass_index][self.segment])

    def next_segment(self) -> None:
        """The current segment is scanned: go on to the next one of the pass."""
        self._count_segment()
        self.segment += 1

    def next_pass(self) -> None:
        """The current pass is scanned: go on to the first segment of the next one."""
        self._count_segment()
        self.pass_index += 1
        self.segment = 0

    def finish(self) -> None:
        """The last pass is scanned."""
        self._count_segment()
        self.segment = len(self.plan.segment_rows[self.pass_index])  # past the end: row() is not called again

    def area_done(self, segment_fraction: float) -> float:
        """Fraction of the plan's row length scanned, with ``segment_fraction`` of the current
        segment (0..1)."""
        current = 0.0
        if self.segment < len(self.plan.segment_rows[self.pass_index]) and self.row() >= 0:
            current = float(self._mm[self.pass_index][self.segment]) * float(np.clip(segment_fraction, 0.0, 1.0))
        return float(min(1.0, (self.rows_done_mm + current) / self._rows_mm))

    def current_row(self) -> int:
        """Raster row being scanned, -1 if none (joining segment or finished)."""
        if self.segment >= len(self.plan.segment_rows[self.pass_index]):
            return -1
        return self.row()
