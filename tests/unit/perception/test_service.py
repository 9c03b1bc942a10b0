"""The perception service on a FakeBus with a fake estimator: outputs, stamps, validity,
predictions between slow network outputs, malformed input, clock restarts, liveliness."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from common import codec
from common.bus import FakeBus, Received
from common.keys import Keys
from common.schemas import Features, Height, Image
from services.perception.config import PerceptionConfig
from services.perception.pipeline import SceneResult
from services.perception.service import bootstrap
from tests.conftest import wait_for

MS = 1_000_000
KEYS = Keys()


class FakeEstimator:
    """Reads the 'tip' from the frame: the brightest pixel is the tip, light 5 px below it;
    an all-black frame has neither. Optional gate to make the networks 'slow'."""

    def __init__(self, gate: threading.Event | None = None) -> None:
        self.gate = gate
        self.scenes = 0
        self.tip_hints: list[tuple[float, float] | None] = []
        self.started = threading.Event()

    def scene(self, rgb: np.ndarray, hint_light_px=None, hint_tip_px=None) -> SceneResult:
        self.started.set()
        self.tip_hints.append(hint_tip_px)
        if self.gate is not None:
            assert self.gate.wait(10)
        self.scenes += 1
        grey = rgb[..., 0]
        if grey.max() == 0:
            return SceneResult(0.1, None, None, None, 0.0)
        v, u = np.unravel_index(int(np.argmax(grey)), grey.shape)
        return SceneResult(0.95, (float(u), float(v)), (u - 5.0, 0.0, u + 5.0, float(v)),
                           (float(u), float(v) + 5.0), 120.0)

    def wrist(self, grey: np.ndarray) -> float:
        return float(grey[0, 0]) / 10.0 - 5.0


def scene_payload(stamp_ns: int, u: int | None, v: int = 240, seq: int = 0) -> bytes:
    img = np.zeros((480, 640, 3), np.uint8)
    if u is not None:
        img[v, u] = 255
    return codec.encode(Image.from_array(img, stamp_ns=stamp_ns, seq=seq, camera="scene"))


def wrist_payload(stamp_ns: int, level: int) -> bytes:
    return codec.encode(Image.from_array(np.full((120, 160), level, np.uint8), stamp_ns=stamp_ns, seq=0,
                                         camera="wrist"))


def outputs(bus: FakeBus, cls: type) -> list:
    key = KEYS.features if cls is Features else KEYS.height
    return [codec.decode(p, cls) for k, p in bus.published if k == key]


@pytest.fixture
def svc_bus():
    bus = FakeBus()
    svc = bootstrap(PerceptionConfig(), bus=bus, models=FakeEstimator())
    return svc, bus


def feed_scene(svc, stamp_ns: int, u: int | None, v: int = 240) -> None:
    svc.handle_frame("scene", Received(KEYS.camera_scene, scene_payload(stamp_ns, u, v)))


def test_features_carry_the_source_stamp_filtered_position_and_covariance(svc_bus) -> None:
    svc, bus = svc_bus
    for k in range(10):
        feed_scene(svc, (k + 1) * 33 * MS, 100 + k, 240)
        svc.infer_once()
    feats = outputs(bus, Features)
    assert [f.stamp_ns for f in feats] == [(k + 1) * 33 * MS for k in range(10)]
    last = feats[-1]
    assert last.tip_valid and last.light_valid and not last.predicted
    assert abs(last.tip_px[0] - 109) < 1.0 and abs(last.tip_px[1] - 240) < 1.0
    assert abs(last.light_px[1] - 245) < 1.0
    assert last.tip_cov_px2[0] > 0 and last.tip_cov_px2[3] > 0 and len(last.tip_cov_px2) == 4
    assert last.tip_conf == pytest.approx(0.95) and last.light_area_px == 120.0
    assert [f.seq for f in feats] == list(range(10))


@pytest.mark.parametrize("level, enabled, expected_v", [
    (50, True, 240 + 0.9 * 5),  # h = 0: the light (5 px below the tip) gets its full weight
    (45, True, 240 + 0.9 * 5),  # h = -0.5 mm, pressed in: the tip stands on the surface, full weight
    (55, True, 240 + 0.45 * 5),  # h = 0.5 mm: half of it
    (65, True, 240.0),  # h = 1.5 mm: out of the band, the tip as detected
    (50, False, 240.0),  # fusion switched off
])
def test_near_contact_the_tip_is_fused_with_the_light(level, enabled, expected_v) -> None:
    cfg = PerceptionConfig()
    cfg.contact_fusion.enabled = enabled
    bus = FakeBus()
    svc = bootstrap(cfg, bus=bus, models=FakeEstimator())
    for k in range(10):
        stamp = (k + 1) * 33 * MS
        svc.handle_frame("wrist", Received(KEYS.camera_wrist, wrist_payload(stamp, level)))
        svc.infer_once()
        feed_scene(svc, stamp, 100, 240)
        svc.infer_once()
    last = outputs(bus, Features)[-1]
    assert last.tip_valid and last.tip_px[1] == pytest.approx(expected_v, abs=0.05)
    assert last.tip_px[0] == pytest.approx(100.0, abs=0.05) and last.light_px[1] == pytest.approx(245.0, abs=0.05)
    assert svc.counts["tip_fused"] == (10 if expected_v != 240.0 else 0)


def test_a_light_outlier_its_gate_rejects_does_not_pull_the_tip() -> None:
    class JumpyLight(FakeEstimator):
        def scene(self, rgb: np.ndarray, hint_light_px=None, hint_tip_px=None) -> SceneResult:
            r = super().scene(rgb, hint_light_px, hint_tip_px)
            if self.scenes == 10:  # one spurious light blob 200 px away
                return SceneResult(r.tip_conf, r.tip_px, r.tip_box_px, (r.tip_px[0] + 200.0, r.tip_px[1]), 120.0)
            return r

    bus = FakeBus()
    svc = bootstrap(PerceptionConfig(), bus=bus, models=JumpyLight())
    for k in range(10):
        stamp = (k + 1) * 33 * MS
        svc.handle_frame("wrist", Received(KEYS.camera_wrist, wrist_payload(stamp, 50)))
        svc.infer_once()
        feed_scene(svc, stamp, 100, 240)
        svc.infer_once()
    last = outputs(bus, Features)[-1]
    assert svc.light.rejected == 1 and svc.counts["tip_fused"] == 9
    assert last.tip_px[0] == pytest.approx(100.0, abs=0.05)  # the tip as detected in that frame


def test_the_last_tip_measurement_is_the_hint_until_a_full_detection_is_due() -> None:
    cfg = PerceptionConfig(tip_track_frames=3)
    cfg.contact_fusion.enabled = False
    est = FakeEstimator()
    svc = bootstrap(cfg, bus=FakeBus(), models=est)
    for k in range(9):
        feed_scene(svc, (k + 1) * 33 * MS, 100 + k, 240)
        svc.infer_once()
    # frame 0 has no measurement before it; then 3 hinted frames, a full detection, 3 hinted, ...
    assert est.tip_hints == [None, (100.0, 240.0), (101.0, 240.0), (102.0, 240.0), None,
                             (104.0, 240.0), (105.0, 240.0), (106.0, 240.0), None]
    assert svc.counts["tip_hinted"] == 6 and svc.counts["tip_full_detections"] == 3


@pytest.mark.parametrize("case", ["missed", "stale", "off"])
def test_no_hint_after_a_miss_after_a_gap_or_when_tracking_is_off(case) -> None:
    cfg = PerceptionConfig(tip_track_frames=0 if case == "off" else 10, tip_hint_max_age_s=0.1)
    est = FakeEstimator()
    svc = bootstrap(cfg, bus=FakeBus(), models=est)
    feed_scene(svc, 33 * MS, 100, 240)
    svc.infer_once()
    if case == "missed":
        feed_scene(svc, 66 * MS, None)  # the tip is not found in this frame
        svc.infer_once()
    gap_ms = 150 if case == "stale" else 33  # robot time since the last measurement
    stamp = (66 if case != "missed" else 99) * MS + (gap_ms - 33) * MS
    feed_scene(svc, stamp, 101, 240)
    svc.infer_once()
    assert est.tip_hints[-1] is None


def test_a_wrist_frame_waits_for_the_scene_frame_of_its_stamp_while_the_scene_camera_is_live() -> None:
    svc = bootstrap(PerceptionConfig(), bus=FakeBus(), models=FakeEstimator())
    feed_scene(svc, 33 * MS, 100, 240)
    svc.infer_once()
    svc.handle_frame("wrist", Received(KEYS.camera_wrist, wrist_payload(66 * MS, 50)))
    assert not svc.infer_once() and svc.counts["wrist_processed"] == 0  # its scene frame is on its way
    feed_scene(svc, 66 * MS, 101, 240)
    assert svc.infer_once() and svc.counts["scene_processed"] == 2 and svc.counts["wrist_processed"] == 1


def test_with_the_scene_camera_silent_wrist_frames_go_straight_through() -> None:
    svc = bootstrap(PerceptionConfig(), bus=FakeBus(), models=FakeEstimator())
    feed_scene(svc, 33 * MS, 100, 240)
    svc.infer_once()
    for k, stamp_ms in enumerate((100, 133, 166)):  # the scene camera's last frame: 67+ ms before
        svc.handle_frame("wrist", Received(KEYS.camera_wrist, wrist_payload(stamp_ms * MS, 50)))
        assert svc.infer_once() and svc.counts["wrist_processed"] == k + 1


def test_height_is_published_with_sigma_and_wrist_stamp(svc_bus) -> None:
    svc, bus = svc_bus
    for k in range(5):
        svc.handle_frame("wrist", Received(KEYS.camera_wrist, wrist_payload((k + 1) * 33 * MS, 52)))
        svc.infer_once()
    hs = outputs(bus, Height)
    assert len(hs) == 5 and all(h.valid for h in hs)
    assert hs[-1].stamp_ns == 5 * 33 * MS
    assert hs[-1].height_mm == pytest.approx(0.2, abs=1e-6)
    assert 0 < hs[-1].sigma_mm < 0.1


def test_feature_goes_invalid_after_lost_timeout_never_invented(svc_bus) -> None:
    svc, bus = svc_bus
    for k in range(5):
        feed_scene(svc, (k + 1) * 33 * MS, 200, 240)
        svc.infer_once()
    last_seen = 5 * 33 * MS
    k = 5
    while True:
        k += 1
        feed_scene(svc, k * 33 * MS, None)  # black frame: nothing detected
        svc.infer_once()
        if k * 33 * MS - last_seen > 400 * MS:
            break
    feats = outputs(bus, Features)[5:]
    for f in feats:
        age_ms = (f.stamp_ns - last_seen) / MS
        assert f.tip_valid == (age_ms <= 300), age_ms
        assert f.predicted  # no measurement at these stamps
    invalid = [f for f in feats if not f.tip_valid]
    assert invalid and all(abs(f.tip_px[0] - 200) < 1.0 for f in invalid)
    assert all(f.tip_conf == 0.0 for f in invalid)


def test_skipped_frames_are_published_as_predictions_with_monotonic_stamps() -> None:
    gate = threading.Event()
    est = FakeEstimator(gate)
    bus = FakeBus()
    svc = bootstrap(PerceptionConfig(), bus=bus, models=est)
    gate.set()
    for k in range(4):  # a moving tip, measured every frame
        feed_scene(svc, (k + 1) * 33 * MS, 100 + 3 * k)
        svc.infer_once()
    gate.clear()
    worker = threading.Thread(target=svc.infer_once)
    feed_scene(svc, 5 * 33 * MS, 112)
    worker.start()  # networks busy with frame 5 ...
    assert est.started.wait(5)
    feed_scene(svc, 6 * 33 * MS, 115)  # ... frame 6 waits in the slot ...
    feed_scene(svc, 7 * 33 * MS, 118)  # ... and is replaced by 7: published as a prediction
    gate.set()
    worker.join(5)
    svc.infer_once()  # frame 7 measured
    feats = outputs(bus, Features)
    stamps = [f.stamp_ns for f in feats]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    pred = [f for f in feats if f.predicted]
    assert [f.stamp_ns for f in pred] == [6 * 33 * MS]
    assert abs(pred[0].tip_px[0] - 115) < 1.5  # constant-velocity prediction
    assert svc.stats()["scene_skipped"] == 1


def test_malformed_images_are_counted_and_the_service_goes_on(svc_bus) -> None:
    svc, bus = svc_bus
    bad = [
        b"\x00not msgpack",
        codec.encode(Height(1, 0, 0.0, 0.0, True)),  # wrong schema on the image key
        codec.encode(Image(2, 0, "scene", 640, 480, "rgb8", b"short")),  # data does not fit
        codec.encode(Image.from_array(np.zeros((10, 10, 3), np.uint8), stamp_ns=3, seq=0, camera="scene")),
        codec.encode(Image(4, 0, "scene", 640, 480, "jpeg", b"\xff\xd8 broken")),
    ]
    for p in bad:
        svc.handle_frame("scene", Received(KEYS.camera_scene, p))
    svc.handle_frame("wrist", Received(KEYS.camera_wrist, b"garbage"))
    assert svc.stats()["rejected"] == 6
    feed_scene(svc, 33 * MS, 10)
    svc.infer_once()
    assert outputs(bus, Features)[-1].tip_valid


def test_clock_restart_resets_filters_and_outputs(svc_bus) -> None:
    svc, bus = svc_bus
    for k in range(5):
        feed_scene(svc, (k + 100) * 33 * MS, 300)
        svc.infer_once()
    feed_scene(svc, 33 * MS, 50)  # simulation reset: the robot clock starts again
    svc.infer_once()
    last = outputs(bus, Features)[-1]
    assert last.stamp_ns == 33 * MS and abs(last.tip_px[0] - 50) < 1e-6
    assert svc.stats()["clock_resets"] == 1


def test_slightly_older_frame_is_rejected_not_a_reset(svc_bus) -> None:
    svc, _ = svc_bus
    feed_scene(svc, 100 * MS, 300)
    feed_scene(svc, 90 * MS, 300)
    assert svc.stats()["rejected"] == 1 and svc.stats().get("clock_resets", 0) == 0


def test_liveliness_token_is_declared(svc_bus) -> None:
    _, bus = svc_bus
    assert KEYS.alive("perception") in bus.hub.tokens


def test_threads_run_end_to_end_on_a_fake_bus() -> None:
    bus = FakeBus()
    feats = bus.subscribe(KEYS.features, capacity=1000)
    heights = bus.subscribe(KEYS.height, capacity=1000)
    with bootstrap(PerceptionConfig(), bus=bus, models=FakeEstimator()) as svc:
        for k in range(20):
            bus.publish(KEYS.camera_scene, scene_payload((k + 1) * 33 * MS, 320))
            bus.publish(KEYS.camera_wrist, wrist_payload((k + 1) * 33 * MS, 60))
            wait_for(lambda k=k: svc.stats().get("scene_frames", 0) > k, 5, what="frame taken")
        wait_for(lambda: svc.features_out.last_stamp_ns == 20 * 33 * MS, 5, what="last frame published")
        wait_for(lambda: svc.height_out.last_stamp_ns == 20 * 33 * MS, 5, what="last height published")
    got = [codec.decode(r.payload, Features) for r in feats.drain()]
    assert got[-1].tip_valid and abs(got[-1].tip_px[0] - 320) < 1e-6
    assert codec.decode(heights.drain()[-1].payload, Height).height_mm == pytest.approx(1.0)


def test_gaps_in_a_cameras_sequence_numbers_count_as_missed_frames(svc_bus) -> None:
    """Frames dropped before perception (the bus's rings, the network) show as gaps in the camera's
    sequence numbers; a sequence that starts again (robot_io restarted) is not a gap."""
    svc, _ = svc_bus
    for k, seq in enumerate([0, 1, 2, 5, 6, 0, 1, 4]):
        svc.handle_frame("scene", Received(KEYS.camera_scene, scene_payload((k + 1) * 33 * MS, 300, seq=seq)))
    stats = svc.stats()
    assert stats["scene_frames"] == 8
    assert stats["missed_messages"] == {KEYS.camera_scene: 2 + 2}
