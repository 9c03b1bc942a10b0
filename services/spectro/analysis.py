"""Manual versus automatic spectra, per sample, as the seed compares them (Table II, Fig. 8).

For each sample present in both sets:

- ``rmse``: root mean square difference between the mean fingerprints ``mean(mu_f[A])`` and
  ``mean(mu_f[M])`` over wavelength;
- ``rmse_l2``: the same difference as a Euclidean norm, ``rmse * sqrt(n_channels)`` (no
  division by the channel count, so independent of the spectrometer's grid); for unit-norm
  fingerprints it is the chord of the angle, ≈ the angle in radians. Three of the seed's four
  Table II rows obey ``angle ≈ RMSE`` read this way with the angle in degrees (0.073° vs
  1.288e-3 rad = 0.074°, 0.119 vs 0.121, 0.222 vs 0.252; the liver phantom's row does not fit
  any one reading), so this is the most likely meaning of the seed's "RMSE" (docs/evaluation.md);
- ``angle_deg``: spectral angle between the two mean fingerprints, in degrees (the seed gives no
  unit; degrees fits its values, above);
- ``sigma_manual`` / ``sigma_auto``: standard deviation of the fingerprints of one set, taken per
  wavelength over the spectra (ddof = 1) and averaged over wavelength;
- intensity ``mu_i`` distributions with their 25th, 50th and 75th percentiles.

Only ``scan``-stage spectra count for automatic files by default; manual files come from the
twin's hand-held mode (stage ``manual``); both stage filters are parameters.
"""

from __future__ import annotations

import json
import logging
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import DrsError
from common.schemas import Spectrum

from .processing import fingerprint
from .recording import read_spectra

log = logging.getLogger(__name__)

PERCENTILES = (25.0, 50.0, 75.0)
ANY_STAGE = "any"


class AnalysisError(DrsError):
    """The spectra cannot be compared (no spectra, no common sample)."""


@dataclass
class SpectraSet:
    """The spectra of one sample in one group: fingerprints (N, M) on ``wavelength_nm`` (M,)
    and intensities (N,)."""

    wavelength_nm: np.ndarray
    fingerprints: np.ndarray
    intensities: np.ndarray

    @property
    def n(self) -> int:
        """Number of spectra."""
        return int(self.intensities.shape[0])


@dataclass
class SampleComparison:
    """The comparison of one sample (see the module docstring for the definitions)."""

    sample_id: str
    n_manual: int
    n_auto: int
    rmse: float
    angle_deg: float
    sigma_manual: float
    sigma_auto: float
    intensity_pct_manual: list[float]
    intensity_pct_auto: list[float]
    wavelength_nm: np.ndarray
    mean_fp_manual: np.ndarray
    mean_fp_auto: np.ndarray
    std_fp_manual: np.ndarray
    std_fp_auto: np.ndarray
    intensities_manual: np.ndarray
    intensities_auto: np.ndarray

    @property
    def n_channels(self) -> int:
        """Wavelength channels of the comparison."""
        return int(self.wavelength_nm.size)

    @property
    def rmse_l2(self) -> float:
        """``‖mean_a − mean_m‖₂`` = ``rmse · √n_channels`` (see the module docstring)."""
        return float(self.rmse * np.sqrt(self.n_channels))

    def summary(self) -> dict[str, Any]:
        """The scalar results (JSON-friendly)."""
        d = asdict(self)
        out = {k: v for k, v in d.items() if not isinstance(v, np.ndarray)}
        return {**out, "rmse_l2": self.rmse_l2, "n_channels": self.n_channels}


def fingerprint_std(fps: np.ndarray) -> np.ndarray:
    """Per-wavelength standard deviation of fingerprints (N, M), ddof = 1 (0 for one spectrum)."""
    return fps.std(axis=0, ddof=1 if fps.shape[0] > 1 else 0)


def spectral_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two spectra seen as vectors, degrees."""
    cos = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def compare_sets(sample_id: str, manual: SpectraSet, auto: SpectraSet) -> SampleComparison:
    """Compare one sample's manual and automatic spectra (same wavelength grid)."""
    if manual.n == 0 or auto.n == 0:
        raise AnalysisError(f"{sample_id}: need spectra in both sets (manual {manual.n}, auto {auto.n})")
    mean_m, mean_a = manual.fingerprints.mean(axis=0), auto.fingerprints.mean(axis=0)
    std_m, std_a = fingerprint_std(manual.fingerprints), fingerprint_std(auto.fingerprints)
    return SampleComparison(
        sample_id=sample_id, n_manual=manual.n, n_auto=auto.n,
        rmse=float(np.sqrt(np.mean((mean_a - mean_m) ** 2))),
        angle_deg=spectral_angle_deg(mean_a, mean_m),
        sigma_manual=float(std_m.mean()), sigma_auto=float(std_a.mean()),
        intensity_pct_manual=np.percentile(manual.intensities, PERCENTILES).tolist(),
        intensity_pct_auto=np.percentile(auto.intensities, PERCENTILES).tolist(),
        wavelength_nm=manual.wavelength_nm, mean_fp_manual=mean_m, mean_fp_auto=mean_a,
        std_fp_manual=std_m, std_fp_auto=std_a,
        intensities_manual=manual.intensities, intensities_auto=auto.intensities,
    )


