"""The exported networks beside the checkpoints: fresh against them, refused when stale, and the
service's runtime path loads and runs them without importing torch."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from common.errors import ConfigError
from services.perception.config import PerceptionConfig
from services.perception.runtime import KINDS, ExportInfo, check_fresh, load_networks, staleness

MODELS = Path(__file__).resolve().parents[3] / "models" / "perception"


@pytest.mark.parametrize("kind", KINDS)
def test_every_shipped_export_is_fresh_against_its_checkpoint(kind) -> None:
    assert (MODELS / f"{kind}.pt").exists()
    info = ExportInfo.read(MODELS, kind)
    assert info.checkpoint == f"{kind}.pt"
    assert staleness(MODELS, kind) is None, f"rebuild with `drs perception export` ({staleness(MODELS, kind)})"


def test_shipped_exports_stay_small() -> None:
    sizes = {k: (MODELS / f"{k}.onnx").stat().st_size for k in KINDS}
    assert sum(sizes.values()) < 10_000_000, sizes


@pytest.fixture()
def models_copy(tmp_path) -> Path:
    out = tmp_path / "models"
    shutil.copytree(MODELS, out)
    return out


def test_a_changed_checkpoint_makes_its_export_stale_and_the_service_refuses_it(models_copy) -> None:
    ckpt = models_copy / "light.pt"
    ckpt.write_bytes(ckpt.read_bytes() + b"\0")  # any change of the file
    assert "light.pt changed" in (staleness(models_copy, "light") or "")
    assert staleness(models_copy, "tip") is None
    with pytest.raises(ConfigError, match="drs perception export"):
        check_fresh(models_copy, ["tip", "light"])
    with pytest.raises(ConfigError, match="stale export"):
        load_networks(PerceptionConfig(models_dir=str(models_copy)))


def test_an_onnx_file_other_than_the_one_described_is_stale(models_copy) -> None:
    (models_copy / "tip.onnx").write_bytes((MODELS / "tip_fine.onnx").read_bytes())
    assert "not the file" in (staleness(models_copy, "tip") or "")


def test_a_missing_export_names_the_command_that_makes_it(models_copy) -> None:
    (models_copy / "height.onnx").unlink()
    with pytest.raises(ConfigError, match="drs perception export"):
        load_networks(PerceptionConfig(models_dir=str(models_copy)))


def test_export_check_exits_1_on_a_stale_export(models_copy) -> None:
    from drs_scan.cli import main

    assert main(["perception", "export", "--check", "--models", str(models_copy)]) == 0
    info = json.loads((models_copy / "tip.onnx.json").read_text())
    info["checkpoint_sha256"] = "0" * 64
    (models_copy / "tip.onnx.json").write_text(json.dumps(info))
    assert main(["perception", "export", "--check", "--models", str(models_copy)]) == 1


def test_a_provider_the_build_lacks_is_a_clear_error() -> None:
    with pytest.raises(ConfigError, match="onnxruntime-gpu"):
        load_networks(PerceptionConfig(models_dir=str(MODELS), providers=["CUDAExecutionProvider"]))


def test_an_unknown_runtime_is_refused() -> None:
    with pytest.raises(ConfigError, match="runtime must be one of"):
        PerceptionConfig(runtime="tensorflow")


NO_TORCH = """
import sys, numpy as np
from common.bus import FakeBus
from services.perception.config import PerceptionConfig
from services.perception.service import bootstrap
from services.perception.spectral import SpectralBaseline
cfg = PerceptionConfig(models_dir=sys.argv[1])
svc = bootstrap(cfg, bus=FakeBus())
res = svc.estimator.scene(np.zeros((480, 640, 3), np.uint8))
h = svc.estimator.wrist(np.zeros((120, 160), np.uint8))
base = SpectralBaseline.load(sys.argv[1])
y = base.predict_mm(np.linspace(400, 800, 50), np.ones((3, 50)))
assert np.isfinite(h) and y.shape == (3,) and np.all(np.isfinite(y))
print(svc.estimator.nets.runtime, "torch" in sys.modules)
"""


def test_the_service_runs_its_networks_without_importing_torch() -> None:
    out = subprocess.run([sys.executable, "-c", NO_TORCH, str(MODELS)], capture_output=True, text=True, timeout=120,
                         cwd=MODELS.parents[1])
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["onnxruntime", "CPUExecutionProvider", "False"]
