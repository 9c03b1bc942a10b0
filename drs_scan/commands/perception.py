"""Perception commands: data sets from the twin, training, evaluation and the benchmark.

- ``drs dataset generate``: scene and wrist data sets from the MuJoCo twin (in-process); labels
  come from the twin's truth, which is why this lives here and not in ``services/perception``
  (the service never sees truth);
- ``drs train tip|tip_fine|light|height|spectral|all``: train from scratch, write
  ``models/perception/<task>.pt`` and ``train_<task>.json``;
- ``drs perception eval --json FILE``: metrics on the held-out samples (in the service's runtime);
- ``drs perception export``: the checkpoints as ONNX files beside them (``services.perception.export``);
- ``drs bench perception`` is in :mod:`.perception_bench`.
"""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import time
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

DEFAULT_DATA = "data/perception"
DEFAULT_MODELS = "models/perception"
TEST_SAMPLES = ["lamb_liver"]


def _child_subparsers(
    sub: argparse._SubParsersAction, name: str, help_text: str, dest: str
) -> argparse._SubParsersAction:
    """The subparsers of top-level command ``name`` (created here, or reused if another module
    registered ``name`` first)."""
    parser = sub.choices.get(name)
    if parser is None:
        parser = sub.add_parser(name, help=help_text)
    if parser._subparsers is not None:
        for action in parser._subparsers._group_actions:
            if isinstance(action, argparse._SubParsersAction):
                return action
    return parser.add_subparsers(dest=dest, required=True, metavar=dest.upper())


def _two_numbers(text: str, what: str = "") -> tuple[float, float]:
    """``LO,HI`` as two floats (argparse error otherwise)."""
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LO,HI (two numbers{what}), got {text!r}") from None
    return lo, hi


def _float_pair(text: str) -> tuple[float, float]:
    """argparse type of ``LO,HI`` (two numbers, 0 < LO <= HI: scale factors)."""
    lo, hi = _two_numbers(text)
    if not 0 < lo <= hi:
        raise argparse.ArgumentTypeError(f"expected 0 < LO <= HI, got {text!r}")
    return lo, hi


def _mm_range(text: str) -> tuple[float, float]:
    """argparse type of ``LO,HI`` millimetres (two numbers, LO < HI, negative allowed)."""
    lo, hi = _two_numbers(text, ", mm")
    if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
        raise argparse.ArgumentTypeError(f"expected finite LO < HI, got {text!r}")
    return lo, hi


_NOT_OPTIONS = {
    "func",
    "env",
    "log_level",
    "connect",
    "command",
    "dataset_command",
    "train_task",
    "perception_command",
    "bench",
    "task",
}


