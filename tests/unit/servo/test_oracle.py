"""The oracle perception (drs_scan.oracle) on a FakeBus: truth in, features and height out, with
its stamps, latency on the robot clock, rate, noise, biases, drop-outs and clock restarts."""

from __future__ import annotations

import numpy as np
import pytest

from common import codec
from common.bus import FakeBus, FakeHub
from common.keys import Keys
from common.schemas import Features, Height, RobotState, SimTruth
from drs_scan.oracle import OracleConfig, bootstrap

KEYS = Keys()
MS = 1_000_000


class Rig:
    """An oracle, a 'robot_io' publishing truth and state, and a 'servo' reading the outputs."""

    def __init__(self, **cfg) -> None:
        hub = FakeHub()
        self.robot = FakeBus(hub)
        self.servo = FakeBus(hub)
        self.features = self.servo.subscribe(KEYS.features, capacity=100_000)
        self.heights = self.servo.subscribe(KEYS.height, capacity=100_000)
        self.oracle = bootstrap(OracleConfig(**cfg), bus=FakeBus(hub))
        self.seq = 0

    def truth(self, stamp_ns: int, tip=(300.0, 200.0), light=(300.0, 260.0), height_mm=12.0) -> None:
        self.robot.publish(KEYS.sim_truth, SimTruth(stamp_ns, self.seq, list(tip), list(light), [0.6, 0.0, 0.1],
                                                    [0.6, 0.0, 0.09], height_mm, 0.0, False, "liver_phantom"))
        self.seq += 1

    def state(self, stamp_ns: int) -> None:
        self.robot.publish(KEYS.robot_state, RobotState(stamp_ns, self.seq, [0.0] * 7, [0.0] * 7, [0.6, 0.0, 0.1],
                                                        [0.0, 1.0, 0.0, 0.0], [0.0] * 3, [0.0] * 3, "idle"))
        self.seq += 1

    def run(self, t0_ns: int, t1_ns: int, truth_every_ms: int = 10, state_every_ms: int = 5, **truth) -> None:
        """Robot time from t0 to t1: state every 5 ms, truth every ``truth_every_ms``."""
        for t in range(t0_ns, t1_ns, state_every_ms * MS):
            if (t - t0_ns) % (truth_every_ms * MS) == 0:
                self.truth(t, **truth)
            self.state(t)
            self.oracle.spin_once(0.0)

    def out(self) -> tuple[list[Features], list[Height]]:
        return ([codec.decode(r.payload, Features) for r in self.features.drain()],
                [codec.decode(r.payload, Height) for r in self.heights.drain()])


def test_outputs_carry_the_truth_stamp_and_are_released_after_the_latency_in_robot_time() -> None:
    rig = Rig(latency_s=0.04, pixel_noise_px=0.0, height_noise_mm=0.0)
    rig.truth(1000 * MS)
    rig.state(1000 * MS)
    rig.oracle.spin_once(0.0)
    rig.state(1035 * MS)
    rig.oracle.spin_once(0.0)
    assert rig.out() == ([], [])  # 35 ms of robot time later: not yet
    rig.state(1040 * MS)
    rig.oracle.spin_once(0.0)
    feats, heights = rig.out()
    assert [f.stamp_ns for f in feats] == [1000 * MS] and [h.stamp_ns for h in heights] == [1000 * MS]
    f, h = feats[0], heights[0]
    assert f.tip_px == [300.0, 200.0] and f.light_px == [300.0, 260.0] and f.tip_valid and f.light_valid
    assert h.height_mm == 12.0 and h.valid


def test_rate_is_30_hz_of_robot_time_whatever_the_truth_rate() -> None:
    rig = Rig(latency_s=0.0)
    rig.run(0, 3000 * MS, truth_every_ms=10)  # truth at 100 Hz for 3 s
    feats, heights = rig.out()
    assert len(feats) == len(heights) == pytest.approx(90, abs=1)
    gaps = np.diff([f.stamp_ns for f in feats]) / MS
    assert gaps.min() >= 30 and gaps.max() <= 40 and gaps.mean() == pytest.approx(33.3, abs=0.5)


