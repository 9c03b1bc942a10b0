"""The service through its real bootstrap on a FakeBus, with the fake plant as robot_io and
perception: closed loop, rates, targets in both forms, rejections, malformed input, e-stop,
robot_io's liveliness, the status query."""

from __future__ import annotations

import numpy as np
import pytest

from common import codec
from common.bus import FakeBus, FakeHub
from common.keys import Keys
from common.schemas import EStop, Features, Request, ServoStatus, Stage, Twist
from services.servo.config import ServoConfig
from services.servo.plant import FakePlant, PlantConfig, PlantNode
from services.servo.service import bootstrap

from .conftest import plant_estimator

KEYS = Keys()


class Rig:
    """Plant node, servo service and a 'user' on one fake network, stepped in lock-step."""

    def __init__(self, cfg: ServoConfig | None = None, start=(0.6, 0.0, 0.112)) -> None:
        self.hub = FakeHub()
        self.plant = FakePlant(PlantConfig(seed=4, start_pos_m=list(start)))
        self.node = PlantNode(self.plant, FakeBus(self.hub), KEYS)
        self.user = FakeBus(self.hub)
        self.status = self.user.subscribe(KEYS.servo_status, capacity=100000)
        self.twists = self.user.subscribe(KEYS.twist, capacity=100000)
        self.servo_bus = FakeBus(self.hub)
        self.svc = bootstrap(cfg or ServoConfig(), bus=self.servo_bus, estimator=plant_estimator(self.plant),
                             wall_clock=lambda: self.plant.t_ns / 1e9)
        self.statuses: list[ServoStatus] = []
        self.twist_msgs: list[Twist] = []

    def run(self, seconds: float, until=None) -> None:
        for _ in range(int(round(seconds / self.plant.cfg.step_s))):
            self.node.advance(self.plant.cfg.step_s)
            self.svc.spin_once(0.0)
            self.collect()
            if until is not None and until():
                return

    def collect(self) -> None:
        self.statuses += [codec.decode(r.payload, ServoStatus) for r in self.status.drain()]
        self.twist_msgs += [codec.decode(r.payload, Twist) for r in self.twists.drain()]

    def target_px(self, a, b) -> tuple[list[float], list[float]]:
        p0, p1 = self.plant.camera.project(np.array(a)), self.plant.camera.project(np.array(b))
        return [round(float(x), 2) for x in p0], [round(float(x), 2) for x in p1]

    def stage(self) -> str:
        return self.svc.controller.stage

    def start_line(self, run_s: float) -> None:
        """Send a 1 cm line below the start (JSON short form) and run ``run_s``."""
        self.run(0.1)
        start, end = self.target_px([0.6, 0.0, 0.1], [0.61, 0.0, 0.1])
        self.user.publish(KEYS.target, f'{{"start": {start}, "end": {end}}}'.encode())
        self.run(run_s)

    def ask(self, command: str, args: dict | None = None):
        """Query ``servo/cmd/<command>`` from the user while servo spins; its Reply."""
        import threading

        from tests.conftest import wait_for

        result = {}
        t = threading.Thread(target=lambda: result.update(
            reply=self.user.query(KEYS.servo_cmd(command), Request(command, args or {}), timeout_s=5.0)))
        t.start()
        wait_for(lambda: self.svc.spin_once(0.0) or "reply" in result, 5.0, what=f"{command} reply")
        t.join()
        return result["reply"]


def test_liveliness_token_is_declared() -> None:
    rig = Rig()
    assert KEYS.alive("servo") in rig.hub.tokens
    rig.svc.close()


def test_closed_loop_over_the_bus_with_a_json_target_and_rates() -> None:
    rig = Rig()
    rig.run(0.2)
    start, end = rig.target_px([0.6, 0.0, 0.1], [0.615, 0.0, 0.1])
    text = f'{{"start": {start}, "end": {end}, "speed_mm_s": 5, "id": "bus-1"}}\n'
    rig.user.publish(KEYS.target, text.encode())
    rig.run(25.0, until=lambda: rig.stage() in (Stage.DONE, Stage.ABORTED))
    assert rig.stage() == Stage.DONE, rig.svc.controller.reason
    stages = [s.stage for s in rig.statuses]
    for st in (Stage.APPROACH, Stage.SCAN, Stage.RETRACT, Stage.DONE):
        assert st in stages
    assert {s.line_id for s in rig.statuses if s.stage == Stage.SCAN} == {"bus-1"}
    # twists >= 30 Hz of robot time while active, each a CONTROL message with rising seq
    active = [s.stamp_ns for s in rig.statuses if s.stage in (Stage.APPROACH, Stage.SCAN, Stage.RETRACT)]
    tw = [t for t in rig.twist_msgs if active[0] <= t.stamp_ns <= active[-1]]
    gaps = np.diff([t.stamp_ns for t in tw]) / 1e9
    assert gaps.max() <= 1 / 30 + 0.006
    assert [t.seq for t in rig.twist_msgs] == list(range(len(rig.twist_msgs)))
    # status >= 10 Hz
    sgaps = np.diff([s.stamp_ns for s in rig.statuses]) / 1e9
    assert sgaps.max() <= 0.1 + 0.006
    # no twists once done
    n = len(rig.twist_msgs)
    rig.run(0.5)
    assert len(rig.twist_msgs) == n


