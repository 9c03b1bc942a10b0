"""``drs train``, ``drs perception export``, ``drs perception eval`` and ``drs bench perception``
end to end on a tiny synthetic data set (a couple of steps each: this checks the wiring, not the
accuracy); the benchmark's default frames rendered by the twin."""

from __future__ import annotations

import json

import pytest

from drs_scan.cli import main
from services.perception.evaluation import TARGETS
from services.perception.synthetic import write_synthetic

# the module's fixture trains and exports five networks: minutes on 2 shared cores under load
pytestmark = pytest.mark.timeout(900)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    data, models = root / "data", root / "models"
    write_synthetic(data, n_scene=6, n_wrist=24, seed=2)
    common = ["--data", str(data), "--out", str(models), "--epochs", "1", "--steps-per-epoch", "2",
              "--batch-size", "4"]
    for task, spec in [("tip", "input_hw=[48,64]"), ("tip_fine", "fine_crop_px=32"), ("light", "crop_hw=[64,64]"),
                       ("height", "input_hw=[32,32]"), ("spectral", "n_bins=32")]:
        assert main(["train", task, *common, "--spec", spec]) == 0
        assert (models / f"{task}.pt").exists() and (models / f"train_{task}.json").exists()
    assert main(["perception", "export", "--models", str(models)]) == 0
    assert main(["perception", "export", "--check", "--models", str(models)]) == 0
    return data, models


def test_eval_writes_every_metric(trained, tmp_path) -> None:
    data, models = trained
    out = tmp_path / "eval.json"
    assert main(["perception", "eval", "--data", str(data), "--models", str(models), "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    for key in [*TARGETS, "height_mae_mm_full", "height_mae_mm_spectral", "tip_err_px_p90", "light_jaccard"]:
        assert key in res
    assert res["scene_frames"] == 6 and res["wrist_frames"] == 24
    assert set(res["targets_met"]) == set(TARGETS)
    assert res["command"].startswith("drs perception eval")


def test_bench_reports_cpu_latency_and_rate(trained, tmp_path) -> None:
    data, models = trained
    out = tmp_path / "bench.json"
    assert main(["bench", "perception", "--models", str(models), "--data", str(data), "--frames", "10",
                 "--threaded-s", "0.3", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["cpu_fps"] > 0 and res["cpu_latency_ms_p95"] >= res["cpu_latency_ms_p50"] > 0
    assert res["cpu_threaded_frames"] == 9
    assert res["runtime"] == "onnxruntime" and set(res["runtimes"]) == {"onnxruntime", "torchscript"}
    assert res["torchscript_latency_ms_p95"] == res["runtimes"]["torchscript"]["latency_ms_p95"] > 0
    assert res["cpu_latency_ms_p95"] == res["runtimes"]["onnxruntime"]["latency_ms_p95"]
    for r in res["runtimes"].values():
        assert r["frames"] == 10 and r["network_ms"]["light"]["calls"] > 0
    assert res["frames_from"].startswith(f"data set {data}")


def test_bench_renders_its_own_twin_frames_without_a_data_set(tmp_path) -> None:
    out = tmp_path / "bench.json"
    assert main(["bench", "perception", "--frames", "10", "--distinct-frames", "3", "--runtimes", "onnxruntime",
                 "--threaded-s", "0", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["frames_from"].startswith("rendered by the twin, seed 100: 3 scene + 3 wrist frames of lamb_liver")
    assert res["runtimes"]["onnxruntime"]["frames"] == 10 and "torchscript_latency_ms_p95" not in res


@pytest.mark.parametrize("text", ["0.5", "a,b", "1.2,0.5", "0,1", "1,2,3"])
def test_a_bad_range_option_is_refused_with_its_reason(text, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["dataset", "generate", "--albedo-range", text])
    assert exc.value.code == 2
    assert "LO" in capsys.readouterr().err


def test_a_height_ensemble_runs_through_eval_and_refuses_to_overwrite_a_member(trained, tmp_path, capsys) -> None:
    data, models = trained
    ens = tmp_path / "models"
    ens.mkdir()
    for kind in ("tip", "tip_fine", "light", "spectral"):  # with their exports
        for suffix in (".pt", ".onnx", ".onnx.json"):
            (ens / f"{kind}{suffix}").write_bytes((models / f"{kind}{suffix}").read_bytes())
    height = str(models / "height.pt")
    assert main(["train", "height", "--data", str(data), "--out", str(tmp_path / "b"), "--epochs", "1",
                 "--steps-per-epoch", "2", "--batch-size", "4", "--seed", "1", "--spec", "input_hw=[32,32]"]) == 0
    other = str(tmp_path / "b" / "height.pt")
    assert main(["perception", "ensemble", height, height, "--out", height]) == 1
    assert "also a member" in capsys.readouterr().err
    assert main(["perception", "ensemble", height, other, "--out", str(ens / "height.pt")]) == 0
    assert "height ensemble of 2" in capsys.readouterr().out
    assert main(["perception", "export", "--check", "--models", str(ens)]) == 1  # the new height is not exported
    assert main(["perception", "export", "--models", str(ens), "--kinds", "height"]) == 0
    out = tmp_path / "eval.json"
    assert main(["perception", "eval", "--data", str(data), "--models", str(ens), "--json", str(out)]) == 0
    assert json.loads(out.read_text())["wrist_frames"] == 24


def test_the_recorded_generate_command_parses_back_with_a_negative_height_range() -> None:
    import shlex

    from drs_scan.cli import build_parser
    from drs_scan.commands.perception import _command_line

    parser = build_parser()
    args = parser.parse_args(["dataset", "generate", "--scene-height-range=-1.5,1.5", "--albedo-range", "0.5,1.2"])
    assert args.scene_height_range == (-1.5, 1.5)
    line = _command_line(args, "dataset", "generate")
    again = parser.parse_args(shlex.split(line)[1:])
    assert again.scene_height_range == (-1.5, 1.5) and again.albedo_range == (0.5, 1.2)
    with pytest.raises(SystemExit):
        parser.parse_args(["dataset", "generate", "--scene-height-range=2,1"])
