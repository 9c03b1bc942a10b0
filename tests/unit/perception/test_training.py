"""The training loop on a tiny synthetic set: a few steps, the loss falls, checkpoints load."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from services.perception import checkpoint
from services.perception.synthetic import write_synthetic
from services.perception.training import (
    TrainConfig,
    _load_scene,
    _load_wrist,
    colour_jitter,
    dice_jaccard,
    height_metrics,
    light_offset,
    soft_dice_loss,
    train,
)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("syn")
    write_synthetic(root, n_scene=10, n_wrist=48, seed=1)
    return root


SMALL = {
    "tip": {"input_hw": [48, 64]},
    "light": {"crop_hw": [64, 64]},
    "height": {"input_hw": [32, 32], "crop_yxhw": []},
}


def _cfg(tiny, out, task="", **kw) -> TrainConfig:
    # max_minutes far above what the steps take: the learning-rate schedule then follows the steps,
    # not the wall clock (a loaded machine would otherwise shorten it and the loss barely fall)
    args = dict(data_dir=str(tiny), out_dir=str(out), epochs=3, batch_size=8, lr=3e-3, max_minutes=60.0,
                steps_per_epoch=8, seed=0, overrides=SMALL.get(task, {}))
    args.update(kw)
    return TrainConfig(**args)


@pytest.mark.parametrize("task", ["tip", "light", "height"])
def test_loss_falls_over_a_few_steps(task, tiny, tmp_path) -> None:
    report = train(task, _cfg(tiny, tmp_path, task, epochs=4))
    losses = [h["loss"] for h in report["history"]]
    assert len(losses) == 4
    assert losses[-1] < 0.95 * losses[0]
    net, spec, meta = checkpoint.load(report["path"])
    assert meta["best_val_score"] == report["best_val_score"]
    json.dumps(report, default=float)  # the report is JSON-able


def test_light_trains_with_the_dice_loss_and_the_colour_augmentation(tiny, tmp_path) -> None:
    report = train("light", _cfg(tiny, tmp_path, "light", epochs=4, dice_weight=1.0, hue_deg=30.0))
    losses = [h["loss"] for h in report["history"]]
    assert losses[-1] < 0.95 * losses[0]


def test_colour_jitter_keeps_grey_and_the_mean_level_but_moves_the_tint() -> None:
    rng = np.random.default_rng(0)
    grey = torch.full((4, 3, 8, 8), 0.4)
    assert torch.allclose(colour_jitter(grey, rng, 30.0), grey, atol=1e-6)
    tint = torch.tensor([0.6, 0.3, 0.2]).view(1, 3, 1, 1).expand(4, 3, 8, 8).contiguous()
    out = colour_jitter(tint, rng, 30.0)
    assert torch.allclose(out.mean(1), tint.mean(1), atol=1e-5)  # rotation about grey keeps the level
    assert float((out - tint).abs().max()) > 0.02  # ... and changes the colour
    assert torch.equal(colour_jitter(tint, rng, 0.0), tint)  # off
    one = torch.rand(2, 1, 8, 8)
    assert torch.equal(colour_jitter(one, rng, 30.0), one)  # grey images untouched


def test_soft_dice_loss_weighs_a_small_spot_like_a_large_one() -> None:
    def crop(radius: int) -> torch.Tensor:
        yy, xx = torch.meshgrid(torch.arange(64), torch.arange(64), indexing="ij")
        return (((yy - 32) ** 2 + (xx - 32) ** 2) <= radius**2).float()[None]

    def shrunk_by_one(radius: int) -> torch.Tensor:  # logits of a prediction one pixel short of the rim
        return (crop(radius - 1) * 20 - 10)

    small, large = (float(soft_dice_loss(shrunk_by_one(r), crop(r))) for r in (6, 24))
    assert small > 3 * large  # the rim of a small spot is a large share of it
    assert float(soft_dice_loss(crop(10) * 20 - 10, crop(10))) < 1e-3  # exact prediction
    assert float(soft_dice_loss(torch.full((1, 64, 64), -20.0), torch.zeros(1, 64, 64))) < 1e-3  # none, none


def test_spectral_baseline_trains_and_stores_its_normalisation(tiny, tmp_path) -> None:
    report = train("spectral", _cfg(tiny, tmp_path, epochs=2))
    _, spec, meta = checkpoint.load(report["path"])
    assert len(meta["norm"]["mean"]) == spec.n_bins


def test_light_crop_offset_covers_the_light_extent(tiny) -> None:
    from services.perception.dataset import load_scene

    s = load_scene(tiny, "train")
    du, dv = light_offset(s, np.arange(len(s)))
    assert 0 <= dv <= 12  # synthetic light sits 0-10 px below the tip
    assert abs(du) <= 3


def test_metrics_helpers() -> None:
    a = np.zeros((4, 4), bool)
    a[:2] = True
    b = np.zeros((4, 4), bool)
    b[1:3] = True
    assert dice_jaccard(a, b) == (0.5, 1 / 3)
    assert dice_jaccard(np.zeros((2, 2), bool), np.zeros((2, 2), bool)) == (1.0, 1.0)
    m = height_metrics(np.array([0.1, 10.0, -4.0]), np.array([0.0, 12.0, -4.5]))
    assert m["mae_mm_near"] == pytest.approx(0.3) and m["mae_mm"] == pytest.approx((0.1 + 2 + 0.5) / 3)


@pytest.mark.parametrize("kind", ["tip", "light", "height", "height_ensemble"])
def test_fused_networks_give_the_same_outputs(kind) -> None:
    import dataclasses

    import torch

    from services.perception.checkpoint import SPEC_TYPES, build
    from services.perception.torch_nets import fuse_for_inference

    torch.manual_seed(0)
    if kind == "height_ensemble":  # members fused one by one
        kind, spec = "height", dataclasses.replace(SPEC_TYPES["height"](), members=2)
        net = build(kind, spec).eval()
    else:
        net = build(kind, SPEC_TYPES[kind]()).eval()
    for m in net.modules():  # non-trivial batch-norm statistics, so the folding matters
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    shape = (1, 1 if kind == "height" else 3, 64, 64)
    x = torch.rand(shape)
    fused = fuse_for_inference(net)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fused.modules())
    with torch.inference_mode():
        assert torch.allclose(net(x), fused(x), atol=1e-4, rtol=1e-4)


def test_extra_data_sets_add_to_the_training_split_only(tiny, tmp_path) -> None:
    extra = tmp_path / "extra"
    write_synthetic(extra, n_scene=10, n_wrist=48, seed=5)
    base, more = TrainConfig(data_dir=str(tiny)), TrainConfig(data_dir=str(tiny), extra_data_dirs=(str(extra),))
    for load in (_load_scene, _load_wrist):
        n_extra = len(load(TrainConfig(data_dir=str(extra)), "train"))
        assert n_extra > 0
        assert len(load(more, "train")) == len(load(base, "train")) + n_extra
        assert len(load(more, "val")) == len(load(base, "val"))  # validation stays on --data