def test_bad_target_is_rejected_on_status_then_a_good_one_runs() -> None:
    rig = Rig()
    rig.run(0.1)
    rig.user.publish(KEYS.target, b'{"start": [100, 200], "end": [100, 200], "id": "zero"}')
    rig.run(0.05)
    rejected = [s for s in rig.statuses if s.rejected == 1]
    assert rejected and "'zero' rejected" in rejected[0].reason and "long" in rejected[0].reason
    assert rig.stage() == Stage.IDLE
    rig.user.publish(KEYS.target, b"\x93garbage")
    rig.run(0.05)
    assert rig.statuses[-1].rejected == 2
    start, end = rig.target_px([0.6, 0.0, 0.1], [0.61, 0.0, 0.1])
    from common.schemas import Target

    rig.user.publish(KEYS.target, Target(start, end, 5.0, "good"))
    rig.run(0.05)
    assert rig.stage() == Stage.APPROACH
    rig.user.publish(KEYS.target, Target(start, end, 5.0, "second"))  # busy
    rig.run(0.05)
    assert rig.statuses[-1].rejected == 3 and "busy" in rig.statuses[-1].reason
    assert rig.statuses[-1].line_id == "good"


def test_malformed_inputs_are_counted_and_the_loop_goes_on() -> None:
    rig = Rig()
    rig.run(0.1)
    for key in (KEYS.features, KEYS.height, KEYS.robot_state, KEYS.estop):
        rig.user.publish(key, b"\x00\x01not msgpack")
    rig.user.publish(KEYS.features, codec.encode(Twist(0, 0, [0.0, 0.0, 0.0])))  # wrong type
    nan = Features(rig.plant.t_ns, 0, [float("nan"), 1.0], [1.0, 1.0], [0.0] * 4, [0.0] * 4, True, True)
    rig.user.publish(KEYS.features, nan)  # well-formed but unusable: ignored
    rig.run(0.1)
    counts = rig.svc.decoder.counts
    assert counts[KEYS.features] == 2 and counts[KEYS.height] == 1
    assert counts[KEYS.robot_state] == 1 and counts[KEYS.estop] == 1
    start, end = rig.target_px([0.6, 0.0, 0.1], [0.61, 0.0, 0.1])
    rig.user.publish(KEYS.target, f'{{"start": {start}, "end": {end}}}'.encode())
    rig.run(3.0, until=lambda: rig.stage() == Stage.SCAN)
    assert rig.stage() == Stage.SCAN


def test_estop_on_the_bus_aborts_and_stops_twists() -> None:
    rig = Rig(start=(0.6, 0.0, 0.13))
    rig.start_line(0.5)
    assert rig.stage() == Stage.APPROACH
    rig.user.publish(KEYS.estop, EStop(True, "test stop", "user"))
    rig.run(0.05)
    assert rig.stage() == Stage.ABORTED and "test stop" in rig.statuses[-1].reason
    n = len(rig.twist_msgs)
    rig.run(0.5)
    assert len(rig.twist_msgs) == n


def test_robot_io_liveliness_gone_stops_commanding() -> None:
    rig = Rig(start=(0.6, 0.0, 0.13))
    rig.run(0.1)
    start, end = rig.target_px([0.6, 0.0, 0.1], [0.61, 0.0, 0.1])
    rig.user.publish(KEYS.target, f'{{"start": {start}, "end": {end}}}'.encode())
    rig.run(0.3)
    rig.node.bus.undeclare_token(KEYS.alive("robot_io"))
    rig.run(0.1)
    assert rig.stage() == Stage.ABORTED and "liveliness" in rig.svc.controller.reason
    n = len(rig.twist_msgs)
    rig.run(0.3)
    assert len(rig.twist_msgs) == n


def test_status_query_answers_a_snapshot() -> None:
    rig = Rig()
    rig.run(0.1)
    reply = rig.ask("status")
    assert reply.ok and reply.data["status"]["stage"] == Stage.IDLE
    assert reply.data["jacobian"] == "analytic" and reply.data["robot_alive"] is True
    assert reply.data["missed_messages"] == {}  # the plant's streams arrive whole on the fake bus


def test_status_keeps_flowing_without_a_robot_clock() -> None:
    hub = FakeHub()
    wall = [0.0]
    bus = FakeBus(hub)
    box = FakeBus(hub).subscribe(KEYS.servo_status, capacity=1000)
    svc = bootstrap(ServoConfig(), bus=bus, estimator=plant_estimator(FakePlant(PlantConfig())),
                    wall_clock=lambda: wall[0])
    for _ in range(50):
        wall[0] += 0.02
        svc.spin_once(0.0)
    assert 9 <= len(box.drain()) <= 12  # 1 s of wall time at >= 10 Hz


@pytest.mark.parametrize("missing", ["robot_state"])
def test_target_refused_when_robot_io_is_absent(missing: str) -> None:
    hub = FakeHub()
    bus = FakeBus(hub)
    user = FakeBus(hub)
    box = user.subscribe(KEYS.servo_status, capacity=100)
    svc = bootstrap(ServoConfig(), bus=bus, estimator=plant_estimator(FakePlant(PlantConfig())),
                    wall_clock=lambda: 0.0)
    user.publish(KEYS.target, b'{"start": [100, 200], "end": [300, 200]}')
    svc.spin_once(0.0)
    st = [codec.decode(r.payload, ServoStatus) for r in box.drain()]
    assert st[-1].rejected == 1 and "no robot state" in st[-1].reason


def test_abort_query_aborts_the_active_line_and_retracts() -> None:
    rig = Rig(start=(0.6, 0.0, 0.13))
    rig.start_line(0.3)
    assert rig.stage() == Stage.APPROACH
    reply = rig.ask("abort", {"reason": "operator abort (test)"})
    assert reply.ok and reply.data["was_active"] is True
    assert rig.stage() == Stage.RETRACT and rig.svc.controller.reason == "operator abort (test)"
    rig.run(3.0, until=lambda: rig.stage() == Stage.ABORTED)
    assert rig.stage() == Stage.ABORTED and "operator abort" in rig.statuses[-1].reason