def group_by_sample(spectra: Iterable[Spectrum], grid_nm: np.ndarray | None = None,
                    keep_saturated: bool = False) -> dict[str, SpectraSet]:
    """Fingerprints and intensities per ``sample_id`` (``""`` → ``unknown``), resampled onto
    ``grid_nm`` (default: the first spectrum's wavelengths) where a spectrum's grid differs."""
    mus: dict[str, list[np.ndarray]] = defaultdict(list)
    grid = grid_nm
    for s in spectra:
        if s.saturated and not keep_saturated:
            continue
        wl = np.asarray(s.wavelength_nm, dtype=np.float64)
        mu = np.asarray(s.mu_drs, dtype=np.float64)
        if grid is None:
            grid = wl
        if wl.shape != grid.shape or not np.allclose(wl, grid, atol=1e-3):
            mu = np.interp(grid, wl, mu)
        mus[s.sample_id or "unknown"].append(mu)
    out = {}
    for sample, rows in mus.items():
        arr = np.stack(rows)
        out[sample] = SpectraSet(np.asarray(grid), fingerprint(arr), arr.mean(axis=1))
    return out


def filter_stage(spectra: list[Spectrum], stage: str | None, fallback_all: bool = False) -> list[Spectrum]:
    """Spectra tagged ``stage`` (``any`` or None: all). With ``fallback_all``, a set without any
    spectrum of that stage is used whole (a recording that carries another tag)."""
    if stage in (None, ANY_STAGE):
        return spectra
    chosen = [s for s in spectra if s.stage == stage]
    if not chosen and fallback_all and spectra:
        stages = sorted({s.stage for s in spectra})
        log.warning("no %r spectra in the manual files (stages %s): using all of them", stage, stages)
        return spectra
    return chosen


def uniform_grid(spectra: list[Spectrum], step_nm: float) -> np.ndarray:
    """A grid of ``step_nm`` over the wavelength range all ``spectra`` cover."""
    lo = max(float(np.min(s.wavelength_nm)) for s in spectra)
    hi = min(float(np.max(s.wavelength_nm)) for s in spectra)
    if step_nm <= 0 or hi - lo < step_nm:
        raise AnalysisError(f"cannot build a {step_nm} nm grid over {lo:.1f}-{hi:.1f} nm")
    return np.arange(np.ceil(lo / step_nm) * step_nm, hi + 1e-9, step_nm)


def compare(manual: list[Spectrum], auto: list[Spectrum], *, manual_stage: str | None = "manual",
            auto_stage: str | None = "scan", keep_saturated: bool = False,
            manual_fallback: bool = True, grid_step_nm: float | None = None) -> list[SampleComparison]:
    """Per-sample comparison of manual and automatic spectra (samples in both sets, sorted).

    Fingerprints are taken on the first manual spectrum's wavelengths, or with ``grid_step_nm``
    on a uniform grid (RMSE and σ scale with 1/sqrt(channels), so a common grid makes
    devices with different pixel counts comparable).
    """
    m = filter_stage(manual, manual_stage, fallback_all=manual_fallback)
    a = filter_stage(auto, auto_stage)
    if not m:
        raise AnalysisError(f"no manual spectra (stage filter {manual_stage!r})")
    if not a:
        raise AnalysisError(f"no automatic spectra (stage filter {auto_stage!r})")
    grid = uniform_grid(m + a, grid_step_nm) if grid_step_nm else None
    groups_m = group_by_sample(m, grid, keep_saturated=keep_saturated)
    if grid is None and groups_m:
        grid = next(iter(groups_m.values())).wavelength_nm
    groups_a = group_by_sample(a, grid, keep_saturated=keep_saturated)
    common = sorted(set(groups_m) & set(groups_a))
    for only in sorted(set(groups_m) ^ set(groups_a)):
        log.warning("sample %r is only in the %s spectra: not compared", only,
                    "manual" if only in groups_m else "automatic")
    if not common:
        raise AnalysisError(f"no sample in both sets (manual: {sorted(groups_m)}, auto: {sorted(groups_a)})")
    return [compare_sets(s, groups_m[s], groups_a[s]) for s in common]


def compare_files(manual_files: Sequence[str | Path], auto_files: Sequence[str | Path],
                  **kwargs: Any) -> list[SampleComparison]:
    """:func:`compare` on recordings (truncated files are read up to their last complete message)."""
    manual = [s for f in manual_files for s in read_spectra(f)]
    auto = [s for f in auto_files for s in read_spectra(f)]
    return compare(manual, auto, **kwargs)


# --------------------------------------------------------------------------- report


def display_name(sample_id: str) -> str:
    """``rump_steak`` → ``Rump Steak``."""
    return sample_id.replace("_", " ").title()


