"""A report from a synthetic session recording: figures exist and the metrics are the known ones."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.keys import Keys
from common.mcap_log import McapLog
from common.schemas import Features, Image, RobotState, ServoStatus, SimTruth, Spectrum, Target
from drs_scan.recorder import COMPRESSED_IMAGE_SCHEMA, compressed_image_json
from drs_scan.report import write_report


def _record(path, earlier_epoch: bool = False, recorder_meta: dict[str, str] | None = None,
            late_stale: bool = False) -> None:
    """A session: scene frame, target, 10 s of truth/status/features/spectra. With
    ``earlier_epoch``, first 12 s (8 s) of a robot clock that was then reset (twin reset): junk truth,
    features and robot states with stamps that overlap the line's. With ``late_stale`` too, the
    old clock's last truth and features reach the recorder just after the new clock's first
    robot state (each key has its own delivery thread, so their order across keys is not kept)."""
    k = Keys()
    start, end = np.array([200.0, 240.0]), np.array([400.0, 240.0])
    with McapLog(path) as rec:
        log0 = 0
        n_old = 79 if late_stale else 120  # the old clock's last stamp inside the line's span, or after it
        if earlier_epoch:
            for i in range(n_old):
                t_ns = int(i * 1e8)
                rec.write_message(k.robot_state, RobotState(t_ns, i, [0.0] * 7, [0.0] * 7, [0.0, 0.0, 0.3],
                                                            [0, 1, 0, 0], [0.0] * 3, [0.0] * 3, "servo"), log_time_ns=i)
                rec.write_message(k.sim_truth, SimTruth(t_ns, i, [10.0, 10.0], [600.0, 20.0], [0.0, 0.0, 0.3],
                                                        [0.0, 0.0, 0.0], 90.0, 0.0, False, ""), log_time_ns=i)
                rec.write_message(k.features, Features(t_ns, i, [10.0, 10.0], [600.0, 20.0], [1, 0, 0, 1],
                                                       [1, 0, 0, 1], True, True), log_time_ns=i)
            log0 = 1000
            rec.write_message(k.robot_state, RobotState(0, 0, [0.0] * 7, [0.0] * 7, [0.5, 0.0, 0.12],
                                                        [0, 1, 0, 0], [0.0] * 3, [0.0] * 3, "servo"), log_time_ns=log0)
            if late_stale:
                t_ns = int(n_old * 1e8)
                rec.write_message(k.sim_truth, SimTruth(t_ns, n_old, [10.0, 10.0], [600.0, 20.0], [0.0, 0.0, 0.3],
                                                        [0.0, 0.0, 0.0], 90.0, 0.0, False, ""), log_time_ns=log0)
                rec.write_message(k.features, Features(t_ns, n_old, [10.0, 10.0], [600.0, 20.0], [1, 0, 0, 1],
                                                       [1, 0, 0, 1], True, True), log_time_ns=log0)
                log0 += 1
        img = Image.from_array(np.full((480, 640, 3), 90, np.uint8), stamp_ns=1, seq=0, camera="scene")
        rec.write(k.camera_scene, "foxglove.CompressedImage", COMPRESSED_IMAGE_SCHEMA,
                  compressed_image_json(img, 80), log_time_ns=log0 + 1)
        rec.write_message(k.target, Target(start.tolist(), end.tolist(), 5.0, "L1", "lamb_liver"), log_time_ns=log0 + 1)
        for i in range(1000):  # 10 s at 100 Hz: approach 2 s, scan 7 s, then done
            t_ns = int(i * 1e7)
            ts = t_ns / 1e9
            stage = "approach" if ts < 2 else "scan" if ts < 9 else "done"
            frac = min(max((ts - 2) / 7, 0), 1)
            px = start + frac * (end - start) + [0, 1.0]
            pos = [0.5 + frac * 0.035, 0.0, 0.1 - (0.0 if ts >= 2 else 0.01 * (2 - ts))]
            rec.write_message(k.sim_truth, SimTruth(t_ns, i, px.tolist(), (px - [0, 2]).tolist(), pos, pos,
                                                    0.1, 0.2, True, "lamb_liver"), log_time_ns=log0 + i)
            if i % 10 == 0:
                rec.write_message(k.servo_status, ServoStatus(t_ns, i, stage, "L1"), log_time_ns=log0 + i)
            if i % 3 == 0:
                rec.write_message(k.features, Features(t_ns, i, px.tolist(), px.tolist(), [1, 0, 0, 1],
                                                       [1, 0, 0, 1], True, True), log_time_ns=log0 + i)
            if stage == "scan" and i % 5 == 0:
                wl = np.linspace(468, 720, 50)
                rec.write_message(k.spectrum, Spectrum(t_ns, i, wl, 0.3 + 0.01 * np.sin(wl / 20), 0.3, "scan",
                                                       "L1", pos, 20000, "sim"), log_time_ns=log0 + i)
        if recorder_meta is not None:
            rec.add_metadata("recorder", recorder_meta)


@pytest.mark.parametrize(("earlier_epoch", "late_stale"), [(False, False), (True, False), (True, True)],
                         ids=["one-epoch", "after-a-twin-reset", "old-clock-messages-recorded-after-the-reset"])
def test_report_from_recording(tmp_path, earlier_epoch: bool, late_stale: bool) -> None:
    _record(tmp_path / "s.mcap", earlier_epoch, late_stale=late_stale)
    path = write_report(tmp_path / "s.mcap", tmp_path / "report", {"lamb_liver": 0.0})
    text = path.read_text()
    assert "Line `L1` on `lamb_liver`" in text and "in-contact success | yes" in text
    for fig in ("uv_trajectory", "approach_3d", "features_time", "spectra"):
        assert (tmp_path / "report" / f"L1_{fig}.png").stat().st_size > 10_000
    metrics = json.loads((tmp_path / "report" / "metrics.json").read_text())
    assert metrics["trials"] == 1 and metrics["success_rate"] == 1.0
    assert abs(metrics["approach_time_s"]["median"] - 2.0) < 0.11
    assert abs(metrics["track_err_px"]["tip"]["mean"] - 1.0) < 1e-6
    assert abs(metrics["speed_mm_s"]["mean"] - 5.0) < 0.1


def test_report_says_what_the_recording_lacks(tmp_path) -> None:
    """The recorder's closing record (messages lost before it, malformed payloads) is quoted;
    a file without it (recorder killed) says it has no count; a file cut short says so."""
    _record(tmp_path / "a.mcap", recorder_meta={"messages": "2345", "missed": '{"drs/camera/scene": 3}',
                                                 "malformed": "{}"})
    text = write_report(tmp_path / "a.mcap", tmp_path / "ra").read_text()
    assert "Recorded 2345 messages; never reached the recorder: `drs/camera/scene` 3; malformed: none." in text
    _record(tmp_path / "b.mcap")
    data = (tmp_path / "b.mcap").read_bytes()
    (tmp_path / "b.mcap").write_bytes(data[: len(data) // 2])  # killed mid-session: no footer
    text = write_report(tmp_path / "b.mcap", tmp_path / "rb").read_text()
    assert "The recorder did not close this file" in text
    data = (tmp_path / "a.mcap").read_bytes()
    (tmp_path / "a.mcap").write_bytes(data[:-8])  # the closing magic lost
    text = write_report(tmp_path / "a.mcap", tmp_path / "rc").read_text()
    assert "`drs/camera/scene` 3" in text and "cut short after its last whole message" in text
