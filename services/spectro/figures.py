"""Figures of the forward model for ``docs/spectro.md`` (``drs spectro figures --out docs/img``).

- ``spectro_samples.png``: each sample's spectrum in contact (one noisy exposure and the model),
  and the raw counts of the detector chain (dark, white, a sample);
- ``spectro_height.png``: spectra of a sample at several probe heights; intensity and
  haemoglobin contrast against height for every sample;
- ``spectro_pressure.png``: steady spectra at several forces; intensity over robot time for a
  press-and-release force step (the lag and the slower release);
- ``spectro_spatial.png``: spread of fingerprints over the surface of each sample;
- ``spectro_compare_fingerprint.png`` / ``spectro_compare_intensity.png``: ``drs compare`` on
  scripted hand-held and robotic sessions recorded through the service (forward model only:
  the probe motion is scripted, not the closed loop).
"""

from __future__ import annotations

import logging
import shutil
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from common.schemas import SimTruth  # noqa: E402

from . import analysis  # noqa: E402
from .optics import SAMPLE_IDS  # noqa: E402
from .scenarios import CalibratedSim, calibrated_sim, hand_scan, robot_line, scripted_session  # noqa: E402

log = logging.getLogger(__name__)
COLOURS = {"liver_phantom": "tab:brown", "stomach_phantom": "tab:pink", "rump_steak": "tab:red",
           "lamb_liver": "tab:purple", "": "tab:gray"}
HB_BANDS_NM = (542.0, 576.0)


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _mark_bands(ax: plt.Axes) -> None:
    for nm in HB_BANDS_NM:
        ax.axvline(nm, color="k", lw=0.6, ls=":")


def fig_samples(cs: CalibratedSim, ideal: CalibratedSim, path: Path) -> Path:
    """Each sample in contact: processed spectrum (noisy) and model (noise-free); raw counts."""
    fig, (ax, ax_raw) = plt.subplots(1, 2, figsize=(12, 4.3))
    for sid in (*SAMPLE_IDS, ""):
        p = cs.spectrum(sid, 0.0)
        q = ideal.spectrum(sid, 0.0)
        label = f"{sid or 'table'} (μ_i {p.intensity[0]:.3f})"
        ax.plot(p.wavelength_nm, p.mu_drs[0], color=COLOURS[sid], lw=1, label=label)
        ax.plot(q.wavelength_nm, q.mu_drs[0], color="k", lw=0.5, alpha=0.6)
    _mark_bands(ax)
    ax.set(xlabel="wavelength (nm)", ylabel="μ_DRS = (R − D)/(W − D)",
           title="In contact (h = 0, F = 0); thin black: noise-free model; dotted: 542, 576 nm")
    ax.legend(fontsize=8)
    wl = cs.sim.info.wavelength_nm
    cs.sim.set_contact("rump_steak", 0.0)
    ax_raw.plot(wl, cs.white.counts, color="tab:orange", lw=0.8, label="white (Spectralon)")
    ax_raw.plot(wl, cs.sim.read_counts(), color="tab:red", lw=0.8, label="rump steak, one exposure")
    ax_raw.plot(wl, cs.dark.counts, color="k", lw=0.8, label="dark (lamp off)")
    ax_raw.axvspan(468, 720, color="tab:green", alpha=0.08, label="kept band 468–720 nm")
    ax_raw.set(xlabel="wavelength (nm)", ylabel="counts", title="Raw detector counts, 20 ms (Flame-S-like)")
    ax_raw.legend(fontsize=8)
    return _save(fig, path)


def _contrast(p_wl: np.ndarray, mu: np.ndarray) -> float:
    """Haemoglobin band contrast: 1 - mean(mu at 542, 576) / mu at 560 nm (0 = no bands)."""
    at = lambda nm: float(np.interp(nm, p_wl, mu))  # noqa: E731
    return 1.0 - 0.5 * (at(542.0) + at(576.0)) / at(560.0)


def fig_height(ideal: CalibratedSim, cs: CalibratedSim, path: Path) -> Path:
    """Spectra against probe height (rump steak), and intensity/contrast against height."""
    fig, (a0, a1, a2) = plt.subplots(1, 3, figsize=(15, 4.2))
    cmap = plt.get_cmap("viridis")
    heights = (0.0, 0.5, 1.0, 2.0, 3.0, 5.0, 10.0)
    for i, h in enumerate(heights):
        p = cs.spectrum("rump_steak", h)
        a0.plot(p.wavelength_nm, p.mu_drs[0], color=cmap(i / len(heights)), lw=1, label=f"h = {h:g} mm")
    _mark_bands(a0)
    a0.set(xlabel="wavelength (nm)", ylabel="μ_DRS", title="Rump steak, probe lifted off")
    a0.legend(fontsize=8)
    hs = np.linspace(0.0, 20.0, 81)
    for sid in SAMPLE_IDS:
        mus = [ideal.spectrum(sid, float(h)) for h in hs]
        mu_i = np.array([m.intensity[0] for m in mus])
        a1.plot(hs, mu_i, color=COLOURS[sid], label=sid)
        a2.plot(hs, [_contrast(m.wavelength_nm, m.mu_drs[0]) for m in mus], color=COLOURS[sid], label=sid)
    ref = hs >= 3.0
    a1.plot(hs[ref], mu_i[ref][0] * (3.0 / hs[ref]) ** 2, "k:", lw=1, label="∝ 1/h² (from 3 mm)")
    a1.set(xlabel="contact height h (mm)", ylabel="intensity μ_i", title="Intensity vs height (noise-free)")
    a1.legend(fontsize=8)
    a2.set(xlabel="contact height h (mm)", ylabel="1 − (μ542 + μ576)/(2 μ560)",
           title="Haemoglobin band contrast vs height")
    a2.legend(fontsize=8)
    return _save(fig, path)


