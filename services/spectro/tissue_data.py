"""Labelled twin spectra for the tissue classifier, its training and its metrics.

Spectra come from the sim spectrometer (the forward model and the noisy detector, processed as
the service does) at random surface points, contact heights and forces, with the margin scene's
inclusion on (so the ``tumour`` class is its inclusion). Training uses sim seeds that the
evaluation never uses (``TRAIN_SEEDS``): the tissue's spatial fields there are other
realisations. OOD sets: the probe lifted 3-30 mm over every tissue (probe in air, specular),
and tissues not trained on (the bare table, a fat-like tissue).

``drs train classifier`` runs :func:`train` (about a minute on the 2-core VM).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from . import margin, optics
from .classifier import TissueClassifier, features, fit
from .config import MarginConfig, SimSpectrometerConfig
from .scenarios import calibrated_sim

log = logging.getLogger(__name__)

TISSUES = ("liver_phantom", "stomach_phantom", "rump_steak", "lamb_liver", margin.TUMOUR_ID)
TRAIN_SEEDS = (101, 102, 103, 104, 105)
TEST_SEEDS = (201,)
AIR = "air"
"""Class of the lifted probe (2-40 mm above the tissue): not tissue, so it raises the OOD flag."""
HALF_MM = 33.0
"""Surface points are drawn within this half-width of the sample centre (blocks are 70 mm)."""

#: A tissue the classifier never sees (**assumption**: fat-like, strongly scattering, little blood).
UNKNOWN_TISSUE = optics.TissueModel(name="unknown_fat", scatter_a_cm=30.0, scatter_b=0.5, bvf=0.004, sto2=0.7,
                                    water=0.2, mu_a_bg_cm=0.1)


@dataclass
class DataConfig:
    """How many spectra and over which contact states (heights mm: < 0 pressed in)."""

    per_tissue: int = 600
    contact_height_mm: tuple[float, float] = (-3.0, 0.0)
    gap_mm: tuple[float, float] = (0.0, 0.5)
    gap_fraction: float = 0.25
    """Share of in-distribution spectra with a small air gap (servo holds contact within ~0.5 mm)."""
    force_n: tuple[float, float] = (0.001, 1.0)
    """Contact force range, drawn log-uniformly (the soft livers see a few 10 mN at servo's contact)."""
    lifted_mm: tuple[float, float] = (3.0, 30.0)
    """Heights of the lifted spectra of the test sets (OOD recall)."""
    air_mm: tuple[float, float] = (2.0, 40.0)
    """Heights of the lifted spectra of the training set (class ``air``)."""
    lifted_per_tissue: int = 200
    unknown: int = 200


def _point(rng: np.random.Generator, tissue: str, inc: margin.Inclusion) -> tuple[str, tuple[float, float]]:
    """(sample id, sample-frame point mm) for a spectrum of ``tissue``: tumour points inside the
    inclusion, host points outside it (more than 1 mm from its boundary)."""
    sample = inc.sample_id if tissue == margin.TUMOUR_ID else tissue
    for _ in range(1000):
        xy = rng.uniform(-HALF_MM, HALF_MM, 2)
        if sample != inc.sample_id:
            return sample, (float(xy[0]), float(xy[1]))
        sd = float(inc.signed_distance_mm(xy)[0])
        if (tissue == margin.TUMOUR_ID and sd < -1.0) or (tissue != margin.TUMOUR_ID and sd > 1.0):
            return sample, (float(xy[0]), float(xy[1]))
    raise RuntimeError(f"no surface point found for {tissue}")


def generate(seeds: tuple[int, ...], cfg: DataConfig, rng_seed: int = 0, *,
             training: bool = False) -> dict[str, np.ndarray]:
    """Spectra and labels: ``mu`` (N, C), ``wavelength_nm``, ``label``, ``kind`` (``contact`` |
    ``lifted`` | ``unknown``), ``height_mm``, ``force_n``, ``xy_mm``, ``sim_seed``."""
    rng = np.random.default_rng(rng_seed)
    rows: dict[str, list[Any]] = {k: [] for k in ("mu", "label", "kind", "height_mm", "force_n", "xy_mm", "sim_seed")}
    wl = None

    def add(cs: Any, sample: str, label: str, kind: str, h: float, f: float, xy: tuple[float, float],
            seed: int) -> None:
        p = cs.spectrum(sample, h, f, xy)
        rows["mu"].append(p.mu_drs[0])
        for k, v in (("label", label), ("kind", kind), ("height_mm", h), ("force_n", f), ("xy_mm", xy),
                     ("sim_seed", seed)):
            rows[k].append(v)

    mcfg = MarginConfig(enabled=True)
    inc = margin.Inclusion.from_config(mcfg)
    for seed in seeds:
        cs = calibrated_sim(seed, cfg=replace(SimSpectrometerConfig(), margin=mcfg))
        cs.sim.model.set_model("unknown_fat", UNKNOWN_TISSUE)
        wl = cs.processor.wavelength_nm
        n = max(1, cfg.per_tissue // len(seeds))
        for tissue in TISSUES:
            for _ in range(n):
                sample, xy = _point(rng, tissue, inc)
                if rng.random() < cfg.gap_fraction:
                    h, f = float(rng.uniform(*cfg.gap_mm)) + 1e-3, 0.0
                else:
                    h = float(rng.uniform(*cfg.contact_height_mm))
                    f = float(np.exp(rng.uniform(*np.log(cfg.force_n))))
                add(cs, sample, tissue, "contact", h, f, xy, seed)
            for _ in range(max(1, cfg.lifted_per_tissue // len(seeds))):
                sample, xy = _point(rng, tissue, inc)
                h = float(rng.uniform(*(cfg.air_mm if training else cfg.lifted_mm)))
                add(cs, sample, tissue, "lifted", h, 0.0, xy, seed)
        for _ in range(max(1, cfg.unknown // len(seeds))):
            sample = "unknown_fat" if rng.random() < 0.5 else ""
            h = float(rng.uniform(-2.0, 0.0))
            add(cs, sample, sample or "table", "unknown", h, float(rng.uniform(0.0, 1.0)), (0.0, 0.0), seed)
    out = {k: np.asarray(v) for k, v in rows.items()}
    out["wavelength_nm"] = np.asarray(wl)
    return out


def evaluate(model: TissueClassifier, data: dict[str, np.ndarray]) -> dict[str, Any]:
    """Accuracy on in-contact spectra (per class, and with OOD-flagged ones counted wrong), the
    false-OOD rate there, and the OOD recall on lifted and unknown-tissue spectra."""
    pred = model.predict(data["wavelength_nm"], data["mu"])
    contact = data["kind"] == "contact"
    correct = pred.label == data["label"]
    per_class = {c: float(correct[contact & (data["label"] == c)].mean()) for c in model.classes
                 if c not in model.ood_classes}
    lifted = data["kind"] == "lifted"
    h = data["height_mm"]
    return {
        "n": {"contact": int(contact.sum()), "lifted": int(lifted.sum()),
              "unknown": int((data["kind"] == "unknown").sum())},
        "accuracy": float(correct[contact].mean()),
        "accuracy_not_ood": float((correct & ~pred.ood)[contact].mean()),
        "accuracy_per_class": per_class,
        "false_ood_rate_contact": float(pred.ood[contact].mean()),
        "ood_recall_lifted_ge_3mm": float(pred.ood[lifted & (h >= 3.0)].mean()),
        "ood_recall_lifted_3_5mm": float(pred.ood[lifted & (h >= 3.0) & (h < 5.0)].mean()),
        "ood_recall_unknown_tissue": float(pred.ood[data["kind"] == "unknown"].mean()),
    }


def train(out: str | Path, cfg: DataConfig | None = None, *, n_components: int = 12,
          command: str = "") -> dict[str, Any]:
    """Generate training and test spectra, fit, score; write ``out`` (``.npz``) and its ``.json``."""
    cfg = cfg or DataConfig()
    t0 = time.monotonic()
    train_data = generate(TRAIN_SEEDS, cfg, rng_seed=1, training=True)
    test_data = generate(TEST_SEEDS, replace(cfg, per_tissue=cfg.per_tissue // 2), rng_seed=2)
    t_gen = time.monotonic() - t0
    contact = train_data["kind"] == "contact"
    use = contact | (train_data["kind"] == "lifted")
    labels = np.where(contact, train_data["label"], AIR)[use]
    x = features(train_data["wavelength_nm"], train_data["mu"][use])
    model = fit(x, labels, n_components=n_components, ood_classes=(AIR,))
    metrics = {
        "train": evaluate(model, train_data),
        "test": evaluate(model, test_data),
        "classes": model.classes,
        "sim_seeds": {"train": list(TRAIN_SEEDS), "test": list(TEST_SEEDS)},
        "pipeline": f"log-spectrum on {len(features(train_data['wavelength_nm'], train_data['mu'][:1])[0])} features"
                    f" -> StandardScaler -> PCA({n_components}) -> LogisticRegression (tissues + air); OOD: class air,"
                    " or Mahalanobis to the predicted class and PCA residual, thresholds per class at"
                    " its 99.5 % training quantile x 1.5",
        "thresholds": {c: {"mahalanobis": float(model.maha_threshold[i]),
                           "residual": float(model.residual_threshold[i])} for i, c in enumerate(model.classes)},
        "data": {k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.__dict__.items()},
        "generate_s": round(t_gen, 1),
        "total_s": round(time.monotonic() - t0, 1),
        "command": command,
    }
    model.meta = metrics
    path = model.save(out)
    import json

    Path(str(path) + ".json").write_text(json.dumps(metrics, indent=2, sort_keys=True) + "\n")
    return metrics