def _command_line(args: argparse.Namespace, *words: str) -> str:
    """The command that reproduces this run: ``drs <words>`` with every option spelled out."""
    parts = ["drs", *words]
    for key in sorted(vars(args)):
        value = getattr(args, key)
        if key in _NOT_OPTIONS or value is None or value is False or value == []:
            continue
        flag = "--" + key.replace("_", "-")
        if value is True:
            parts.append(flag)
        elif isinstance(value, tuple):  # e.g. --albedo-range LO,HI; =-1,1 so argparse reads a negative LO
            parts.append(f"{flag}={','.join(f'{v:g}' for v in value)}")
        elif isinstance(value, list):
            parts.extend(
                [flag, *(str(v) for v in value)] if key != "spec" else [x for v in value for x in (flag, str(v))]
            )
        else:
            parts.extend([flag, str(value)])
    return " ".join(shlex.quote(p) for p in parts)


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``dataset``, ``train``, ``perception`` and ``bench perception``."""
    ds = _child_subparsers(sub, "dataset", "data sets from the digital twin", "dataset_command")
    p = ds.add_parser("generate", help="scene and wrist data sets for perception, labelled from the twin")
    p.add_argument("--out", default=DEFAULT_DATA)
    p.add_argument("--n-scene", type=int, default=2500, help="scene frames in all (all splits)")
    p.add_argument("--n-wrist", type=int, default=10000, help="wrist frames in all (all splits)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--test-samples", nargs="+", default=TEST_SAMPLES, help="held-out samples (test split)")
    p.add_argument("--val-fraction", type=float, default=0.15)
    p.add_argument("--test-fraction", type=float, default=0.2, help="share of frames on the held-out samples")
    p.add_argument("--no-spectra", action="store_true", help="skip the spectra of the wrist frames")
    p.add_argument(
        "--albedo-range", type=_float_pair, default=None, metavar="LO,HI",
        help="training splits: scale each sample's colour by a factor in [LO, HI] per frame (e.g. 0.45,1.1 for "
        "darker and lighter tissue than the twin's samples); the held-out split is never changed",
    )
    p.add_argument(
        "--glow-range", type=_float_pair, default=None, metavar="LO,HI",
        help="training splits: scale the green and blue of each sample's light-spot colour by factors in "
        "[LO, HI] per frame (tissue absorbing more or less of the light); the held-out split is never changed",
    )
    p.add_argument(
        "--scene-height-range", type=_mm_range, default=None, metavar="LO,HI",
        help="scene frames: tip height above the surface drawn in [LO, HI] mm (e.g. -1,1 for frames in "
        "contact, where servo settles; all over the samples); default: half within -4..6 mm, half 6..50 mm",
    )
    p.add_argument(
        "--layout-shift", type=int, default=0, metavar="K",
        help="rotate the samples' places on the platform by K (the scene camera then sees the training samples "
        "where the held-out one lies by default; 0 = the twin's layout)",
    )
    p.set_defaults(func=cmd_generate)

    tr = _child_subparsers(sub, "train", "train networks", "train_task")
    for task in ("tip", "tip_fine", "light", "height", "spectral", "all"):
        p = tr.add_parser(task, help=f"train the {task} network" if task != "all" else "train every network")
        p.add_argument("--data", default=DEFAULT_DATA)
        p.add_argument("--extra-data", nargs="+", default=[], metavar="DIR",
                       help="more data sets whose train splits are added (validation stays on --data)")
        p.add_argument("--out", default=DEFAULT_MODELS)
        p.add_argument("--epochs", type=int, default=None)
        p.add_argument("--batch-size", type=int, default=None)
        p.add_argument("--lr", type=float, default=None)
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--device", default="cpu")
        p.add_argument("--threads", type=int, default=2)
        p.add_argument("--max-minutes", type=float, default=None, help="time budget per network")
        p.add_argument("--profile", default="slim", choices=["slim", "full"])
        p.add_argument("--width-mult", type=float, default=None)
        p.add_argument("--limit", type=int, default=0, help="use at most this many training frames")
        p.add_argument("--steps-per-epoch", type=int, default=0)
        p.add_argument(
            "--init", default="", metavar="CHECKPOINT", help="go on training from this checkpoint (its spec is kept)"
        )
        p.add_argument("--aug", type=float, default=None, help="appearance augmentation strength (1 = default)")
        p.add_argument("--hue-deg", type=float, default=None,
                       help="scene tasks: colour augmentation, hue rotation up to ± this (degrees)")
        p.add_argument("--dice-weight", type=float, default=None,
                       help="light: weight of a soft Dice loss added to BCE (default: the task's)")
        p.add_argument("--jitter-px", type=float, default=None, help="crop jitter of tip_fine / light training (px)")
        p.add_argument(
            "--spec",
            action="append",
            default=[],
            metavar="FIELD=VALUE",
            help="override a field of the network spec (YAML value), e.g. input_hw=[96,128]",
        )
        p.set_defaults(func=cmd_train, task=task)

    pc = _child_subparsers(sub, "perception", "perception tools", "perception_command")
    p = pc.add_parser("eval", help="metrics of the trained networks on held-out data")
    p.add_argument("--json", default=None, metavar="FILE")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--samples", nargs="*", default=None, help="samples to evaluate (default: the test split's)")
    p.add_argument("--split", default="test", choices=["train", "val", "test"])
    p.add_argument("--data", default=DEFAULT_DATA)
    p.add_argument("--models", default=DEFAULT_MODELS)
    p.add_argument("--device", default="cpu")
    p.add_argument("--runtime", default="onnxruntime", choices=["onnxruntime", "openvino", "torch"],
                   help="what runs the networks (default: the service's, the exported ONNX files)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--limit", type=int, default=0, help="evaluate at most this many scene frames")
    p.set_defaults(func=cmd_eval)

    p = pc.add_parser("ensemble", help="average separately trained height regressors into one checkpoint")
    p.add_argument("members", nargs="+", metavar="CHECKPOINT", help="single height checkpoints (same spec)")
    p.add_argument("--out", required=True, metavar="FILE",
                   help="the ensemble checkpoint, e.g. models/perception/height.pt")
    p.set_defaults(func=cmd_ensemble)

    p = pc.add_parser("export", help="export the checkpoints to ONNX beside them (the service's runtime files)")
    p.add_argument("--models", default=DEFAULT_MODELS)
    p.add_argument("--kinds", nargs="+", default=None, help="networks to export (default: every checkpoint there)")
    p.add_argument("--check", action="store_true", help="write nothing: exit 1 if an export is stale or missing")
    p.set_defaults(func=cmd_export)


# ---------------------------------------------------------------------------------- train / eval


# Per-task defaults (epochs, batch, lr, minutes): sized for 2 shared CPU cores.
TASK_DEFAULTS: dict[str, dict[str, Any]] = {
    "tip": {"epochs": 60, "batch_size": 32, "lr": 2e-3, "max_minutes": 12.0},
    "tip_fine": {"epochs": 60, "batch_size": 64, "lr": 2e-3, "max_minutes": 8.0},
    "light": {"epochs": 40, "batch_size": 32, "lr": 2e-3, "max_minutes": 10.0, "photometric": 2.0},
    "height": {"epochs": 60, "batch_size": 64, "lr": 2e-3, "max_minutes": 12.0},
    "spectral": {"epochs": 60, "batch_size": 64, "lr": 2e-3, "max_minutes": 4.0},
}


def cmd_train(args: argparse.Namespace) -> int:
    """``drs train <task>``: train one network (or all) and write its checkpoint and report."""
    import yaml

    from common.errors import ConfigError
    from services.perception.training import TrainConfig, train

    overrides = {}
    for item in args.spec:
        if "=" not in item:
            raise ConfigError(f"--spec {item!r} is not FIELD=VALUE")
        k, v = item.split("=", 1)
        overrides[k.strip()] = yaml.safe_load(v)
    tasks = list(TASK_DEFAULTS) if args.task == "all" else [args.task]
    for task in tasks:
        d = TASK_DEFAULTS[task]
        cfg = TrainConfig(
            data_dir=args.data,
            extra_data_dirs=tuple(args.extra_data),
            out_dir=args.out,
            seed=args.seed,
            device=args.device,
            num_threads=args.threads,
            epochs=args.epochs or d["epochs"],
            batch_size=args.batch_size or d["batch_size"],
            lr=args.lr or d["lr"],
            max_minutes=args.max_minutes or d["max_minutes"],
            profile=args.profile,
            width_mult=args.width_mult,
            limit=args.limit,
            steps_per_epoch=args.steps_per_epoch,
            command=_command_line(args, "train", task),
            overrides=overrides,
            init_from=args.init,
        )
        cfg.photometric = args.aug if args.aug is not None else d.get("photometric", 1.0)
        cfg.hue_deg = args.hue_deg if args.hue_deg is not None else d.get("hue_deg", 0.0)
        cfg.dice_weight = args.dice_weight if args.dice_weight is not None else d.get("dice_weight", 0.0)
        if args.jitter_px is not None:
            cfg.tip_jitter_px = cfg.light_jitter_px = args.jitter_px
        report = train(task, cfg)
        path = Path(args.out) / f"train_{task}.json"
        path.write_text(json.dumps(report, indent=2, sort_keys=True, default=float) + "\n")
        last = report["history"][-1] if report["history"] else {}
        print(
            f"{task}: {report['path']} ({report['size_bytes'] / 1e6:.2f} MB, {report['params']} params, "
            f"{report['train_s']} s) best val {report['best_val_score']:.4f} last {last}"
        )
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    """``drs perception eval``: metrics on held-out data; prints (and writes) JSON."""
    from services.perception.config import PerceptionConfig
    from services.perception.evaluation import check_targets, evaluate
    from services.perception.pipeline import Pipeline

    cfg = PerceptionConfig(device=args.device, models_dir=args.models, num_threads=args.threads,
                           runtime=args.runtime)
    pipe = Pipeline.from_config(cfg)
    t0 = time.monotonic()
    metrics = evaluate(
        pipe,
        models_dir=args.models,
        data_dir=args.data,
        split=args.split,
        samples=args.samples,
        limit=args.limit,
        cfg=cfg,
    )
    result = {
        "command": _command_line(args, "perception", "eval"),
        "seed": args.seed,
        "runtime": pipe.nets.runtime,
        "models": args.models,
        "data": args.data,
        "eval_s": round(time.monotonic() - t0, 1),
        **metrics,
        "targets_met": check_targets(metrics),
    }
    text = json.dumps(result, indent=2, sort_keys=True)
    print(text)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """``drs perception export``: ``<kind>.onnx`` + ``<kind>.onnx.json`` beside each checkpoint
    (``--check``: only report, exit 1 if any is stale or missing)."""
    from common.errors import ConfigError
    from services.perception.runtime import KINDS, staleness

    if args.check:
        kinds = args.kinds or [k for k in KINDS if (Path(args.models) / f"{k}.pt").exists()]
        bad = []
        for k in kinds:
            try:
                why = staleness(args.models, k)
            except ConfigError as exc:
                why = str(exc)
            if why:
                bad.append(why)
            print(f"{k}: {why or 'up to date'}")
        return 1 if bad else 0
    from services.perception.export import export_all

    for info in export_all(args.models, args.kinds, command=_command_line(args, "perception", "export")):
        size = (Path(args.models) / f"{info.kind}.onnx").stat().st_size
        print(f"{info.kind}: {args.models}/{info.kind}.onnx ({size / 1e6:.2f} MB, input {info.input_shape}, "
              f"checkpoint {info.checkpoint_sha256[:12]})")
    return 0


def cmd_ensemble(args: argparse.Namespace) -> int:
    """``drs perception ensemble``: one height checkpoint that averages the given members."""
    from services.perception import checkpoint

    if any(Path(m).resolve() == Path(args.out).resolve() for m in args.members):
        from common.errors import ConfigError

        raise ConfigError(f"--out {args.out} is also a member: write the ensemble to another file")
    model, spec = checkpoint.ensemble(args.members, args.out)
    n = sum(p.numel() for p in model.parameters())
    print(f"{args.out}: height ensemble of {spec.members} ({n} params) from {' '.join(args.members)}")
    return 0


# ---------------------------------------------------------------------------------- data sets


def cmd_generate(args: argparse.Namespace) -> int:
    """``drs dataset generate``: render and label the perception data sets."""
    from services.perception.dataset import write_meta

    t0 = time.monotonic()
    gen = TwinDataGenerator(seed=args.seed, spectra=not args.no_spectra, albedo_range=args.albedo_range,
                            layout_shift=args.layout_shift, glow_range=args.glow_range,
                            scene_height_range_mm=args.scene_height_range)
    try:
        plan = gen.plan(args.test_samples, args.n_scene, args.n_wrist, args.val_fraction, args.test_fraction)
        counts = gen.run(args.out, plan)
    finally:
        gen.close()
    write_meta(
        args.out,
        {
            "generator": "drs dataset generate",
            "command": _command_line(args, "dataset", "generate"),
            "seed": args.seed,
            "samples": plan["samples"],
            "counts": counts,
            "twin": gen.describe(),
            "generate_s": round(time.monotonic() - t0, 1),
        },
    )
    print(f"drs: data set in {args.out}: {counts} ({time.monotonic() - t0:.0f} s)")
    return 0


class TwinDataGenerator:
    """Renders labelled frames from the MuJoCo twin (in-process).

    Scene frames: for each frame the twin is randomised (lighting, texture, camera jitter), a
    sample is chosen, and the tip is placed straight down at a random point over it, from 4 mm
    pressed in to 50 mm above the surface (half the frames within 6 mm of contact; or in
    ``scene_height_range_mm``). Labels: tip
    point (projected probe-tip centre) and box (visible tip end), light mask (the whole light
    decal: a segmentation render without the arm and probe, so the part of the spot the probe
    hides from the camera is labelled too, and the mask's centre is where the light meets the
    tissue rather than the centre of its visible crescent).

    Wrist frames follow the seed's protocol: episodes of vertical sweeps, probe straight down,
    from 10 mm pressed in to 40 mm above the contact plane (half the heights within ±5 mm),
    each frame labelled with the truth contact height and, from the spectro sim model, the
    calibrated DRS spectrum at that height.
    """

    LIGHT_LABEL = "whole"
    """What the scene sets' light masks cover (``services.perception.dataset.LIGHT_LABELS``)."""

    def __init__(
        self,
        seed: int,
        spectra: bool = True,
        albedo_range: tuple[float, float] | None = None,
        layout_shift: int = 0,
        glow_range: tuple[float, float] | None = None,
        scene_height_range_mm: tuple[float, float] | None = None,
    ) -> None:
        from services.robot_io.sim import MujocoTwin
        from services.robot_io.sim.config import TwinConfig, shifted_layout

        self.rng = np.random.default_rng(seed)
        self.seed = seed
        self.albedo_range = albedo_range
        self.glow_range = glow_range
        self.layout_shift = layout_shift
        self.scene_height_range_mm = scene_height_range_mm
        self.twin = MujocoTwin(TwinConfig(samples=shifted_layout(TwinConfig().samples, layout_shift)))
        self.twin.reset(seed=seed)
        self.spectro = _SpectraModel(seed) if spectra else None

    def close(self) -> None:
        """Release the renderers."""
        close = getattr(self.twin, "close", None)
        if close is not None:
            close()

    def describe(self) -> dict[str, Any]:
        """Settings worth recording in meta.json."""
        return {
            "class": type(self.twin).__name__,
            "samples": list(self.twin.sample_ids),
            "spectra": self.spectro is not None,
            "albedo_range": list(self.albedo_range) if self.albedo_range is not None else None,
            "layout_shift": self.layout_shift,
            "glow_range": list(self.glow_range) if self.glow_range is not None else None,
            "scene_height_range_mm": list(self.scene_height_range_mm) if self.scene_height_range_mm else None,
            "light_label": self.LIGHT_LABEL,
            "scene_decal_on_sight_line": self.twin.cfg.light.scene_decal_on_sight_line,
        }

    def plan(
        self, test_samples: list[str], n_scene: int, n_wrist: int, val_fraction: float, test_fraction: float
    ) -> dict[str, Any]:
        """How many frames of each split, on which samples."""
        from common.errors import ConfigError

        all_ids = list(self.twin.sample_ids)
        unknown = sorted(set(test_samples) - set(all_ids))
        if unknown:
            raise ConfigError(f"unknown test samples {unknown} (the twin has {all_ids})")
        train_ids = [s for s in all_ids if s not in test_samples]
        n_test_s, n_test_w = int(round(n_scene * test_fraction)), int(round(n_wrist * test_fraction))
        n_val_s = int(round((n_scene - n_test_s) * val_fraction))
        n_val_w = int(round((n_wrist - n_test_w) * val_fraction))
        return {
            "samples": {"train": train_ids, "val": train_ids, "test": list(test_samples)},
            "scene": {"train": n_scene - n_test_s - n_val_s, "val": n_val_s, "test": n_test_s},
            "wrist": {"train": n_wrist - n_test_w - n_val_w, "val": n_val_w, "test": n_test_w},
        }

    def run(self, out: str, plan: dict[str, Any]) -> dict[str, Any]:
        """Render every split; returns the frame counts."""
        counts: dict[str, Any] = {"scene": {}, "wrist": {}}
        for split in ("train", "val", "test"):
            counts["scene"][split] = self.scene_split(out, split, plan["samples"][split], plan["scene"][split])
            counts["wrist"][split] = self.wrist_split(out, split, plan["samples"][split], plan["wrist"][split])
        return counts

    # -------------------------------------------------------------- scene

    def _random_xy(self, sample: str, margin_m: float = 0.008) -> tuple[float, float]:
        g = self.twin.samples[sample]
        lim = g.half_size_m - margin_m
        cx, cy = g.centre_xy_m
        return cx + float(self.rng.uniform(-lim, lim)), cy + float(self.rng.uniform(-lim, lim))

    def _platform_xy(self, allowed: list[str]) -> tuple[float, float]:
        """A point anywhere over the samples and the platform between them, but not over a
        sample outside ``allowed`` (held-out samples never reach the training splits)."""
        cs = np.array([g.centre_xy_m for g in self.twin.samples.values()])
        half = max(g.half_size_m for g in self.twin.samples.values())
        lo, hi = cs.min(axis=0) - half, cs.max(axis=0) + half
        while True:
            x, y = float(self.rng.uniform(lo[0], hi[0])), float(self.rng.uniform(lo[1], hi[1]))
            if self.twin.sample_at(x, y) in ("", *allowed):
                return x, y

    def _randomize(self, split: str) -> None:
        """Randomise the twin for the next frame (albedo and glow only outside the held-out split)."""
        if split == "test":
            self.twin.randomize(self.rng)
        else:
            self.twin.randomize(self.rng, albedo_range=self.albedo_range, glow_range=self.glow_range)

    def _place(self, x: float, y: float, height_mm: float) -> None:
        z = self.twin.surface_z_m(x, y) + height_mm / 1000.0
        self.twin.place_tip(np.array([x, y, z]))

    def _labels(self) -> tuple[np.ndarray, Any]:
        """(whole light mask, tip box) from the twin's segmentation renders."""
        lab = self.twin.scene_labels(whole_spot=True)
        return lab.whole_light_mask(), lab.tip_box_px

    def scene_split(self, out: str, split: str, samples: list[str], n: int) -> int:
        """Render ``n`` scene frames of ``samples`` into ``out/scene/<split>`` (training splits:
        15 % of the frames anywhere over the platform)."""
        from tqdm import tqdm

        from services.perception.dataset import SceneWriter

        writer = SceneWriter(out, split, light_label=self.LIGHT_LABEL)
        shape = (480, 640)
        for i in tqdm(range(n), desc=f"scene {split}"):
            self._randomize(split)
            h = self._scene_height_mm()
            # training frames over the bare platform too, but not for in-contact sets (the probe
            # cannot press into the rigid platform: its tip would be hidden inside it)
            anywhere = split != "test" and self.scene_height_range_mm is None and self.rng.random() < 0.15
            xy = self._platform_xy(samples) if anywhere else self._random_xy(samples[i % len(samples)])
            self._place(*xy, h)
            rgb = self.twin.cameras["scene"].grab()
            shape = rgb.shape[:2]
            truth = self.twin.truth()
            mask, box = self._labels()
            tip = np.asarray(truth.tip_px, float)
            visible = box is not None and bool(0 <= tip[0] < rgb.shape[1] and 0 <= tip[1] < rgb.shape[0])
            box_arr = np.asarray(box if box is not None else (np.nan,) * 4, float)
            writer.add(
                rgb,
                tip_px=tip,
                tip_box_px=box_arr,
                tip_visible=visible,
                mask=mask,
                sample=truth.sample_id or "platform",
            )
        return writer.close(shape)

    def _scene_height_mm(self) -> float:
        """Tip height above the surface for one scene frame (mm)."""
        if self.scene_height_range_mm is not None:
            return float(self.rng.uniform(*self.scene_height_range_mm))
        near = self.rng.random() < 0.5
        return float(self.rng.uniform(-4.0, 6.0) if near else self.rng.uniform(6.0, 50.0))

    # -------------------------------------------------------------- wrist

    def wrist_split(self, out: str, split: str, samples: list[str], n: int) -> int:
        """Render ``n`` wrist frames in vertical-sweep episodes into ``out/wrist/<split>.npz``."""
        from tqdm import tqdm

        from services.perception.dataset import WristSet, save_wrist

        if n == 0:
            return 0  # nothing written: a scene-only data set
        per_episode = 40
        images: list[np.ndarray] = []
        heights: list[float] = []
        names: list[str] = []
        spectra: list[np.ndarray] = []
        bar = tqdm(total=n, desc=f"wrist {split}")
        ep = 0
        while len(images) < n:
            sample = samples[ep % len(samples)]
            self._randomize(split)
            x, y = self._random_xy(sample)
            k = min(per_episode, n - len(images))
            hs = np.where(self.rng.random(k) < 0.5, self.rng.uniform(-5.0, 5.0, k), self.rng.uniform(-10.0, 40.0, k))
            hs = np.sort(hs) if ep % 2 == 0 else np.sort(hs)[::-1]  # upward and downward sweeps
            for h in hs:
                self._place(x, y, float(h))
                grey = self.twin.cameras["wrist"].grab()
                truth = self.twin.truth()
                images.append(grey if grey.ndim == 2 else grey[..., 0])
                heights.append(truth.contact_height_mm)
                names.append(sample)
                if self.spectro is not None:
                    spectra.append(self.spectro.spectrum(truth, self.twin.surface_xy_m()))
                bar.update(1)
            ep += 1
        bar.close()
        wl = self.spectro.wavelength_nm if self.spectro is not None else None
        ws = WristSet(
            np.stack(images), np.asarray(heights), np.asarray(names), np.stack(spectra) if spectra else None, wl
        )
        save_wrist(out, split, ws)
        return len(images)


