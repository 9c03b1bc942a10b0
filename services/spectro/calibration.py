"""Dark and white references: acquisition, checks, storage on disk.

A reference is the mean of ``averages`` exposures taken under its condition (``dark``: light
source off; ``white``: probe on a Spectralon tile at the standard contact height). It is stored
as ``<dir>/<kind>.npz`` (counts, wavelengths) plus ``<dir>/<kind>.json`` (time, robot stamp,
integration time, device, averages, peak counts, note), written atomically.

No spectrum is calibrated without a valid pair. A reference is refused, with a reason saying
what to do, when it is saturated, has the wrong length or wavelength calibration, was taken
at another integration time or on another device, when a dark looks lit, when a white is too
weak, or when white ≤ dark anywhere in the band.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import CalibrationError

from .config import CalibrationConfig
from .device import REFERENCE_KINDS, DeviceInfo, Spectrometer, check_counts

log = logging.getLogger(__name__)


@dataclass
class Reference:
    """One stored reference. ``counts`` (pixels,) mean raw counts; ``peak_counts`` the highest
    band pixel over the individual exposures (saturation check); ``stamp_ns`` robot time when
    taken (0: unknown); ``taken_utc`` wall-clock time, for the record only."""

    kind: str
    counts: np.ndarray
    wavelength_nm: np.ndarray
    integration_time_us: int
    device: str
    averages: int
    peak_counts: float
    stamp_ns: int = 0
    taken_utc: str = ""
    note: str = ""

    def meta(self) -> dict[str, Any]:
        """The JSON metadata (everything but the arrays)."""
        return {
            "kind": self.kind, "integration_time_us": self.integration_time_us, "device": self.device,
            "averages": self.averages, "peak_counts": self.peak_counts, "stamp_ns": self.stamp_ns,
            "taken_utc": self.taken_utc, "note": self.note, "pixels": int(self.counts.shape[0]),
        }


@dataclass(frozen=True)
class Band:
    """Pixel range of the processed band, for the checks (``lo``..``hi`` exclusive)."""

    lo: int
    hi: int

    @classmethod
    def of(cls, wavelength_nm: np.ndarray, min_nm: float, max_nm: float) -> Band:
        """The pixels of ``wavelength_nm`` inside [``min_nm``, ``max_nm``]."""
        idx = np.flatnonzero((wavelength_nm >= min_nm) & (wavelength_nm <= max_nm))
        if idx.size == 0:
            raise CalibrationError(f"no pixel of the device lies in {min_nm}-{max_nm} nm")
        return cls(int(idx[0]), int(idx[-1]) + 1)


def acquire_reference(spectrometer: Spectrometer, kind: str, averages: int, *, stamp_ns: int = 0,
                      band: Band | None = None) -> Reference:
    """Take ``averages`` exposures under ``kind`` conditions and average them (no checks)."""
    if kind not in REFERENCE_KINDS:
        raise CalibrationError(f"unknown reference kind {kind!r}: use 'dark' or 'white'")
    if averages < 1:
        raise CalibrationError(f"averages must be >= 1, got {averages}")
    info = spectrometer.info
    sl = slice(band.lo, band.hi) if band else slice(None)
    with spectrometer.reference_conditions(kind) as note:
        shots = np.stack([check_counts(spectrometer.read_counts(), info) for _ in range(averages)])
    return Reference(
        kind=kind, counts=shots.mean(axis=0), wavelength_nm=np.asarray(info.wavelength_nm, dtype=np.float64),
        integration_time_us=spectrometer.integration_time_us(), device=info.device_id, averages=averages,
        peak_counts=float(shots[:, sl].max()), stamp_ns=stamp_ns,
        taken_utc=datetime.now(UTC).isoformat(timespec="seconds"), note=note,
    )


class ReferenceChecker:
    """The checks of one reference against the device, its settings and its counterpart."""

    def __init__(self, cfg: CalibrationConfig, info: DeviceInfo, band: Band) -> None:
        self.cfg = cfg
        self.info = info
        self.band = band
        self._wl = np.asarray(info.wavelength_nm)

    def _nm(self, band_index: int) -> float:
        return float(self._wl[self.band.lo + band_index])

    def check_device(self, ref: Reference, integration_time_us: int) -> None:
        """Length, wavelength calibration, finiteness, device and integration time."""
        n = self.info.pixels
        if ref.counts.shape != (n,) or ref.wavelength_nm.shape != (n,):
            raise CalibrationError(
                f"{ref.kind} reference has {ref.counts.shape[0]} pixels, the device has {n}: wrong length")
        if not np.allclose(ref.wavelength_nm, self._wl, atol=0.05):
            raise CalibrationError(f"{ref.kind} reference has another wavelength calibration than the device")
        if not np.all(np.isfinite(ref.counts)):
            raise CalibrationError(f"{ref.kind} reference contains non-finite counts")
        if ref.device != self.info.device_id:
            raise CalibrationError(
                f"{ref.kind} reference was taken on {ref.device}, the device is {self.info.device_id}")
        if ref.integration_time_us != integration_time_us:
            raise CalibrationError(
                f"{ref.kind} reference was taken at {ref.integration_time_us} us, the device integrates "
                f"{integration_time_us} us: wrong integration time, take it again")

    def check_saturation(self, ref: Reference) -> None:
        """No exposure may reach full scale in the band."""
        limit = self.info.max_counts - self.cfg.saturation_margin_counts
        if ref.peak_counts >= limit:
            raise CalibrationError(
                f"{ref.kind} reference is saturated ({ref.peak_counts:.0f} >= {limit:.0f} counts in the band): "
                f"lower the integration time")

    def check_dark(self, dark: Reference) -> None:
        """A dark must not look lit (compared with the electric-dark pixels, if the device has them)."""
        pix = list(self.info.electric_dark_pixels)
        if not pix:
            return
        excess = float(np.median(dark.counts[self.band.lo:self.band.hi]) - np.median(dark.counts[pix]))
        if excess > self.cfg.max_dark_excess_counts:
            raise CalibrationError(
                f"dark reference looks lit: band median {excess:.0f} counts above the electric-dark pixels "
                f"(limit {self.cfg.max_dark_excess_counts:.0f}); switch the light source off")

    def check_pair(self, dark: Reference, white: Reference) -> None:
        """White must exceed dark by a margin everywhere in the band, and be bright enough."""
        diff = (white.counts - dark.counts)[self.band.lo:self.band.hi]
        low = np.flatnonzero(diff < self.cfg.min_white_margin_counts)
        if low.size:
            raise CalibrationError(
                f"white <= dark (+{self.cfg.min_white_margin_counts:.0f} counts) at {low.size} band pixels "
                f"({self._nm(int(low[0])):.1f}-{self._nm(int(low[-1])):.1f} nm): is the light on and the "
                f"probe on the Spectralon tile?")
        if float(diff.max()) < self.cfg.min_white_signal_counts:
            raise CalibrationError(
                f"white reference too weak: peak {diff.max():.0f} counts above dark "
                f"(need {self.cfg.min_white_signal_counts:.0f}); check the light and the tile")

    def check(self, ref: Reference, integration_time_us: int, counterpart: Reference | None) -> None:
        """All checks of ``ref`` (``counterpart``: the other kind, if any and valid)."""
        self.check_device(ref, integration_time_us)
        self.check_saturation(ref)
        if ref.kind == "dark":
            self.check_dark(ref)
            if counterpart is not None:
                self.check_pair(ref, counterpart)
        else:
            if counterpart is None:
                raise CalibrationError("no valid dark reference: take the dark reference first")
            self.check_pair(counterpart, ref)


def save_reference(ref: Reference, directory: str | Path) -> Path:
    """Write ``<dir>/<kind>.npz`` and ``<dir>/<kind>.json`` atomically; returns the npz path."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    npz = d / f"{ref.kind}.npz"
    meta = d / f"{ref.kind}.json"
    tmp_npz = d / f".{ref.kind}.tmp.npz"
    tmp_meta = d / f".{ref.kind}.tmp.json"
    np.savez(tmp_npz, counts=ref.counts, wavelength_nm=ref.wavelength_nm)
    tmp_meta.write_text(json.dumps(ref.meta(), indent=2) + "\n")
    os.replace(tmp_npz, npz)
    os.replace(tmp_meta, meta)
    return npz


