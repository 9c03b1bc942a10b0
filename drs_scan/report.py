"""The scan report: figures in the spirit of the seed paper and a metrics table, from a
session recording.

- ``uv_trajectory.png`` (seed Fig. 6): both features' image-plane paths over the first scene frame;
- ``approach_3d.png`` (Fig. 5): the tip's 3-D approach path relative to the line start;
- ``features_time.png`` (Fig. 7): u, v of tip and light over time, stages shaded;
- ``spectra.png`` (Fig. 8): mean fingerprint ± std and the intensity histogram of scan spectra;
- ``report.md``: the metrics table (from truth when the session is on the twin) and the figures.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import patheffects  # noqa: E402

from .metrics import TrialResult, score_trial, summarise  # noqa: E402
from .session import LineRecord, Session, decode_jpeg_rgb, lines_of, load_session  # noqa: E402

log = logging.getLogger(__name__)
STAGE_COLOURS = {"approach": "#fde0c5", "scan": "#d5f0d5", "retract": "#e0e0f5"}


def _shade_stages(ax: Any, rec: LineRecord) -> None:
    t0 = rec.status_t_s[0]
    for i, stage in enumerate(rec.status_stage[:-1]):
        colour = STAGE_COLOURS.get(stage)
        if colour:
            ax.axvspan(rec.status_t_s[i] - t0, rec.status_t_s[i + 1] - t0, color=colour, lw=0)


def plot_uv(session: Session, rec: LineRecord, path: Path) -> None:
    """Image-plane trajectories of tip and light over the first scene frame."""
    fig, ax = plt.subplots(figsize=(8, 6))
    if session.first_scene_jpeg is not None:
        ax.imshow(decode_jpeg_rgb(session.first_scene_jpeg))
    # drawn over the paths (which follow it closely), white with a dark edge to show on any tissue
    ax.plot(*np.stack([rec.start_px, rec.end_px]).T, "w--", lw=1.5, label="target line", zorder=5,
            path_effects=[patheffects.withStroke(linewidth=3, foreground="black")])
    if len(rec.features_tip_px):
        ax.plot(*rec.features_tip_px.T, "-", color="tab:cyan", lw=1, label="tip (perception)")
        ax.plot(*rec.features_light_px.T, "-", color="tab:orange", lw=1, label="light centre (perception)")
    if rec.truth is not None:
        ax.plot(*rec.truth.tip_px.T, ":", color="tab:blue", lw=1, label="tip (truth)")
        ax.plot(*rec.truth.light_px.T, ":", color="tab:red", lw=1, label="light centre (truth)")
    ax.plot(*rec.start_px, "go", ms=6, label="line start")
    ax.set_xlim(0, 640)
    ax.set_ylim(480, 0)
    ax.set_title(f"Image-plane trajectory, line {rec.line_id} ({rec.sample_id})")
    ax.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_approach_3d(rec: LineRecord, path: Path) -> None:
    """3-D tip trajectory of the approach, the scan's start position at the origin (mm)."""
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    tr = rec.truth
    if tr is not None and "scan" in tr.stage:
        stages = np.asarray(tr.stage)
        i0 = int(np.argmax(stages == "scan"))
        rel = (tr.tip_pos_m[: i0 + 1] - tr.tip_pos_m[i0]) * 1000
        ax.plot(*rel.T, color="tab:blue")
        ax.scatter(*rel[0], color="tab:red", label="start")
        ax.scatter(0, 0, 0, color="tab:green", label="target")
        ax.legend()
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_title("Approach trajectory (truth)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_features_time(rec: LineRecord, path: Path) -> None:
    """u and v of tip and light centre over time with stages shaded."""
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    t = rec.features_t_s - rec.status_t_s[0] if len(rec.features_t_s) else np.zeros(0)
    for ax, i, name in ((axes[0], 0, "u"), (axes[1], 1, "v")):
        _shade_stages(ax, rec)
        if len(t):
            ax.plot(t, rec.features_tip_px[:, i], label=f"{name}_t (tip)")
            ax.plot(t, rec.features_light_px[:, i], label=f"{name}_l (light)")
        ax.set_ylabel(f"{name} (px)")
        ax.legend(fontsize=7)
    axes[1].set_xlabel("robot time (s)")
    axes[0].set_title("Feature coordinates (approach orange, scan green, retract blue)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_spectra(rec: LineRecord, path: Path) -> int:
    """Mean fingerprint ± std and intensity histogram of the line's scan spectra; returns count."""
    scan = [sp for sp in rec.spectra if sp.get("stage") == "scan"]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    if scan:
        wl = np.asarray(scan[0]["wavelength_nm"], float)
        mu = np.array([sp["mu_drs"] for sp in scan], float)
        fp = mu / np.linalg.norm(mu, axis=1, keepdims=True)
        m, s = fp.mean(0), fp.std(0)
        a1.plot(wl, m, color="tab:red")
        a1.fill_between(wl, m - s, m + s, color="tab:red", alpha=0.3)
        inten = np.array([sp["intensity"] for sp in scan], float)
        a2.hist(inten, bins=20, color="tab:red", alpha=0.7)
        for q in (25, 50, 75):
            a2.axvline(np.percentile(inten, q), color="k", ls="--", lw=0.8)
    a1.set_xlabel("wavelength (nm)")
    a1.set_ylabel("fingerprint μ_f")
    a1.set_title(f"Mean fingerprint ± std ({len(scan)} scan spectra)")
    a2.set_xlabel("intensity μ_i")
    a2.set_title("Intensity (25th/50th/75th percentiles dashed)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return len(scan)


def _fmt(v: float, digits: int = 2) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def metrics_table(rec: LineRecord, result: TrialResult | None) -> list[str]:
    """Markdown rows of one line's metrics."""
    if result is None:
        return ["No simulation truth in this recording: image-plane metrics need the twin."]
    rows = [
        ("outcome", f"{rec.final_stage} {('(' + rec.reason + ')') if rec.reason else ''}"),
        ("in-contact success", "yes" if result.success else f"no: {result.reason}"),
        ("approach time (s)", _fmt(result.approach_time_s)),
        ("approach end point (px, max of tip/light)", _fmt(result.approach_end_px)),
        ("contact height error at scan start (mm)", _fmt(result.approach_height_err_mm)),
        ("tracking error tip mean / p90 (px)", f"{_fmt(_mean(result.track_err_tip_px))} / "
                                               f"{_fmt(_p90(result.track_err_tip_px))}"),
        ("tracking error light mean / p90 (px)", f"{_fmt(_mean(result.track_err_light_px))} / "
                                                 f"{_fmt(_p90(result.track_err_light_px))}"),
        ("scan speed mean / std (mm/s)", f"{_fmt(_mean(result.speed_mm_s))} / {_fmt(_std(result.speed_mm_s))}"),
        ("line covered", f"{result.coverage:.0%}"),
    ]
    return ["| metric | value |", "|---|---|"] + [f"| {k} | {v} |" for k, v in rows]


def recording_completeness(session: Session) -> str:
    """One line on what the recording lacks: messages that never reached the recorder (gaps in
    the publishers' sequence numbers, by key), malformed payloads, a file cut short."""
    meta = session.metadata.get("recorder")
    if meta is None:
        return ("The recorder did not close this file (killed, or still recording): "
                "it has no count of the messages that never reached it.")
    missed = json.loads(meta.get("missed", "{}"))
    malformed = json.loads(meta.get("malformed", "{}"))

    def by_key(counts: dict[str, int]) -> str:
        return ", ".join(f"`{k}` {n}" for k, n in sorted(counts.items())) if counts else "none"

    text = (f"Recorded {meta.get('messages', '?')} messages; never reached the recorder: "
            f"{by_key(missed)}; malformed: {by_key(malformed)}.")
    return text if session.complete else text + " The file is cut short after its last whole message."


def _mean(a: np.ndarray) -> float:
    return float(a.mean()) if a.size else float("nan")


def _std(a: np.ndarray) -> float:
    return float(a.std()) if a.size else float("nan")


def _p90(a: np.ndarray) -> float:
    return float(np.percentile(a, 90)) if a.size else float("nan")


def write_report(recording: str | Path, out_dir: str | Path, h_star_mm: dict[str, float] | None = None,
                 title: str = "drs-scan report") -> Path:
    """Write ``report.md`` and its figures for every line of a recording; returns the report path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    session = load_session(recording)
    lines = lines_of(session)
    md = [f"# {title}", "", f"Recording: `{recording}`. {recording_completeness(session)}", ""]
    results = []
    for rec in lines:
        stem = rec.line_id or "line"
        plot_uv(session, rec, out / f"{stem}_uv_trajectory.png")
        plot_approach_3d(rec, out / f"{stem}_approach_3d.png")
        plot_features_time(rec, out / f"{stem}_features_time.png")
        n_spectra = plot_spectra(rec, out / f"{stem}_spectra.png")
        h_star = (h_star_mm or {}).get(rec.sample_id, 0.0)
        result = (score_trial(rec.truth, rec.start_px, rec.end_px, h_star, final_stage=rec.final_stage)
                  if rec.truth is not None and np.all(np.isfinite(rec.start_px)) else None)
        if result is not None:
            results.append(result)
        md += [f"## Line `{rec.line_id}` on `{rec.sample_id or 'unknown sample'}`", "",
               f"From ({rec.start_px[0]:.0f}, {rec.start_px[1]:.0f}) to ({rec.end_px[0]:.0f}, "
               f"{rec.end_px[1]:.0f}) px; settle height h* = {h_star:.1f} mm; {n_spectra} scan spectra.", ""]
        md += metrics_table(rec, result) + [""]
        md += [f"![Image-plane trajectory: target line, tip and light centre paths over the first scene frame]"
               f"({stem}_uv_trajectory.png)", "",
               f"![3-D approach trajectory of the tip relative to the line start]({stem}_approach_3d.png)", "",
               f"![Feature coordinates over time, stages shaded]({stem}_features_time.png)", "",
               f"![Scan spectra: mean fingerprint ± std and intensity histogram]({stem}_spectra.png)", ""]
    if not lines:
        md.append("No target line was run in this recording.")
    (out / "metrics.json").write_text(json.dumps(summarise(results), indent=2, default=float) + "\n")
    path = out / "report.md"
    path.write_text("\n".join(md) + "\n")
    log.info("report written to %s", path)
    return path