class _SpectraModel:
    """Calibrated spectra from the spectro service's simulated spectrometer (dark and white
    references taken once, then ``mu_drs`` processed as the seed does)."""

    def __init__(self, seed: int) -> None:
        from services.spectro.config import SimSpectrometerConfig
        from services.spectro.processing import SpectralProcessor
        from services.spectro.sim import SimSpectrometer

        self.sim = SimSpectrometer(SimSpectrometerConfig(seed=seed))
        self.proc = SpectralProcessor(self.sim.info.wavelength_nm)
        with self.sim.reference_conditions("dark"):
            self.dark = self.sim.read_counts()
        with self.sim.reference_conditions("white"):
            self.white = self.sim.read_counts()
        self.wavelength_nm = np.asarray(self.proc.process(self.white, self.dark, self.white).wavelength_nm)

    def spectrum(self, truth: Any, surface_xy_m: tuple[float, float]) -> np.ndarray:
        """``mu_drs`` at the truth contact state (``surface_xy_m``: tip in the sample's frame)."""
        xy_mm = (surface_xy_m[0] * 1000.0, surface_xy_m[1] * 1000.0)
        self.sim.set_contact(truth.sample_id, float(truth.contact_height_mm), float(truth.contact_force_n), xy_mm)
        raw = self.sim.read_counts()
        return np.asarray(self.proc.process(raw, self.dark, self.white).mu_drs, np.float32).reshape(-1)
