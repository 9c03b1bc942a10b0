"""The robot PC's role without torch or MuJoCo: a virtual environment made with ``python -m
venv`` holding only drs-scan and the distributions that ``drs-scan[robot]`` requires (the base
dependencies and the ``robot`` extra, with their own requirements, markers evaluated), in which
robot_io (iiwa backend), servo and spectro import and start as processes on real Zenoh.

Fast and offline: instead of downloading and unpacking the wheels again, the environment gets
links to exactly those distributions' files as installed in the development environment (each
distribution's RECORD), and drs-scan as an editable path (what ``pip install --no-deps -e .``
gives) plus its console scripts. Nothing else of the development environment is visible in it.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement

pytestmark = [pytest.mark.integration, pytest.mark.venv]

ROOT = Path(__file__).resolve().parents[2]
SCRIPTS = {"drs": "drs_scan.cli", "drs-robot-io": "services.robot_io.__main__", "drs-servo": "services.servo.__main__",
           "drs-spectro": "services.spectro.__main__"}


def robot_requirements() -> list[str]:
    """The base dependencies and the ``robot`` extra of pyproject.toml."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    return list(project["dependencies"]) + list(project["optional-dependencies"]["robot"])


def closure(requirements: list[str]) -> dict[str, metadata.Distribution]:
    """Installed distributions needed by ``requirements``, transitively (markers evaluated, no extras)."""
    out: dict[str, metadata.Distribution] = {}
    todo = [Requirement(r) for r in requirements]
    while todo:
        req = todo.pop()
        name = re.sub(r"[-_.]+", "-", req.name).lower()
        if name in out:
            continue
        dist = metadata.distribution(req.name)
        assert dist.version in req.specifier or not req.specifier, f"{req} but {dist.version} installed"
        out[name] = dist
        for sub in dist.requires or []:
            r = Requirement(sub)
            if r.marker is None or r.marker.evaluate({"extra": ""}):
                todo.append(r)
    return out


def make_role_venv(venv: Path, dists: dict[str, metadata.Distribution]) -> Path:
    """``python -m venv`` + links to the distributions' files + drs-scan editable; returns its python."""
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    site = next((venv / "lib").glob("python3*/site-packages"))
    for dist in dists.values():
        base = Path(str(dist.locate_file("")))
        tops = {Path(str(f)).parts[0] for f in dist.files or [] if not str(f).startswith("..")}
        for top in tops:
            src, dst = base / top, site / top
            if src.exists() and not dst.exists():
                dst.symlink_to(src)
    (site / "drs_scan_editable.pth").write_text(str(ROOT) + "\n")
    python = venv / "bin" / "python"
    for script, module in SCRIPTS.items():
        path = venv / "bin" / script
        path.write_text(f"#!{python}\nimport sys\nfrom {module} import main\nsys.exit(main())\n")
        path.chmod(0o755)
    return python


def test_robot_extra_has_no_torch_or_mujoco():
    names = set(closure(robot_requirements()))
    assert not names & {"torch", "mujoco"}, names
    assert {"eclipse-zenoh", "scikit-learn", "seabreeze", "pyusb"} <= names


def test_robot_role_imports_and_starts_without_torch_and_mujoco(tmp_path):
    python = make_role_venv(tmp_path / "venv", closure(robot_requirements()))
    probe = subprocess.run([str(python), str(ROOT / "tests" / "integration" / "robot_role_probe.py"), str(tmp_path)],
                           capture_output=True, text=True, timeout=240)
    assert probe.returncode == 0, probe.stderr[-3000:]
    found = json.loads(probe.stdout.strip().splitlines()[-1])
    assert not found["torch_installed"] and not found["mujoco_installed"]
    assert found["heavy_modules_loaded"] == [], found
    assert found["drs_help_rc"] == 0, found["drs_help_err"]  # the drs command line works on the robot PC
    assert found["pyseabreeze_devices"] == 0  # python-seabreeze's pyusb backend runs (no device here)
    assert found["alive"] == ["robot_io", "servo", "spectro"], found["logs_tail"]
    # robot_io reports the FRI session until it is commanding, then idle without faults
    assert found["robot_state_first"]["faults"] in ([], ["fri_session"]), found
    assert found["robot_state"] == {"mode": "idle", "faults": []}, found
    assert found["exit_codes"] == {"robot_io": 0, "servo": 0, "spectro": 0}, found["logs_tail"]
