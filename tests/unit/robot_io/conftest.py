"""A robot_io rig for unit tests: the real ``bootstrap`` on a FakeBus with a fake twin, stepped
synchronously (``rig.step(n)``) so robot time is exact and no thread timing is involved."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from common.bus import FakeBus, FakeHub
from common.codec import decode
from common.schemas import RobotState, Twist
from services.robot_io.config import RobotIoConfig
from services.robot_io.service import RobotIoService, bootstrap

from .fakes import FakeTwin


@dataclass
class Rig:
    svc: RobotIoService
    bus: FakeBus  # the service's bus
    peer: FakeBus  # another process on the same hub (servo, a person, the test)
    twin: FakeTwin
    states: Any
    seq: int = 0
    log: list[RobotState] = field(default_factory=list)

    @property
    def keys(self):
        return self.svc.keys

    def twist(self, v: list[float], *, seq: int | None = None, stamp_ns: int | None = None) -> None:
        """Publish a twist from the peer (servo) with the next sequence number."""
        if seq is None:
            seq = self.seq
            self.seq += 1
        stamp = self.twin.time_ns() if stamp_ns is None else stamp_ns
        self.peer.publish(self.keys.twist, Twist(stamp_ns=stamp, seq=seq, linear_m_s=list(v)))

    def step(self, n: int = 1, each: Callable[[int], None] | None = None) -> None:
        for i in range(n):
            if each is not None:
                each(i)
            self.svc.step_once()
        self.log.extend(decode(r.payload, RobotState) for r in self.states.drain())

    def stream(self, v: list[float], seconds: float, every_steps: int = 10) -> None:
        """Step for ``seconds`` of robot time, sending ``v`` every ``every_steps`` steps."""
        n = int(round(seconds / self.twin.control_period_s))
        self.step(n, each=lambda i: self.twist(v) if i % every_steps == 0 else None)

    @property
    def state(self) -> RobotState:
        return self.log[-1]

    def tip(self) -> np.ndarray:
        return self.twin.tip_pose()[0]


def make_rig(require_servo_liveliness: bool = False, **overrides: Any) -> Rig:
    cfg = RobotIoConfig(backend="kinematic")
    cfg.safety.require_servo_liveliness = require_servo_liveliness
    for dotted, value in overrides.items():
        node = cfg
        parts = dotted.split("__")
        for p in parts[:-1]:
            node = getattr(node, p)
        setattr(node, parts[-1], value)
    hub = FakeHub()
    bus, peer = FakeBus(hub), FakeBus(hub)
    twin = FakeTwin(cfg.kinematic)
    svc = bootstrap(cfg, bus=bus, twin=twin)
    states = peer.subscribe(svc.keys.robot_state, capacity=1_000_000)
    return Rig(svc, bus, peer, twin, states)


@pytest.fixture
def rig() -> Rig:
    return make_rig()
