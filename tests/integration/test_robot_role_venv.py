"""The robot PC's role without torch or MuJoCo: a virtual environment made with ``python -m
venv`` holding only ``drs-scan`` (``pip install --no-deps -e .``) and the dependencies of the
``robot`` extra (base dependencies + ``[robot]``, from the local wheels/registry pip is
configured with), in which robot_io (iiwa backend), servo and spectro import and start."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

pytestmark = [pytest.mark.integration, pytest.mark.venv]

ROOT = Path(__file__).resolve().parents[2]


def robot_requirements() -> list[str]:
    """The base dependencies and the ``robot`` extra of pyproject.toml."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    return list(project["dependencies"]) + list(project["optional-dependencies"]["robot"])


def test_robot_extra_has_no_torch_or_mujoco():
    names = {re.split(r"[<>=!\[ ;]", r, maxsplit=1)[0].lower() for r in robot_requirements()}
    assert not names & {"torch", "mujoco"}, names


def run(cmd: list[str], timeout_s: float) -> subprocess.CompletedProcess:
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    assert out.returncode == 0, f"{cmd}: {out.stdout[-2000:]}\n{out.stderr[-2000:]}"
    return out


def test_robot_role_imports_and_starts_without_torch_and_mujoco(tmp_path):
    venv = tmp_path / "venv"
    run([sys.executable, "-m", "venv", str(venv)], 120)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "-q", "--disable-pip-version-check"]
    run(pip + ["--no-deps", "-e", str(ROOT)], 300)
    run(pip + robot_requirements(), 600)
    probe = run([str(venv / "bin" / "python"), str(ROOT / "tests" / "integration" / "robot_role_probe.py"),
                 str(tmp_path)], 240)
    found = json.loads(probe.stdout.strip().splitlines()[-1])
    assert not found["torch_installed"] and not found["mujoco_installed"]
    assert found["heavy_modules_loaded"] == [], found
    assert found["drs_help_rc"] == 0, found["drs_help_err"]  # the drs command line works on the robot PC
    assert found["pyseabreeze_devices"] == 0  # python-seabreeze's pyusb backend runs (no device here)
    assert found["alive"] == ["robot_io", "servo", "spectro"], found["logs_tail"]
    assert found["robot_state"] == {"mode": "idle", "faults": []}, found  # FRI commanding, no fault
    assert found["exit_codes"] == {"robot_io": 0, "servo": 0, "spectro": 0}, found["logs_tail"]
