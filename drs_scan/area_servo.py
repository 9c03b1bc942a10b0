"""Servo mode of ``drs eval --area``: each region sent as an :class:`AreaTarget` to servo on a
launched twin system (the margin scene on in the sim spectrometer), the spectra it records and
the twin's truth collected for :func:`drs_scan.area_eval.score_trial`.

The twin's truth (surface point, contact height, contact flag) only scores the trial; the map
is built from the spectra's own registration, as ``drs map`` builds it.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from common.schemas import AreaTarget, ServoStatus, SimTruth, Spectrum, Stage
from services.spectro.recording import spectrum_to_json

from .area_eval import AreaEvalConfig, TrialSpectra
from .client import ClientError
from .evaluation import EvalConfig, System, h_star_of, servo_config
from .trials import TrialConfig, TrialRunner

log = logging.getLogger(__name__)

LOST_MM = 0.5
"""A row's contact counts as lost where the tip rises this far above the contact plane (mm) at
any of the row's truth samples (as :func:`drs_scan.area_trials.score_area` counts it)."""


class AreaSystem:
    """A launched twin system for area trials (context manager)."""

    def __init__(self, cfg: AreaEvalConfig, run_dir: str = "runs/eval-area") -> None:
        ecfg = EvalConfig(perception=cfg.perception, run_dir=run_dir, seed=cfg.seed)
        self.sys = System(ecfg, f"area-seed{cfg.seed}")
        self.sys.lcfg.extra_args["spectro"] = (f"--set sim.margin.enabled=true --set sim.seed={cfg.seed}"
                                               f" --set sim.margin.sample_id={cfg.sample_id}")
        self.cfg = cfg
        self.h_star_mm = h_star_of(servo_config(), cfg.sample_id)

    def __enter__(self) -> AreaSystem:
        self.sys.__enter__()
        c = self.sys.client
        self.centre_m = c.robot("sample", id=self.cfg.sample_id)["tip_pos_m"][:2]
        self.runner = TrialRunner(c, TrialConfig(trial_timeout_s=self.cfg.trial_timeout_s))
        return self

    def __exit__(self, *exc: object) -> None:
        self.runner.close()
        self.sys.__exit__(*exc)

    def trial(self, index: int, region_mm: np.ndarray) -> TrialSpectra:
        """Scan ``region_mm`` (sample frame) with servo; the spectra and their truth."""
        c = self.sys.client
        cx, cy = self.centre_m
        poly_px = [c.surface_pixel(cx + x / 1000.0, cy + y / 1000.0).tolist() for x, y in region_mm]
        mid = region_mm.mean(0)
        self.runner._wait_servo_idle()
        placed = c.robot("place", x_m=cx + mid[0] / 1000.0, y_m=cy + mid[1] / 1000.0,
                         height_mm=self.cfg.start_height_mm)
        self.runner._wait_perception(int(placed["time_ns"]))
        self.runner.drain()
        self.sys.take_spectra()
        line_id = f"area-s{self.cfg.seed}-t{index}"
        c.bus.publish(c.keys.target, AreaTarget(poly_px, self.cfg.spacing_mm, self.cfg.speed_mm_s, line_id,
                                                self.cfg.sample_id))
        statuses, truth, _, final = self.runner._follow(line_id)
        truth += self.runner._truth_until(final.stamp_ns)
        spectra = [s for s in self.sys.take_spectra() if s.line_id == line_id]
        mine = [s for s in statuses if s.line_id == line_id]
        if final.stage != Stage.DONE:
            log.warning("area %s ended %s: %s", line_id, final.stage, final.reason)
        if not spectra:
            raise ClientError(f"area {line_id}: no spectra recorded")
        return _trial_spectra(spectra, truth, mine, final, self.h_star_mm)


def _trial_spectra(spectra: list[Spectrum], truth: list[SimTruth], statuses: list[ServoStatus],
                   final: ServoStatus, h_star_mm: float) -> TrialSpectra:
    """Pair each spectrum with the truth and the raster row at its stamp."""
    t_ns = np.asarray([t.stamp_ns for t in truth])
    order = np.argsort(t_ns)
    t_ns = t_ns[order]
    truth = [truth[i] for i in order]
    s_ns = np.asarray([s.stamp_ns for s in statuses])
    rows = np.asarray([getattr(s, "row", -1) for s in statuses])
    xy, h, row = [], [], []
    for sp in spectra:
        i = int(np.clip(np.searchsorted(t_ns, sp.stamp_ns), 0, len(t_ns) - 1))
        tr = truth[i]
        p = tr.surface_xy_m[:2] if len(tr.surface_xy_m) >= 2 else [np.nan, np.nan]
        xy.append([p[0] * 1000.0, p[1] * 1000.0])
        h.append(tr.contact_height_mm)
        j = int(np.searchsorted(s_ns, sp.stamp_ns, side="right")) - 1
        row.append(int(rows[j]) if j >= 0 else -1)
    # contact lost on a row: the tip more than LOST_MM above the contact plane at any of the row's
    # truth samples (not the contact flag: it flickers at h* = 0)
    truth_rows = rows[np.clip(np.searchsorted(s_ns, t_ns, side="right") - 1, 0, len(rows) - 1)]
    above = np.asarray([t.contact_height_mm for t in truth]) > LOST_MM
    lost = sum(1 for k in np.unique(truth_rows[truth_rows >= 0]) if above[truth_rows == k].any())
    robot_s = (final.stamp_ns - statuses[0].stamp_ns) / 1e9 if statuses else 0.0
    extra: dict[str, Any] = {"final_stage": final.stage, "final_reason": final.reason, "contact_lost_rows": lost,
                             "h_star_mm": h_star_mm}
    return TrialSpectra([spectrum_to_json(s) for s in spectra], np.asarray(xy, float), np.asarray(h, float),
                        np.asarray(row), robot_s, extra)
