"""The Jacobian data set (the seed's ``D_x = {(x, v)}`` and ``D_s = {(s, ṡ)}``) and how it is
built from raw recordings.

Raw recording: feature states ``s`` (4,) px with their image stamps, robot tip positions with
their stamps, and the exploratory segments (episode, start and end robot time) during which the
commanded tip velocity was constant. Samples are cut from each segment in short windows (after
skipping the acceleration transient): ``ṡ`` is the slope of a straight-line fit of ``s`` over the
window's feature stamps (much less noisy than a finite difference of noisy 30 Hz features), ``v``
the slope of the tip position over the same window, ``s`` and ``x`` their values at the window
centre.
"""

from __future__ import annotations

import glob
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.clock import NS_PER_S
from common.errors import ConfigError, ValidationError

DATA_VERSION = 1


@dataclass
class RawRecording:
    """What a collection run records (all stamps robot time, ns)."""

    feat_stamp_ns: list[int] = field(default_factory=list)
    feat_s: list[list[float]] = field(default_factory=list)
    state_stamp_ns: list[int] = field(default_factory=list)
    state_pos_m: list[list[float]] = field(default_factory=list)
    state_vel_m_s: list[list[float]] = field(default_factory=list)
    segments: list[tuple[int, int, int]] = field(default_factory=list)  # (episode, t0_ns, t1_ns)

    def arrays(self) -> dict[str, np.ndarray]:
        """Raw streams as arrays (for saving)."""
        return {
            "raw_feat_stamp_ns": np.asarray(self.feat_stamp_ns, np.int64),
            "raw_feat_s": np.asarray(self.feat_s, float).reshape(-1, 4),
            "raw_state_stamp_ns": np.asarray(self.state_stamp_ns, np.int64),
            "raw_state_pos_m": np.asarray(self.state_pos_m, float).reshape(-1, 3),
            "raw_state_vel_m_s": np.asarray(self.state_vel_m_s, float).reshape(-1, 3),
            "raw_segments": np.asarray(self.segments, np.int64).reshape(-1, 3),
        }


@dataclass
class JacobianData:
    """Samples for fitting: ``s`` (N, 4) px, ``s_dot`` (N, 4) px/s, ``v`` (N, 3) m/s, ``x`` (N, 3)
    m (tip position, world), ``episode`` (N,), ``stamp_ns`` (N,)."""

    s: np.ndarray
    s_dot: np.ndarray
    v: np.ndarray
    x: np.ndarray
    episode: np.ndarray
    stamp_ns: np.ndarray

    def __len__(self) -> int:
        return len(self.s)

    def subset(self, mask: np.ndarray) -> JacobianData:
        """Rows where ``mask`` is True."""
        return JacobianData(self.s[mask], self.s_dot[mask], self.v[mask], self.x[mask],
                            self.episode[mask], self.stamp_ns[mask])

    def split(self, holdout_frac: float = 0.2, seed: int = 0) -> tuple[JacobianData, JacobianData]:
        """Train/test split by whole episodes (held-out episodes are unseen trajectories)."""
        eps = np.unique(self.episode)
        rng = np.random.default_rng(seed)
        n_test = max(1, int(round(holdout_frac * len(eps)))) if len(eps) > 1 else 0
        test_eps = rng.choice(eps, size=n_test, replace=False) if n_test else np.array([], eps.dtype)
        test = np.isin(self.episode, test_eps)
        return self.subset(~test), self.subset(test)

    def save(self, path: str | Path, raw: RawRecording | None = None, meta: dict[str, Any] | None = None) -> Path:
        """Write an ``.npz`` (no pickles) with the samples, optionally the raw streams and meta."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, np.ndarray] = {
            "version": np.array(DATA_VERSION), "s": self.s, "s_dot": self.s_dot, "v": self.v, "x": self.x,
            "episode": self.episode, "stamp_ns": self.stamp_ns,
        }
        if raw is not None:
            arrays.update(raw.arrays())
        for k, v in (meta or {}).items():
            arrays[f"meta_{k}"] = np.array(str(v))
        with p.open("wb") as fh:
            np.savez_compressed(fh, **arrays)  # type: ignore[arg-type]
        return p

    @classmethod
    def concat(cls, parts: list[JacobianData]) -> JacobianData:
        """One data set from several (episode ids renumbered so they stay distinct)."""
        if not parts:
            raise ValidationError("no data sets to concatenate")
        episodes, offset = [], 0
        for d in parts:
            episodes.append(d.episode + offset)
            offset += int(d.episode.max()) + 1 if len(d) else 0
        cat = lambda name: np.concatenate([getattr(d, name) for d in parts])  # noqa: E731
        return cls(cat("s"), cat("s_dot"), cat("v"), cat("x"), np.concatenate(episodes), cat("stamp_ns"))

    @classmethod
    def load(cls, path: str | Path) -> JacobianData:
        """Read a file written by :meth:`save`. A glob pattern (``data/jacobian/twin_*.npz``)
        or comma-separated paths load several files as one data set (:meth:`concat`)."""
        text = str(path)
        if any(ch in text for ch in "*?[,"):
            names = sorted({m for part in text.split(",") if part for m in glob.glob(part)})
            if not names:
                raise ConfigError(f"no Jacobian data files match {text!r}")
            return cls.concat([cls._load_one(Path(n)) for n in names])
        return cls._load_one(Path(path))

    @classmethod
    def _load_one(cls, p: Path) -> JacobianData:
        if not p.exists():
            raise ConfigError(f"Jacobian data {p} does not exist (record one with `drs jacobian collect`)")
        try:
            with np.load(p, allow_pickle=False) as z:
                if int(z["version"]) != DATA_VERSION:
                    raise ConfigError(f"{p}: data version {int(z['version'])} not supported")
                return cls(z["s"], z["s_dot"], z["v"], z["x"], z["episode"], z["stamp_ns"])
        except (OSError, ValueError, KeyError) as exc:
            raise ConfigError(f"{p} is not a Jacobian data file: {exc}") from exc


def _slope(t_s: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares line through ``y`` (n, d) over ``t_s`` (n,): (value at mean t, slope)."""
    tc = t_s - t_s.mean()
    slope = (tc[:, None] * (y - y.mean(0))).sum(0) / (tc**2).sum()
    return y.mean(0), slope


