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