def fig_pressure(ideal: CalibratedSim, path: Path) -> Path:
    """Steady spectra at several forces (lamb liver) and a force step on robot time."""
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(12, 4.2))
    for f in (0.0, 0.05, 0.1, 0.3, 1.0):
        p = ideal.spectrum("lamb_liver", -0.5, f)
        a0.plot(p.wavelength_nm, p.mu_drs[0], lw=1, label=f"F = {f:g} N ({f * 31.6:.1f} kPa)")
    a0.set(xlabel="wavelength (nm)", ylabel="μ_DRS", title="Lamb liver under steady pressure (blood pushed out)")
    a0.legend(fontsize=8)
    sim = ideal.sim
    for sid in SAMPLE_IDS:
        sim.reset()
        ts, mu_i = [], []
        for k in range(0, 30 * 16):
            t = k / 30.0
            force = 0.3 if 2.0 <= t < 8.0 else 0.0
            t_ns = int(t * 1e9)
            sim.update_truth(SimTruth(t_ns, k, [0, 0], [0, 0], [0, 0, 0], [0, 0, 0], -0.5, force, True, sid, [0, 0]))
            ts.append(t)
            mu_i.append(ideal.process(sim.expected_counts()).intensity[0])
        a1.plot(ts, np.asarray(mu_i) / mu_i[0], color=COLOURS[sid], label=sid)
    a1.axvspan(2.0, 8.0, color="k", alpha=0.06, label="0.3 N applied")
    a1.set(xlabel="robot time (s)", ylabel="μ_i / μ_i(t = 0)", title="Press 0.3 N for 6 s, then release")
    a1.legend(fontsize=8)
    return _save(fig, path)


def fig_spatial(cs: CalibratedSim, path: Path, n_points: int = 60) -> Path:
    """Fingerprint mean ± std over random surface points (in contact) for each sample."""
    fig, axes = plt.subplots(1, len(SAMPLE_IDS), figsize=(4.2 * len(SAMPLE_IDS), 3.6))
    rng = np.random.default_rng(7)
    for ax, sid in zip(axes, SAMPLE_IDS, strict=True):
        pts = rng.uniform(-15.0, 15.0, size=(n_points, 2))
        procs = [cs.spectrum(sid, 0.0, 0.0, (float(x), float(y))) for x, y in pts]
        fps = np.concatenate([p.fingerprint for p in procs])
        wl = procs[0].wavelength_nm
        mean, std = fps.mean(0), analysis.fingerprint_std(fps)
        ax.plot(wl, mean, color=COLOURS[sid])
        ax.fill_between(wl, mean - std, mean + std, color=COLOURS[sid], alpha=0.3, lw=0)
        ax.set(title=f"{sid}: σ = {std.mean() * 1e2:.2f}×10⁻²", xlabel="wavelength (nm)")
    axes[0].set_ylabel(f"fingerprint μ_f over {n_points} surface points")
    return _save(fig, path)


def compare_example(out_dir: Path, seed: int = 0) -> tuple[list[analysis.SampleComparison], dict[str, Path]]:
    """Scripted manual (hand-held, 30 s) and robotic (3 lines of 20 mm) sessions per sample,
    recorded through the service, then compared as ``drs compare`` does."""
    with tempfile.TemporaryDirectory() as tmp:
        manual_files, auto_files = [], []
        for k, sid in enumerate(SAMPLE_IDS):
            traj, dur = hand_scan(seed=seed + 10 * k)
            f = Path(tmp) / f"manual_{sid}.mcap"
            scripted_session(f, sid, traj, dur, stage="manual", seed=seed)
            manual_files.append(f)
            for line in range(3):
                traj, dur = robot_line(seed=seed + 10 * k + line)
                f = Path(tmp) / f"auto_{sid}_{line}.mcap"
                scripted_session(f, sid, traj, dur, stage="scan", line_id=f"{sid}-{line}", seed=seed)
                auto_files.append(f)
        results = analysis.compare_files(manual_files, auto_files)
        paths = analysis.write_report(results, Path(tmp) / "report", prefix="spectro_compare")
        out = {}
        for key in ("fingerprint_png", "intensity_png"):
            dst = out_dir / paths[key].name
            shutil.copyfile(paths[key], dst)
            out[key] = dst
    return results, out


def write_figures(out_dir: str | Path, seed: int = 0) -> list[Path]:
    """Write every figure into ``out_dir``; returns their paths (the compare table is logged)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cs = calibrated_sim(seed)
    ideal = calibrated_sim(seed, noise=False)
    paths = [
        fig_samples(cs, ideal, out / "spectro_samples.png"),
        fig_height(ideal, cs, out / "spectro_height.png"),
        fig_pressure(ideal, out / "spectro_pressure.png"),
        fig_spatial(cs, out / "spectro_spatial.png"),
    ]
    results, cmp_paths = compare_example(out, seed)
    print(analysis.markdown_table(results))
    return [*paths, *cmp_paths.values()]