def build_samples(raw: RawRecording, window_s: float = 0.2, skip_s: float = 0.15,
                  min_points: int = 5) -> JacobianData:
    """Cut windows out of every segment of ``raw`` (see module doc)."""
    fs = np.asarray(raw.feat_stamp_ns, np.int64)
    fv = np.asarray(raw.feat_s, float).reshape(-1, 4)
    rs = np.asarray(raw.state_stamp_ns, np.int64)
    rp = np.asarray(raw.state_pos_m, float).reshape(-1, 3)
    rows: dict[str, list[Any]] = {k: [] for k in ("s", "s_dot", "v", "x", "episode", "stamp_ns")}
    win = int(window_s * NS_PER_S)
    for ep, t0, t1 in raw.segments:
        start = t0 + int(skip_s * NS_PER_S)
        while start + win <= t1:
            a, b = start, start + win
            fm = (fs >= a) & (fs < b)
            rm = (rs >= a) & (rs < b)
            start += win // 2
            if fm.sum() < min_points or rm.sum() < min_points:
                continue
            tf = (fs[fm] - a) / NS_PER_S
            s_mid, s_dot = _slope(tf, fv[fm])
            tr = (rs[rm] - a) / NS_PER_S
            x_mid, v = _slope(tr, rp[rm])
            # values at the window centre (the line passes through the means)
            c = window_s / 2
            rows["s"].append(s_mid + s_dot * (c - tf.mean()))
            rows["s_dot"].append(s_dot)
            rows["v"].append(v)
            rows["x"].append(x_mid + v * (c - tr.mean()))
            rows["episode"].append(ep)
            rows["stamp_ns"].append(a + win // 2)
    if not rows["s"]:
        raise ValidationError("no usable windows in the recording (too few features per segment?)")
    return JacobianData(np.asarray(rows["s"]), np.asarray(rows["s_dot"]), np.asarray(rows["v"]),
                        np.asarray(rows["x"]), np.asarray(rows["episode"], np.int64),
                        np.asarray(rows["stamp_ns"], np.int64))


def evaluate(est: Any, data: JacobianData) -> dict[str, float]:
    """How well ``v ≈ J⁺(s) ṡ`` predicts the measured tip velocity on ``data``: RMSE (mm/s),
    R² (fraction of velocity variance explained) and the mean cosine between predicted and
    measured velocity."""
    pred = np.stack([est.inverse(s) @ sd for s, sd in zip(data.s, data.s_dot, strict=True)])
    err = pred - data.v
    rmse = float(np.sqrt((err**2).sum(1).mean()))
    var = float(((data.v - data.v.mean(0)) ** 2).sum(1).mean())
    cos = (pred * data.v).sum(1) / np.maximum(np.linalg.norm(pred, axis=1) * np.linalg.norm(data.v, axis=1), 1e-12)
    return {"n": float(len(data)), "rmse_mm_s": rmse * 1000.0, "r2": 1.0 - rmse**2 / max(var, 1e-18),
            "cos_mean": float(cos.mean())}


def compare_inverse(est: Any, reference: Any, data: JacobianData, max_states: int = 500) -> dict[str, Any]:
    """How close ``est``'s ``J⁺`` is to a reference model's (e.g. the exact camera) at the
    states of ``data``: relative Frobenius error of ``J⁺`` (median, p90) and the eigenvalues of
    the symmetric part of ``J⁺_est J_ref`` (1 = exact; below 1 = a weaker loop gain in some
    direction; negative = a direction servoing would push the wrong way). ``reference`` needs
    ``jacobian(s)`` (the forward (4, 3) model), as :class:`~.analytic.AnalyticJacobian` has."""
    idx = np.linspace(0, len(data) - 1, min(max_states, len(data))).astype(int)
    rel, eig = [], []
    for i in idx:
        s = data.s[i]
        ref_inv = reference.inverse(s)
        x = est.inverse(s)
        rel.append(float(np.linalg.norm(x - ref_inv) / np.linalg.norm(ref_inv)))
        p = x @ reference.jacobian(s)
        eig.append(np.sort(np.linalg.eigvalsh((p + p.T) / 2)))
    e = np.asarray(eig)
    return {"rel_err_median": float(np.median(rel)), "rel_err_p90": float(np.percentile(rel, 90)),
            "gain_eig_min": float(e[:, 0].min()), "gain_eig_median": [float(v) for v in np.median(e, 0)]}
