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
