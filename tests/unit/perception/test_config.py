"""deploy/perception.yaml mirrors the config defaults, and loads."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import yaml

from common.config import load_config
from services.perception.config import PerceptionConfig

DEPLOY = Path(__file__).resolve().parents[3] / "deploy" / "perception.yaml"


def test_deploy_yaml_equals_the_defaults() -> None:
    assert load_config(PerceptionConfig, DEPLOY) == PerceptionConfig()
    on_disk = yaml.safe_load(DEPLOY.read_text())
    assert set(on_disk) == {f.name for f in dataclasses.fields(PerceptionConfig)}


def test_overrides_apply() -> None:
    cfg = load_config(PerceptionConfig, DEPLOY, ["device=cuda", "kalman.gate_sigma=0"])
    assert cfg.device == "cuda" and cfg.kalman.gate_sigma == 0.0
