"""The in-memory bus and inbox behave like the Zenoh one (ring semantics, matching, queries)."""

from __future__ import annotations

import threading

from common import codec
from common.bus import FakeBus, FakeHub, Inbox, key_matches
from common.schemas import Height, Reply, Request


def test_key_matching() -> None:
    assert key_matches("drs/**", "drs/robot/state")
    assert key_matches("drs/alive/*", "drs/alive/servo")
    assert not key_matches("drs/alive/*", "drs/alive/servo/x")
    assert key_matches("drs/robot/state", "drs/robot/state")
    assert not key_matches("drs/robot/state", "drs/robot/stat")


def test_inbox_is_a_ring_that_drops_oldest() -> None:
    box = Inbox(3)
    for i in range(5):
        box.put(i)
    assert box.dropped == 2
    assert box.drain() == [2, 3, 4]
    assert box.recv(timeout_s=0.01) is None


def test_publish_subscribe_through_codec() -> None:
    hub = FakeHub()
    a, b = FakeBus(hub), FakeBus(hub)
    inbox = b.subscribe("drs/perception/*")
    a.publish("drs/perception/height", Height(1, 0, 0.5, 0.1, True))
    got = inbox.recv(timeout_s=1)
    assert got.key == "drs/perception/height"
    assert codec.decode(got.payload, Height).height_mm == 0.5


def test_query_reply_and_liveliness() -> None:
    hub = FakeHub()
    server, client = FakeBus(hub), FakeBus(hub)
    box = server.queryable("drs/robot/cmd/*")

    def serve() -> None:
        q = box.recv(timeout_s=2)
        q.reply(Reply(True, data={"echo": q.request().command}))

    t = threading.Thread(target=serve)
    t.start()
    assert client.query("drs/robot/cmd/reset", Request("reset")).data == {"echo": "reset"}
    t.join()

    watch = client.watch_liveliness("drs/alive/*")
    assert not watch.alive()
    server.declare_token("drs/alive/servo")
    assert watch.alive()
    server.close()
    assert not watch.alive()


def test_an_inbox_with_a_handler_hands_each_item_on_at_once_until_closed() -> None:
    got: list[tuple[str, str]] = []
    bus = FakeBus()
    inbox = bus.subscribe("drs/camera/*", capacity=1,
                          handler=lambda rx: got.append((rx.key, threading.current_thread().name)))
    for k in range(3):
        bus.publish("drs/camera/scene", Height(k, k, 0.0, 0.1, True))
    me = threading.current_thread().name
    assert got == [("drs/camera/scene", me)] * 3  # in the delivering thread, none dropped
    assert inbox.received == 3 and inbox.dropped == 0 and inbox.try_recv() is None
    inbox.close()
    bus.publish("drs/camera/scene", Height(9, 9, 0.0, 0.1, True))
    assert len(got) == 3 and inbox.received == 3