def load_reference(kind: str, directory: str | Path) -> Reference | None:
    """Read a stored reference; None if absent. Raises CalibrationError if unreadable."""
    d = Path(directory)
    npz, meta_path = d / f"{kind}.npz", d / f"{kind}.json"
    if not npz.exists() or not meta_path.exists():
        return None
    try:
        meta = json.loads(meta_path.read_text())
        with np.load(npz) as data:
            counts = np.asarray(data["counts"], dtype=np.float64)
            wl = np.asarray(data["wavelength_nm"], dtype=np.float64)
        return Reference(
            kind=kind, counts=counts, wavelength_nm=wl, integration_time_us=int(meta["integration_time_us"]),
            device=str(meta["device"]), averages=int(meta["averages"]), peak_counts=float(meta["peak_counts"]),
            stamp_ns=int(meta.get("stamp_ns", 0)), taken_utc=str(meta.get("taken_utc", "")),
            note=str(meta.get("note", "")),
        )
    except (OSError, ValueError, KeyError, TypeError, json.JSONDecodeError) as exc:
        raise CalibrationError(f"{kind} reference in {d} is unreadable: {exc}") from exc


class CalibrationStore:
    """The current dark and white references of one device, checked and kept on disk.

    ``pair()`` gives ``(dark, white)`` only while both are valid for the device's current
    integration time; otherwise None and no spectrum may be calibrated.
    """

    def __init__(self, cfg: CalibrationConfig, info: DeviceInfo, band: Band) -> None:
        self.cfg = cfg
        self.checker = ReferenceChecker(cfg, info, band)
        self.refs: dict[str, Reference] = {}
        self.problems: dict[str, str] = {}

    def accept(self, ref: Reference, integration_time_us: int, *, save: bool = True) -> None:
        """Check ``ref`` and make it current (and store it); raises CalibrationError if refused."""
        other_kind = "white" if ref.kind == "dark" else "dark"
        other = self.refs.get(other_kind)
        if other is not None and other.integration_time_us != integration_time_us:
            other = None
        self.checker.check(ref, integration_time_us, other)
        self.refs[ref.kind] = ref
        self.problems.pop(ref.kind, None)
        if ref.kind == "dark" and "white" in self.refs and other is None:
            del self.refs["white"]
            self.problems["white"] = "discarded: it was taken at another integration time than the new dark"
        if save:
            save_reference(ref, self.cfg.dir)

    def load(self, integration_time_us: int) -> None:
        """Load stored references; invalid ones are not used (reason in ``problems``)."""
        for kind in REFERENCE_KINDS:
            try:
                ref = load_reference(kind, self.cfg.dir)
                if ref is not None:
                    self.accept(ref, integration_time_us, save=False)
                    log.info("loaded %s reference taken %s", kind, ref.taken_utc)
            except CalibrationError as exc:
                self.problems[kind] = f"stored reference not used: {exc}"
                log.warning("%s", self.problems[kind])

    def invalidate(self, reason: str) -> None:
        """Drop both references (e.g. the integration time changed)."""
        for kind in list(self.refs):
            self.problems[kind] = reason
        self.refs.clear()

    def pair(self, integration_time_us: int) -> tuple[Reference, Reference] | None:
        """``(dark, white)`` if both are valid at ``integration_time_us``, else None."""
        dark, white = self.refs.get("dark"), self.refs.get("white")
        if dark is None or white is None:
            return None
        if dark.integration_time_us != integration_time_us or white.integration_time_us != integration_time_us:
            return None
        return dark, white

    def status(self) -> dict[str, Any]:
        """Metadata of the current references and the reasons others are not used."""
        return {
            "references": {k: r.meta() for k, r in self.refs.items()},
            "problems": dict(self.problems),
        }
