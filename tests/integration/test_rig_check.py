"""``drs rig check`` through the real CLI: on the twin everything is found (with rates and the
robot-host clock offset); with nothing attached each part is missing with its fix."""

from __future__ import annotations

import json

import numpy as np
import pytest

from drs_scan.cli import main
from tests.camera_media import write_video

pytestmark = pytest.mark.integration


def rig(tmp_path, *args: str) -> tuple[int, dict]:
    out = tmp_path / "rig.json"
    rc = main(["rig", "check", "--arm-steps", "40", "--frames", "3", "--json", str(out), *args])
    return rc, json.loads(out.read_text())


def rows_by_name(body: dict) -> dict[str, dict]:
    return {r["name"]: r for r in body["rows"]}


def test_rig_check_on_the_twin_finds_arm_cameras_and_the_sim_spectrometer(tmp_path, capsys):
    rc, body = rig(tmp_path)
    rows = rows_by_name(body)
    assert rc == 0 and body["all_found"]
    arm = rows["arm"]
    assert arm["backend"] == "sim" and arm["rate_hz"] == pytest.approx(200.0) and arm["version"].startswith("mujoco")
    assert "robot - host" in arm["clock"] and arm["details"]["steps"] == 40
    for cam, (w, h) in (("scene", (640, 480)), ("wrist", (160, 120))):
        assert rows[cam]["found"] and rows[cam]["backend"] == "twin"
        intr = rows[cam]["details"]["intrinsics"]
        assert (intr["width"], intr["height"]) == (w, h) and intr["fx_px"] > 0
    assert rows["spectrometer"]["backend"] == "sim" and rows["spectrometer"]["found"]
    table = capsys.readouterr().out
    assert table.splitlines()[0].split()[:4] == ["component", "name", "found", "backend"]


def test_rig_check_with_nothing_attached_names_each_fix(tmp_path, capsys):
    rc, body = rig(tmp_path, "--set", "backend=iiwa", "--set", "scene.source=uvc", "--set",
                   "scene.uvc.device=/dev/video97", "--set", "wrist.source=realsense", "--set",
                   "wrist.realsense.serial=218622270001", "--spectro-set", "backend=seabreeze")
    rows = rows_by_name(body)
    assert rc == 1 and not body["all_found"]
    assert not any(r["found"] for r in body["rows"])
    assert "pyfri" in rows["arm"]["fix"]
    assert "udev" in rows["scene"]["fix"] and "/dev/video97" in rows["scene"]["fix"]
    assert "218622270001" in rows["wrist"]["fix"] and "udev" in rows["wrist"]["fix"]
    assert "seabreeze" in rows["spectrometer"]["fix"] or "spectrometer" in rows["spectrometer"]["fix"]
    out = capsys.readouterr().out
    assert "fix:" in out and out.count("NO") == 4


def test_rig_check_reads_a_uvc_video_and_reports_its_rate(tmp_path):
    frames = [np.full((48, 64, 3), 10 * k, np.uint8) for k in range(4)]
    video = write_video(tmp_path / "cam.mkv", frames, fps=25.0)
    rc, body = rig(tmp_path, "--set", "backend=kinematic", "--set", "scene.source=uvc", "--set",
                   f"scene.uvc.device={video}", "--set", "wrist.enabled=false")
    rows = rows_by_name(body)
    assert rows["scene"]["found"] and rows["scene"]["rate_hz"] == pytest.approx(25.0)
    assert rows["scene"]["details"]["frames_read"] == 3 and "opencv" in rows["scene"]["version"]
    assert rows["wrist"]["skipped"] and not rows["wrist"]["found"]
    assert rows["arm"]["found"] and rows["arm"]["rate_hz"] == pytest.approx(500.0)
    assert rc == 0 and body["all_found"]  # a disabled camera (published by another host) is not missing