def test_noise_has_the_configured_spread_and_biases_shift_the_mean() -> None:
    rig = Rig(latency_s=0.0, pixel_noise_px=0.5, height_noise_mm=0.05, tip_bias_px=[1.5, -2.0],
              height_bias_mm=0.3, seed=7)
    rig.run(0, 40_000 * MS, truth_every_ms=30, state_every_ms=30)
    feats, heights = rig.out()
    tip = np.array([f.tip_px for f in feats])
    light = np.array([f.light_px for f in feats])
    h = np.array([x.height_mm for x in heights])
    assert len(tip) > 1000
    assert tip.mean(0) == pytest.approx([301.5, 198.0], abs=0.05)
    assert light.mean(0) == pytest.approx([300.0, 260.0], abs=0.05)
    assert tip.std(0) == pytest.approx([0.5, 0.5], rel=0.1) and light.std(0) == pytest.approx([0.5, 0.5], rel=0.1)
    assert h.mean() == pytest.approx(12.3, abs=0.01) and h.std() == pytest.approx(0.05, rel=0.1)
    assert feats[0].tip_cov_px2 == pytest.approx([0.25, 0.0, 0.0, 0.25])


def test_light_dropouts_publish_invalid_light_with_the_last_estimate_for_their_duration() -> None:
    rig = Rig(latency_s=0.0, pixel_noise_px=0.0, light_dropout_prob=0.2, dropout_s=0.1, seed=3)
    rig.run(0, 20_000 * MS, truth_every_ms=10)
    feats, heights = rig.out()
    bad = np.array([not f.light_valid for f in feats])
    assert 0.2 < bad.mean() < 0.7  # each start invalidates ~3 frames
    assert all(f.tip_valid for f in feats) and all(h.valid for h in heights)
    first_ok = int(np.argmin(bad))
    assert all(f.light_px == [300.0, 260.0] for f in feats[first_ok:])  # the last estimate is carried
    starts = np.flatnonzero(bad[1:] & ~bad[:-1]) + 1
    runs = [int(np.argmin(bad[s:])) for s in starts[:-1]]
    assert min(runs) >= 3  # a drop-out lasts 0.1 s = 3 frames at least


def test_height_beyond_the_estimator_range_is_invalid() -> None:
    rig = Rig(latency_s=0.0, height_max_mm=40.0)
    rig.run(0, 200 * MS, height_mm=55.0)
    rig.run(200 * MS, 400 * MS, height_mm=30.0)
    _, heights = rig.out()
    assert not any(h.valid for h in heights if h.stamp_ns < 200 * MS)
    assert all(h.valid for h in heights if h.stamp_ns >= 200 * MS)


def test_a_robot_clock_restart_drops_pending_outputs() -> None:
    rig = Rig(latency_s=0.1)
    rig.run(50_000 * MS, 50_060 * MS)  # outputs pending, none released
    assert rig.out() == ([], [])
    rig.run(0, 200 * MS)  # robot_io reset: its clock starts again at 0
    feats, _ = rig.out()
    assert feats and all(f.stamp_ns < 200 * MS for f in feats)
    assert rig.oracle.restarts == 1


def test_malformed_truth_is_counted_and_ignored() -> None:
    rig = Rig(latency_s=0.0)
    rig.robot.publish(KEYS.sim_truth, b"\x93not a message")
    rig.truth(0, tip=(float("nan"), 1.0))
    rig.run(10 * MS, 100 * MS)
    feats, _ = rig.out()
    assert feats and all(np.isfinite(f.tip_px).all() for f in feats)
    assert rig.oracle.decoder.total == 2


def test_declares_its_liveliness_token() -> None:
    rig = Rig()
    assert rig.servo.watch_liveliness(KEYS.alive("oracle")).alive()


def test_the_twin_launch_turns_the_cameras_off_and_frees_robot_io_only_without_servo() -> None:
    from drs_scan.commands.oracle import TwinSystem

    with_servo = TwinSystem(run_dir="x", real_time_factor=0.5, robot_set=["seed=3"]).robot_args()
    sets = with_servo[1::2]
    assert with_servo[::2] == ["--set"] * len(sets)
    assert {"backend=sim", "scene.enabled=false", "wrist.enabled=false", "real_time_factor=0.5",
            "truth_hz=100.0", "seed=3"} == set(sets)
    assert sets[-1] == "seed=3"  # user overrides come last and win
    without = TwinSystem(run_dir="x", servo=False).robot_args()
    assert "safety.require_servo_liveliness=false" in without
