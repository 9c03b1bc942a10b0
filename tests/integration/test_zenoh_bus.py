"""ZenohBus over real Zenoh on loopback: pub/sub, queries, liveliness, a malformed payload."""

from __future__ import annotations

import threading

import pytest

from common import codec
from common.bus import QoS
from common.schemas import Height, Reply, Request, Twist
from tests.conftest import wait_for

pytestmark = pytest.mark.integration


def test_pub_sub_query_liveliness(zenoh_pair) -> None:
    a, b, _ = zenoh_pair
    inbox = b.subscribe("drs/**")
    watch = b.watch_liveliness("drs/alive/*")
    box = a.queryable("drs/robot/cmd/status")

    def publish_until_seen() -> bool:
        a.publish("drs/robot/cmd/twist", Twist(1, 0, [0.001, 0, 0]), QoS.CONTROL)
        return inbox.recv(timeout_s=0.1) is not None

    wait_for(publish_until_seen, 10, what="twist delivered")
    a.publish("drs/perception/height", Height(2, 1, 0.25, 0.1, True))
    got = wait_for(lambda: inbox.recv(timeout_s=0.1), 5, what="height delivered")
    assert codec.decode(got.payload, Height).height_mm == 0.25

    a.publish("drs/perception/height", b"\x00garbage")
    bad = wait_for(lambda: inbox.recv(timeout_s=0.1), 5, what="garbage delivered")
    assert codec.DecodeCounter().decode(bad.key, bad.payload, Height) is None

    def serve() -> None:
        q = box.recv(timeout_s=10)
        q.reply(Reply(True, data={"cmd": q.request().command}))

    t = threading.Thread(target=serve)
    t.start()
    assert b.query("drs/robot/cmd/status", Request("status"), timeout_s=10).data == {"cmd": "status"}
    t.join()

    token = a.declare_token("drs/alive/servo")
    wait_for(watch.alive, 10, what="token seen")
    token.undeclare()
    wait_for(lambda: not watch.alive(), 10, what="token gone")


def test_each_publication_class_has_its_priority_and_congestion_control(zenoh_pair) -> None:
    import zenoh

    a, _, _ = zenoh_pair
    image = a._publisher("drs/camera/scene", QoS.IMAGE)
    data = a._publisher("drs/robot/state", QoS.DATA)
    control = a._publisher("drs/robot/cmd/twist", QoS.CONTROL)
    # frames queue below everything else on a link: when it backs up, frames are dropped first
    assert image.priority == zenoh.Priority.DATA_LOW and image.congestion_control == zenoh.CongestionControl.DROP
    assert data.priority == zenoh.Priority.DATA
    assert control.priority == zenoh.Priority.REAL_TIME and control.congestion_control == zenoh.CongestionControl.BLOCK


def test_a_handler_subscription_runs_in_the_keys_pump_thread(zenoh_pair) -> None:
    """With a handler, each sample is handed on in the bus's pump thread for that key (no
    inbox queue in between), in order, and a handler that raises loses only its own sample."""
    a, b, _ = zenoh_pair
    got: list[tuple[int, str]] = []
    handled = threading.Event()

    def handler(rx) -> None:
        h = codec.decode(rx.payload, Height)
        if h.seq == 3:
            raise ValueError("a bad sample")
        got.append((h.seq, threading.current_thread().name))
        handled.set()

    inbox = b.subscribe("drs/perception/height", capacity=64, handler=handler)  # room for the burst

    def publish_until_handled() -> bool:
        a.publish("drs/perception/height", Height(0, 0, 0.0, 0.1, True))
        return handled.wait(0.1)

    wait_for(publish_until_handled, 10, what="subscription live")
    start = len(got)
    for k in range(1, 6):
        a.publish("drs/perception/height", Height(k, k, 0.0, 0.1, True))
    wait_for(lambda: any(seq == 5 for seq, _ in got), 5, what="last sample handled")
    assert [seq for seq, _ in got[start:] if seq != 0] == [1, 2, 4, 5]  # seq-0 probes may trail
    assert {name for _, name in got} == {"bus-sub drs/perception/height"}
    assert inbox.try_recv() is None


def test_an_undrained_flooded_key_keeps_only_its_newest_and_holds_up_no_other_key(zenoh_pair) -> None:
    """Samples land in Zenoh's native ring and a thread per key pumps them to the inbox: a key
    nobody drains loses its old samples, another key's samples keep arriving during the flood,
    and the pump threads end with the session."""
    a, b, _ = zenoh_pair
    stalled = b.subscribe("drs/flood/junk", capacity=1)
    other = b.subscribe("drs/robot/estop")

    def publish_until_seen() -> bool:
        a.publish("drs/robot/estop", b"ping", QoS.CONTROL)
        return other.recv(timeout_s=0.1) is not None

    wait_for(publish_until_seen, 10, what="the other key delivered")
    other.drain()
    for i in range(20_000):
        a.publish("drs/flood/junk", i.to_bytes(4, "little") + b"\xa5" * 4092)
        if i % 5000 == 4999:  # mid-flood, on another key
            a.publish("drs/robot/estop", i.to_bytes(4, "little"), QoS.CONTROL)
    got = [int.from_bytes(r.payload, "little") for r in
           (wait_for(lambda: other.recv(timeout_s=0.1), 10, what=f"other key sample {n}") for n in range(4))]
    assert got == [4999, 9999, 14999, 19999]
    wait_for(lambda: stalled.received > 0 and stalled.dropped == stalled.received - 1, 10, what="flood taken in")
    newest = wait_for(lambda: stalled.latest(), 10, what="the flood's newest sample")
    assert int.from_bytes(newest.payload[:4], "little") <= 19_999

    names = {"bus-sub drs/flood/junk", "bus-sub drs/robot/estop"}
    pumps = [t for t in threading.enumerate() if t.name in names]
    assert {t.name for t in pumps} == names
    b.close()
    assert not any(t.is_alive() for t in pumps), "closing the bus leaves its pump threads running"
