"""Jacobian collection through the bus (BusLink: place queries, twists, robot state, features)
against the fake plant node, which runs in its own thread as robot_io + perception would."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from common.bus import FakeBus, FakeHub
from common.errors import BusError
from common.keys import Keys
from common.rate import WallRate
from services.servo.jacobian.collect import BusLink, ExploreConfig, collect
from services.servo.plant import FakePlant, PlantConfig, PlantNode


def test_collect_over_the_bus_records_a_data_set() -> None:
    hub = FakeHub()
    keys = Keys()
    plant = FakePlant(PlantConfig(seed=2))
    node = PlantNode(plant, FakeBus(hub), keys)
    stop = threading.Event()

    def serve() -> None:  # the plant at 4× real time
        rate = WallRate(4.0 / plant.cfg.step_s)
        while not stop.is_set():
            node.advance(plant.cfg.step_s)
            rate.sleep()

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    try:
        cfg = ExploreConfig(episodes=2, segments_per_episode=3, segment_s=[0.5, 0.6], seed=3)
        data, raw = collect(BusLink(FakeBus(hub), keys), cfg)
    finally:
        stop.set()
        t.join(timeout=5)
    assert len(raw.segments) == 6
    assert len(data) >= 6
    assert node.twists_received > 50
    # the recorded velocities are the commanded exploration velocities (5-20 mm/s)
    speeds = np.linalg.norm(data.v, axis=1)
    assert np.median(speeds) > 0.004 and speeds.max() < 0.025
    assert np.all(np.isfinite(data.s_dot))


def test_collect_over_the_bus_fails_clearly_without_robot_io() -> None:
    hub = FakeHub()
    keys = Keys()
    box = FakeBus(hub).queryable(keys.robot_cmd("place"))  # answers place, never publishes state

    def answer() -> None:
        from common.schemas import Reply

        q = box.recv(timeout_s=5)
        if q is not None:
            q.reply(Reply(True))

    t = threading.Thread(target=answer, daemon=True)
    t.start()
    with pytest.raises(BusError, match="no robot state"):
        collect(BusLink(FakeBus(hub), keys, lost_wall_s=0.3), ExploreConfig(episodes=1))
    t.join(timeout=5)
