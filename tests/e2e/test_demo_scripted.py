"""End to end: the scripted main job (robot_io and the recorder under supervisord) moves the
probe into contact and along the tissue, saves a frame from each camera, and the session
recording opens with robot state, truth and camera frames in it."""

from __future__ import annotations

import cv2
import pytest

from common.keys import Keys
from common.mcap_log import read_messages
from drs_scan.demo import DemoConfig, run_demo

pytestmark = pytest.mark.e2e


def test_scripted_demo_moves_the_twin_and_records(tmp_path) -> None:
    out = tmp_path / "demo"
    report = run_demo(DemoConfig(out_dir=str(out), sample="rump_steak", scripted=True))
    text = report.read_text()
    assert "Robot at the end: mode `" in text
    assert "protective_stop" not in text and "force_limit" not in text and "estop" not in text
    for tag in ("start", "contact", "end"):
        scene = cv2.imread(str(out / f"{tag}_scene.png"))
        wrist = cv2.imread(str(out / f"{tag}_wrist.png"), cv2.IMREAD_UNCHANGED)
        assert scene.shape == (480, 640, 3) and wrist.ndim == 2
    # the wrist view in contact differs from the one 15 mm above (the spot changes with height)
    start = cv2.imread(str(out / "start_wrist.png"), cv2.IMREAD_UNCHANGED).astype(int)
    contact = cv2.imread(str(out / "contact_wrist.png"), cv2.IMREAD_UNCHANGED).astype(int)
    assert float(abs(contact - start).mean()) > 0.3
    (recording,) = (out / "run" / "recordings").glob("*.mcap")
    topics = {m.topic for m in read_messages(recording)}
    keys = Keys()
    assert {keys.robot_state, keys.sim_truth, keys.camera_scene, keys.camera_wrist} <= topics
    truth = [m.json() for m in read_messages(recording, {keys.sim_truth})]
    assert min(t["contact_height_mm"] for t in truth) < 0.5  # the probe reached the tissue
    assert any(t["sample_id"] == "rump_steak" for t in truth)
