"""Checkpoints: round trip, their own spec, clear errors."""

from __future__ import annotations

import pytest
import torch

from common.errors import ConfigError
from services.perception import checkpoint
from services.perception.config import HeightSpec, LightSpec


def test_round_trip_rebuilds_the_network_from_its_own_spec(tmp_path) -> None:
    spec = HeightSpec(width_mult=0.125, input_hw=[32, 32])
    net = checkpoint.build("height", spec).eval()
    path = tmp_path / "height.pt"
    checkpoint.save(path, "height", spec, net, {"note": "x"})
    back, spec2, meta = checkpoint.load(path)
    assert spec2 == spec and meta == {"note": "x"}
    x = torch.rand(2, 1, 32, 32)
    with torch.no_grad():
        assert torch.allclose(net(x), back(x), rtol=1e-2, atol=1e-3)  # float16 storage


def test_float32_storage_is_exact(tmp_path) -> None:
    spec = LightSpec(width_mult=0.125)
    net = checkpoint.build("light", spec).eval()
    checkpoint.save(tmp_path / "l.pt", "light", spec, net, half=False)
    back, _, _ = checkpoint.load(tmp_path / "l.pt")
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        assert torch.equal(net(x), back(x))


def test_missing_and_mismatched_checkpoints_raise_config_errors(tmp_path) -> None:
    with pytest.raises(ConfigError, match="drs train"):
        checkpoint.load(tmp_path / "nope.pt")
    spec = HeightSpec(width_mult=0.125)
    state = checkpoint.build("height", HeightSpec(width_mult=0.25)).state_dict()
    torch.save({"kind": "height", "spec": vars(spec), "state_dict": state, "meta": {}}, tmp_path / "bad.pt")
    with pytest.raises(ConfigError, match="do not fit"):
        checkpoint.load(tmp_path / "bad.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError):
        checkpoint.load(tmp_path / "junk.pt")


def _member(tmp_path, name: str, seed: int, spec: HeightSpec) -> str:
    torch.manual_seed(seed)
    net = checkpoint.build("height", spec).eval()
    path = tmp_path / f"{name}.pt"
    checkpoint.save(path, "height", spec, net, {"command": f"train {name}"})
    return str(path)


def test_height_ensemble_is_the_mean_of_its_members_and_loads_like_a_single_net(tmp_path) -> None:
    spec = HeightSpec(width_mult=0.125, input_hw=[32, 32])
    paths = [_member(tmp_path, n, s, spec) for n, s in (("a", 1), ("b", 2), ("c", 3))]
    checkpoint.ensemble(paths, tmp_path / "height.pt")
    ens, ens_spec, meta = checkpoint.load(tmp_path / "height.pt")
    assert ens_spec.members == 3 and ens_spec.input_hw == [32, 32]
    assert [m["source"] for m in meta["members"]] == paths
    assert meta["members"][1]["meta"] == {"command": "train b"}
    x = torch.rand(4, 1, 32, 32)
    with torch.no_grad():
        singles = torch.stack([checkpoint.load(p)[0](x) for p in paths])
        out = ens(x)
    assert out.shape == (4,)
    assert torch.allclose(out, singles.mean(0), atol=1e-5)
    assert not torch.allclose(out, singles[0], atol=1e-3)  # the members differ: a real average


def test_ensemble_refuses_mixed_specs_kinds_and_nested_ensembles(tmp_path) -> None:
    spec = HeightSpec(width_mult=0.125, input_hw=[32, 32])
    a = _member(tmp_path, "a", 1, spec)
    b = _member(tmp_path, "b", 2, HeightSpec(width_mult=0.125, input_hw=[48, 48]))
    with pytest.raises(ConfigError, match="share one spec"):
        checkpoint.ensemble([a, b], tmp_path / "x.pt")
    with pytest.raises(ConfigError, match="two or more"):
        checkpoint.ensemble([a], tmp_path / "x.pt")
    light = LightSpec(width_mult=0.125)
    checkpoint.save(tmp_path / "light.pt", "light", light, checkpoint.build("light", light))
    with pytest.raises(ConfigError, match="not a height checkpoint"):
        checkpoint.ensemble([a, str(tmp_path / "light.pt")], tmp_path / "x.pt")
    checkpoint.ensemble([a, _member(tmp_path, "c", 3, spec)], tmp_path / "e.pt")
    with pytest.raises(ConfigError, match="already an ensemble"):
        checkpoint.ensemble([a, str(tmp_path / "e.pt")], tmp_path / "x.pt")
