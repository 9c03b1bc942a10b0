"""A stall of servo's own process (SIGSTOP, a long GC pause, a swapped-out host), reproduced
deterministically in-process: servo's real ``bootstrap`` on a FakeBus, fed by a fake robot_io
and a fake perception on one robot clock, then a gap of 1 s of robot (and wall) time in which
servo processes nothing, then the fresh robot state and features that queued up meanwhile,
processed in one pass (as after SIGCONT).

robot_io accepts a twist stream that resumes after more than ``watchdog_ms`` of silence as a
*new command sequence* (by design: that is how a new line starts), so whether the arm resumes by
itself after such a stall is decided in servo.
"""

from __future__ import annotations

import numpy as np
import pytest

from common import codec
from common.bus import FakeBus, FakeHub
from common.keys import Keys
from common.schemas import Features, Height, RobotState, Target, Twist
from drs_scan.faults import example_messages
from services.servo.config import ServoConfig
from services.servo.service import bootstrap, configured_camera_estimator

pytestmark = pytest.mark.faults
KEYS = Keys()
MS = 1_000_000


class Clocked:
    """servo with a fake robot_io and perception on one robot clock (wall clock = robot clock)."""

    def __init__(self) -> None:
        cfg = ServoConfig()
        hub = FakeHub()
        self.bus, self.peer = FakeBus(hub), FakeBus(hub)
        self.t_ns = 1_000_000_000
        self.svc = bootstrap(cfg, bus=self.bus, estimator=configured_camera_estimator(cfg.jacobian),
                             wall_clock=lambda: self.t_ns / 1e9)
        self.peer.declare_token(KEYS.alive("robot_io"))
        self.twists = self.peer.subscribe(KEYS.twist, capacity=100_000)
        self.state = example_messages()[RobotState]
        self.feat_seq = 0

    def robot_state(self) -> None:
        self.state.stamp_ns = self.t_ns
        self.peer.publish(KEYS.robot_state, self.state)

    def perception(self) -> None:
        stamp = self.t_ns - 40 * MS
        self.peer.publish(KEYS.features, Features(stamp, self.feat_seq, [250.0, 240.0], [252.0, 250.0],
                                                  [1.0, 0, 0, 1.0], [1.0, 0, 0, 1.0], True, True))
        self.peer.publish(KEYS.height, Height(stamp, self.feat_seq, 5.0, 0.05, True))
        self.feat_seq += 1

    def run(self, seconds: float) -> list[Twist]:
        """Advance robot time in 5 ms steps: state every step, perception every 33 ms, servo spins."""
        out = []
        for i in range(int(seconds / 0.005)):
            self.t_ns += 5 * MS
            self.robot_state()
            if i % 7 == 0:
                self.perception()
            self.svc.spin_once()
            out += [codec.decode(rx.payload, Twist) for rx in self.twists.drain()]
        return out


def test_servo_commands_during_an_approach_before_the_stall():
    """The set-up is right: servo is approaching and commanding motion."""
    c = Clocked()
    c.run(0.1)
    c.peer.publish(KEYS.target, Target([300.0, 240.0], [360.0, 240.0], 5.0, "stall"))
    twists = c.run(0.5)
    assert c.svc.controller.stage == "approach"
    assert twists and np.linalg.norm(twists[-1].linear_m_s) > 1e-3


def test_servo_does_not_command_after_a_stall_of_its_own():
    c = Clocked()
    c.run(0.1)
    c.peer.publish(KEYS.target, Target([300.0, 240.0], [360.0, 240.0], 5.0, "stall"))
    c.run(0.5)
    c.twists.drain()
    c.t_ns += 1_000 * MS  # one second in which servo's process ran nothing (robot_io kept its clock)
    c.robot_state()  # what queued up while it was frozen: the newest robot state and features
    c.perception()
    c.svc.spin_once()
    twists = [codec.decode(rx.payload, Twist) for rx in c.twists.drain()]
    assert c.svc.controller.stage not in ("approach", "scan"), \
        f"servo carried on with the line after its own stall, commanding {[t.linear_m_s for t in twists]} m/s"
