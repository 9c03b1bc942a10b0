"""Each shipped ONNX export gives the PyTorch module's output within 1e-4 on a fixed batch of
frames rendered by the twin (seed 3, the held-out sample, as ``drs dataset generate`` renders
its test split): the inputs the pipeline gives each network (the resized frame for the coarse
tip stage, full-resolution squares at the labelled tip for the fine stage, crops at the
labelled light for the UNet, the wrist crop for the height ensemble, calibrated spectra for the
spectral baseline). Every runtime the service can select that reads the exports is checked."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from services.perception.config import PerceptionConfig

pytestmark = [pytest.mark.integration, pytest.mark.timeout(600)]
MODELS = Path(__file__).resolve().parents[2] / "models" / "perception"
ATOL = 1e-4


@pytest.fixture(scope="module")
def twin_inputs(tmp_path_factory) -> dict[str, np.ndarray]:
    from drs_scan.commands.perception import TEST_SAMPLES, TwinDataGenerator
    from services.perception import checkpoint
    from services.perception.dataset import load_scene, load_wrist
    from services.perception.pipeline import crop_origin, take_crop, to_input, wrist_input
    from services.perception.spectral import SpectralBaseline

    out = tmp_path_factory.mktemp("parity_frames")
    gen = TwinDataGenerator(seed=3)
    try:
        gen.scene_split(str(out), "test", TEST_SAMPLES, 6)
        gen.wrist_split(str(out), "test", TEST_SAMPLES, 8)
    finally:
        gen.close()
    scene, wrist = load_scene(out, "test"), load_wrist(out, "test")
    specs = {k: checkpoint.load(checkpoint.path_for(MODELS, k))[1] for k in ("tip", "light", "height")}
    tip, light, height = specs["tip"], specs["light"], specs["height"]
    rgb = [scene.image(i) for i in range(len(scene))]
    h, w = tip.input_hw
    fine = (tip.fine_crop_px, tip.fine_crop_px)
    crop_hw = (light.crop_hw[0], light.crop_hw[1])
    spectral = SpectralBaseline.load(MODELS, PerceptionConfig(models_dir=str(MODELS), runtime="torch"))
    assert wrist.spectra is not None and wrist.wavelength_nm is not None
    return {
        "tip": np.concatenate([to_input(cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA)) for f in rgb]),
        "tip_fine": np.concatenate([to_input(take_crop(f, crop_origin(tuple(scene.tip_px[i]), fine, f.shape[:2]), fine))
                                    for i, f in enumerate(rgb)]),
        "light": np.concatenate([to_input(take_crop(f, crop_origin(tuple(scene.light_px[i]), crop_hw, f.shape[:2]),
                                                    crop_hw)) for i, f in enumerate(rgb)]),
        "height": np.concatenate([to_input(wrist_input(g, height)) for g in wrist.images]),
        "spectral": spectral.inputs(wrist.wavelength_nm, wrist.spectra),
    }


@pytest.mark.parametrize("runtime", ["onnxruntime", "openvino"])
@pytest.mark.parametrize("kind", ["tip", "tip_fine", "light", "height", "spectral"])
def test_the_export_equals_the_torch_module_on_twin_frames(twin_inputs, kind, runtime) -> None:
    from services.perception import checkpoint
    from services.perception.runtime import exported_net
    from services.perception.torch_nets import TorchNet

    module, _, _ = checkpoint.load(checkpoint.path_for(MODELS, kind))
    reference = TorchNet(module)  # unfused, as trained
    net, _ = exported_net(MODELS, kind, PerceptionConfig(models_dir=str(MODELS), runtime=runtime))
    x = twin_inputs[kind]
    batches = [x[i : i + 1] for i in range(len(x))]  # batch 1, as exported
    wants = []
    for b in batches:
        want, got = reference(b), np.asarray(net(b))
        assert got.shape == want.shape
        err = float(np.max(np.abs(got - want)))
        assert err <= ATOL, f"{kind} on {runtime}: max |export - torch| = {err:.2e}"
        wants.append(want)
    assert float(np.std(np.concatenate(wants))) > 1e-3  # the frames' outputs differ: the check is not vacuous