def markdown_table(results: list[SampleComparison]) -> str:
    """Table II of the seed (RMSE ×1e-3, angle, σ_M ×1e-2, σ_A ×1e-2; lower σ in bold), then the
    intensity quartiles and counts."""
    lines = [
        "| Sample | RMSE (×10⁻³) ↓ | θ (°) ↓ | σ_M (×10⁻²) ↓ | σ_A (×10⁻²) ↓ | ‖Δ‖₂ (×10⁻³) ↓ |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        sm, sa = f"{r.sigma_manual * 1e2:.2f}", f"{r.sigma_auto * 1e2:.2f}"
        if r.sigma_auto < r.sigma_manual:
            sa = f"**{sa}**"
        elif r.sigma_manual < r.sigma_auto:
            sm = f"**{sm}**"
        lines.append(f"| {display_name(r.sample_id)} | {r.rmse * 1e3:.3f} | {r.angle_deg:.3f} | {sm} | {sa} | "
                     f"{r.rmse_l2 * 1e3:.2f} |")
    lines += [
        "",
        "| Sample | n_M | n_A | μ_i[M] 25/50/75 % | μ_i[A] 25/50/75 % |",
        "|---|---|---|---|---|",
    ]
    for r in results:
        pm = " / ".join(f"{v:.3f}" for v in r.intensity_pct_manual)
        pa = " / ".join(f"{v:.3f}" for v in r.intensity_pct_auto)
        lines.append(f"| {display_name(r.sample_id)} | {r.n_manual} | {r.n_auto} | {pm} | {pa} |")
    return "\n".join(lines) + "\n"


def _axes_row(n: int, height: float) -> tuple[Any, np.ndarray]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, height), squeeze=False)
    return fig, axes[0]


def plot_fingerprints(results: list[SampleComparison], path: str | Path) -> Path:
    """Fig. 8a: mean fingerprint ± std, manual (M) vs automatic (A), one panel per sample."""
    import matplotlib.pyplot as plt

    fig, axes = _axes_row(len(results), 3.4)
    for ax, r in zip(axes, results, strict=True):
        for mean, std, colour, label in ((r.mean_fp_manual, r.std_fp_manual, "tab:blue", f"M (n={r.n_manual})"),
                                         (r.mean_fp_auto, r.std_fp_auto, "tab:red", f"A (n={r.n_auto})")):
            ax.plot(r.wavelength_nm, mean, color=colour, lw=1.2, label=label)
            ax.fill_between(r.wavelength_nm, mean - std, mean + std, color=colour, alpha=0.2, lw=0)
        ax.set_title(display_name(r.sample_id))
        ax.set_xlabel("wavelength (nm)")
        ax.legend(fontsize=8)
    axes[0].set_ylabel("fingerprint μ_f (mean ± std)")
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_intensities(results: list[SampleComparison], path: str | Path) -> Path:
    """Fig. 8b: histograms of intensity μ_i, manual vs automatic, 25/50/75th percentiles marked."""
    import matplotlib.pyplot as plt

    fig, axes = _axes_row(len(results), 3.2)
    for ax, r in zip(axes, results, strict=True):
        both = np.concatenate([r.intensities_manual, r.intensities_auto])
        bins = np.linspace(both.min(), both.max() + 1e-9, 30)
        for vals, pct, colour, label in ((r.intensities_manual, r.intensity_pct_manual, "tab:blue", "M"),
                                         (r.intensities_auto, r.intensity_pct_auto, "tab:red", "A")):
            ax.hist(vals, bins=bins, color=colour, alpha=0.45, density=True, label=label)
            for p, style in zip(pct, (":", "-", "--"), strict=True):
                ax.axvline(p, color=colour, ls=style, lw=1.2)
        ax.set_title(f"{display_name(r.sample_id)}  (: 25th, - median, -- 75th)", fontsize=9)
        ax.set_xlabel("intensity μ_i")
        ax.legend(fontsize=8)
    axes[0].set_ylabel("density")
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def write_report(results: list[SampleComparison], out_dir: str | Path, prefix: str = "compare") -> dict[str, Path]:
    """Write ``<prefix>.md`` (tables), ``<prefix>.json`` (numbers), ``<prefix>_fingerprint.png`` and
    ``<prefix>_intensity.png`` into ``out_dir``; returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fp_png = plot_fingerprints(results, out / f"{prefix}_fingerprint.png")
    in_png = plot_intensities(results, out / f"{prefix}_intensity.png")
    md = out / f"{prefix}.md"
    md.write_text(
        "# Manual (M) vs automatic (A) spectra\n\n"
        "RMSE between mean fingerprints, spectral angle θ between them, σ = std of fingerprints "
        "(per wavelength, averaged over wavelength), as in the seed's Table II.\n\n"
        + markdown_table(results)
        + f"\n![fingerprints]({fp_png.name})\n\n![intensities]({in_png.name})\n"
    )
    js = out / f"{prefix}.json"
    js.write_text(json.dumps([r.summary() for r in results], indent=2) + "\n")
    return {"markdown": md, "json": js, "fingerprint_png": fp_png, "intensity_png": in_png}
