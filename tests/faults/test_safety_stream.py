"""A safety stream that cannot be starved (DESIGN.md section 9).

robot_io runs in this process on its own Zenoh session (the kinematic backend, paced at real
time), a servo stand-in streams twists from a second session, and a third session floods the
robot_io process. In the robot_io process another consumer is *stalled*: its subscriptions
(every key, and the flooded key) are never drained. Because ``common.bus`` takes every sample
into Zenoh's native ring (no Python on Zenoh's network thread) and a thread per key moves it on
to a bounded inbox, the stalled consumer only loses its own old samples:

- the twist stream (robot_io's heartbeat from servo) keeps being accepted, the watchdog never
  trips, and robot state keeps flowing;
- an e-stop published mid-flood reaches robot_io, latches, and the arm stops at once.

The contrast test shows the hazard is real and the test would see it: one subscriber with
Zenoh's default FIFO handler, left undrained in the robot_io process, blocks the session after
256 samples, and the e-stop does not arrive (robot_io's watchdog still stops the arm).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator

import pytest

from common.bus import BusConfig, ZenohBus
from common.keys import Keys
from common.schemas import RobotMode
from drs_scan.faults import StateTrace, TwistStreamer
from services.robot_io.config import RobotIoConfig
from services.robot_io.service import RobotIoService, bootstrap
from tests.conftest import free_port, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.faults]
KEYS = Keys()
FLOOD_KEY = "drs/flood/junk"
WALL_S = 30.0
MS = 1_000_000
WATCHDOG_MS = 100.0  # robot_io's own stop: the e-stop must beat it


class Rig:
    """robot_io on session A and a servo stand-in on session B (this process); a flooder in
    another process (``drs fault flood --estop-after N``) floods A and then sends the e-stop over
    the same, flooded link."""

    def __init__(self) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.svc_bus = ZenohBus(BusConfig(listen=[self.endpoint]))
        self.client = ZenohBus(BusConfig(connect=[self.endpoint]))
        cfg = RobotIoConfig(backend="kinematic", real_time_factor=1.0)
        self.svc: RobotIoService = bootstrap(cfg, bus=self.svc_bus)
        self.trace = StateTrace(self.client.subscribe(KEYS.robot_state, capacity=200_000))
        self.svc.start()
        self.trace.wait(lambda s: True, WALL_S, "robot state")
        self.streamer = TwistStreamer(self.client, KEYS, [0.004, 0.0, 0.0]).start()
        self.flooder: subprocess.Popen[str] | None = None

    def moving(self) -> None:
        self.trace.wait(lambda s: s.mode == RobotMode.SERVO and s.speed_m_s > 0.0035, WALL_S, "the tip moving")

    def flood_then_estop(self, after: int, size: int = 4096) -> int:
        """Flood ``FLOOD_KEY`` from another process; after ``after`` messages it publishes an
        e-stop on the same link and floods on. Returns the robot time the e-stop was sent at
        (the flooder's view of the robot clock)."""
        self.flooder = subprocess.Popen(
            [sys.executable, "-m", "drs_scan.cli", "--log-level", "WARNING", "--connect", self.endpoint, "fault",
             "flood", "--key", FLOOD_KEY, "--count", str(10**8), "--size", str(size), "--estop-after", str(after)],
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
            env={**os.environ, "DRS_ZENOH_CONNECT": ""})
        assert self.flooder.stdout is not None
        line = self.flooder.stdout.readline()  # written once the e-stop is published
        assert line, "the flooder died before sending its e-stop"
        sent = json.loads(line)
        assert sent["after"] == after, sent
        return int(sent["estop_sent_robot_ns"])

    def close(self) -> None:
        if self.flooder is not None and self.flooder.poll() is None:
            self.flooder.kill()
            self.flooder.wait(timeout=WALL_S)
        self.streamer.stop()
        self.svc.close()
        for bus in (self.client, self.svc_bus):
            bus.close()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    try:
        yield r
    finally:
        r.close()


def test_estop_and_heartbeat_get_through_while_a_consumer_in_the_robot_io_process_is_stalled(rig, record_property):
    rig.moving()
    stalled = [rig.svc_bus.subscribe(KEYS.all, capacity=4), rig.svc_bus.subscribe(FLOOD_KEY, capacity=1)]
    accepted0 = rig.svc.safety.accepted
    t_flood = rig.trace.now_ns
    t_sent = rig.flood_then_estop(after=20_000)
    latched = rig.trace.wait(lambda s: s.estop, WALL_S, "the e-stop latched in robot state")

    # the e-stop got through the flooded link at once (robot time), and the arm stopped hard
    latency_ms = (latched.stamp_ns - t_sent) / MS
    assert latency_ms <= WATCHDOG_MS, f"e-stop took {latency_ms:.1f} ms of robot time through the flood"
    assert latched.mode == RobotMode.ESTOP
    rig.trace.wait_robot_time(latched.stamp_ns + 100 * MS, WALL_S)
    stopped = rig.trace.stopped_at_ns(latched.stamp_ns)
    assert stopped is not None and stopped - latched.stamp_ns <= 10 * MS

    # the heartbeat (servo's twist stream) kept flowing during the flood: no watchdog stop
    during = rig.trace.between(t_flood, t_sent)
    assert len(during) > 10 and all(s.mode == RobotMode.SERVO for s in during)
    assert not any("watchdog" in s.faults for s in during)
    assert rig.svc.safety.accepted - accepted0 >= len(during) // 10 // 2  # twists at 50 Hz vs states at 200 Hz
    # the stalled consumer really was stalled: it kept only its last samples (the rest of the
    # 20 000 were dropped before its inbox, in Zenoh's native ring)
    assert stalled[1].received > 100 and stalled[1].dropped == stalled[1].received - 1
    assert len(stalled[1].drain()) == 1
    assert stalled[0].dropped > 0
    for name, value in (("estop_latency_ms", latency_ms), ("stop_after_latch_ms", (stopped - latched.stamp_ns) / MS),
                        ("flood_messages_received", stalled[1].received), ("stalled_dropped", stalled[1].dropped),
                        ("flood_robot_s", (t_sent - t_flood) / 1e9),
                        ("twists_accepted_during_flood", rig.svc.safety.accepted - accepted0)):
        record_property(name, value)


def test_contrast_an_undrained_fifo_subscriber_starves_the_estop(rig, record_property):
    """Zenoh's default FIFO handler in the same process, never drained: after 256 samples the
    flooded link stalls and the e-stop sent over it does not arrive (the servo stand-in, on
    another link, still gets through); once the FIFO is drained and dropped, the e-stop lands."""
    rig.moving()
    fifo = rig.svc_bus.session.declare_subscriber(FLOOD_KEY)  # the hazard common.bus avoids
    try:
        t_sent = rig.flood_then_estop(after=2000, size=1024)
        blocked_until = rig.trace.wait_robot_time(t_sent + 2000 * MS, WALL_S)  # two seconds of robot time
        assert not rig.svc.safety.estop, "the e-stop got through an undrained FIFO: the contrast does not hold"
        assert blocked_until.mode == RobotMode.SERVO  # the other link (twists, state) still works
    finally:
        while fifo.try_recv() is not None:
            pass
        fifo.undeclare()
    # the flooder is still running: its e-stop, stuck behind the stalled link, now lands
    wait_for(lambda: rig.svc.safety.estop, WALL_S, what="the e-stop once the FIFO is gone")
    record_property("estop_blocked_robot_s", (blocked_until.stamp_ns - t_sent) / 1e9)
