"""Shared test fixtures: free loopback ports, Zenoh bus pairs, robot-clock helpers."""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable, Iterator

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(cond: Callable[[], object], timeout_s: float = 10.0, poll_s: float = 0.01, what: str = "") -> object:
    """Poll ``cond`` until it returns a truthy value or ``timeout_s`` passes (then fail)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(poll_s)
    pytest.fail(f"timed out after {timeout_s} s waiting for {what or cond}")


@pytest.fixture
def zenoh_pair() -> Iterator[tuple[object, object, str]]:
    """Two ZenohBus peers joined over tcp/127.0.0.1:<free port>, multicast scouting off."""
    from common.bus import BusConfig, ZenohBus

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    a = ZenohBus(BusConfig(listen=[endpoint]))
    b = ZenohBus(BusConfig(connect=[endpoint]))
    try:
        yield a, b, endpoint
    finally:
        b.close()
        a.close()
