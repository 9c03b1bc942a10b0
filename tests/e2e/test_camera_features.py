"""End to end through the camera seam: twin frames written to a video file (cv2.VideoWriter)
and to a RealSense recording (pyrealsense2's own recorder of a software D405), published by
robot_io (kinematic arm, ``uvc`` and ``realsense`` sources) as Image messages, decoded and run
through perception's shipped networks: the features equal those of the twin's own frames within
0.5 px (the heights within 0.05 mm). A lossy MJPG video is measured too (printed, not a target)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.bus import FakeBus, FakeHub
from common.codec import decode
from common.keys import Keys
from common.schemas import Image
from services.robot_io.cameras import CameraConfig, RealsenseConfig, UvcConfig, twin_intrinsics
from services.robot_io.config import RobotIoConfig
from services.robot_io.service import bootstrap
from tests.camera_media import record_d405, write_video

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(600)]
pytest.importorskip("pyrealsense2")
POSES = ((-0.008, 0.0, 0.5), (-0.004, 0.002, 0.0), (0.0, -0.002, -0.5), (0.004, 0.0, 0.0), (0.008, 0.003, 1.0))
"""(dx m, dy m, height mm) of the tip around a sample's centre: in or near contact, light visible."""


@pytest.fixture(scope="module")
def twin_frames():
    from services.robot_io.sim import MujocoTwin, TwinConfig

    with MujocoTwin(TwinConfig()) as twin:
        scenes, wrists = [], []
        for k, (dx, dy, h_mm) in enumerate(POSES):
            sample = twin.sample_ids[k % len(twin.sample_ids)]
            cx, cy = twin.samples[sample].centre_xy_m
            x, y = cx + dx, cy + dy
            twin.place_tip(np.array([x, y, twin.surface_z_m(x, y) + h_mm / 1000.0]))
            scenes.append(twin.cameras["scene"].grab())
            wrists.append(twin.cameras["wrist"].grab())
        intr = (twin_intrinsics("scene", twin, twin.cameras["scene"]),
                twin_intrinsics("wrist", twin, twin.cameras["wrist"]))
    return scenes, wrists, intr


def through_robot_io(scene: CameraConfig, wrist: CameraConfig, n: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The decoded frames robot_io (kinematic arm) publishes from these sources."""
    hub = FakeHub()
    cfg = RobotIoConfig(backend="kinematic", real_time_factor=0.0, scene=scene, wrist=wrist)
    cfg.safety.require_servo_liveliness = False
    svc = bootstrap(cfg, bus=FakeBus(hub))
    keys, peer = Keys(), FakeBus(hub)
    boxes = (peer.subscribe(keys.camera_scene, 100), peer.subscribe(keys.camera_wrist, 100))
    try:
        for _ in range(int((n + 1) / 30.0 / svc.arm.control_period_s)):
            svc.step_once()
    finally:
        svc.close()
    return tuple([decode(r.payload, Image).to_array() for r in box.drain()] for box in boxes)  # type: ignore[return-value]


def features(pipe, scenes, wrists):
    out = []
    for s in scenes:
        r = pipe.scene(s)
        out.append((r.tip_px, r.light_px))
    return out, [pipe.wrist(w) for w in wrists]


def max_px(a, b) -> float:
    worst = 0.0
    for (ta, la), (tb, lb) in zip(a, b, strict=True):
        for p, q in ((ta, tb), (la, lb)):
            assert (p is None) == (q is None)
            if p is not None:
                worst = max(worst, float(np.hypot(p[0] - q[0], p[1] - q[1])))
    return worst


def test_features_through_uvc_and_realsense_equal_the_twin_paths(twin_frames, tmp_path):
    from services.perception.config import PerceptionConfig
    from services.perception.pipeline import Pipeline

    scenes, wrists, (scene_intr, wrist_intr) = twin_frames
    pipe = Pipeline.from_config(PerceptionConfig())
    twin_feats, twin_heights = features(pipe, scenes, wrists)
    assert sum(t is not None and light is not None for t, light in twin_feats) >= 3  # the poses show tip and light

    mono = {"mono": True}
    uvc = (CameraConfig(source="uvc", uvc=UvcConfig(device=str(write_video(tmp_path / "scene.mkv", scenes)))),
           CameraConfig(source="uvc", uvc=UvcConfig(device=str(write_video(tmp_path / "wrist.mkv", wrists))), **mono))
    rs_scene = record_d405(tmp_path / "scene.db3", scenes, scene_intr)
    rs_wrist = record_d405(tmp_path / "wrist.db3", [np.dstack([w] * 3) for w in wrists], wrist_intr)
    realsense = (CameraConfig(source="realsense", realsense=RealsenseConfig(bag_file=str(rs_scene))),
                 CameraConfig(source="realsense", realsense=RealsenseConfig(bag_file=str(rs_wrist), width_px=160,
                                                                            height_px=120), **mono))
    mjpg = (CameraConfig(source="uvc", uvc=UvcConfig(device=str(write_video(tmp_path / "scene.avi", scenes, "MJPG")))),
            uvc[1])
    figures = {}
    for name, (scene_cfg, wrist_cfg) in {"uvc_ffv1": uvc, "realsense": realsense, "uvc_mjpg_q95": mjpg}.items():
        got_scenes, got_wrists = through_robot_io(scene_cfg, wrist_cfg, len(POSES))
        # librealsense's playback of a recording skips a frame now and then (seen on this machine,
        # more often for the small 160x120 one): each frame that came is compared with the twin
        # frame it is closest to; uvc must deliver every frame
        assert len(got_scenes) == len(POSES) or (name == "realsense" and got_scenes), f"{name}: {len(got_scenes)}"
        idx = [int(np.argmin([np.abs(g.astype(int) - t).mean() for t in scenes])) for g in got_scenes]
        feats, _ = features(pipe, got_scenes, [])
        heights = [pipe.wrist(w) for w in got_wrists]
        wrist_idx = [int(np.argmin([np.abs(w.astype(int) - t).mean() for t in wrists])) for w in got_wrists]
        figures[name] = {
            "max_feature_diff_px": max_px(feats, [twin_feats[i] for i in idx]),
            "max_height_diff_mm": max(abs(h - twin_heights[i]) for h, i in zip(heights, wrist_idx, strict=True)),
            "max_pixel_diff": int(max(np.abs(g.astype(int) - scenes[i]).max() for g, i in zip(got_scenes, idx,
                                                                                           strict=True))),
            "wrist_frames": len(got_wrists), "scene_frames": len(got_scenes),
        }
    print("camera-seam features:", json.dumps(figures))
    for name in ("uvc_ffv1", "realsense"):
        assert figures[name]["max_feature_diff_px"] <= 0.5, figures
        assert figures[name]["max_height_diff_mm"] <= 0.05, figures
        assert figures[name]["wrist_frames"] >= 1, figures
