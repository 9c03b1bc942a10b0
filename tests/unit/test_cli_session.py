"""How a ``drs`` command joins the running system (drs_scan.client): where it connects, waiting
for a service's liveliness token (a subscriber with history and a liveliness query, either
enough), and errors that name the token, the seconds waited and the endpoints."""

from __future__ import annotations

import argparse
import time

import pytest

from common.bus import FakeBus, LivelinessWatch, no_reply, wait_tokens
from common.env import Environment
from common.keys import Keys
from drs_scan import client, launch


def _args(connect: list[str] | None = None, **env: object) -> argparse.Namespace:
    return argparse.Namespace(connect=connect or [], env=Environment(**env))  # type: ignore[arg-type]


def test_a_command_joins_the_local_launch_unless_told_otherwise() -> None:
    local = launch.load_launch_config().endpoints()
    assert client.cli_bus_config(_args()).connect == local and len(local) == len(launch.SERVICES)
    assert client.cli_bus_config(_args(["tcp/10.0.0.2:7447"])).connect == ["tcp/10.0.0.2:7447"]
    by_env = client.cli_bus_config(_args(zenoh_connect=["tcp/h:1"], key_prefix="lab"))
    assert by_env.connect == ["tcp/h:1"] and by_env.key_prefix == "lab"
    by_file = client.cli_bus_config(_args(zenoh_config="/etc/z.json5"))
    assert by_file.connect == [] and by_file.config_file == "/etc/z.json5"
    with_set = argparse.Namespace(connect=[], env=Environment(), set=["ports.servo=9000"])
    assert "tcp/127.0.0.1:9000" in client.cli_bus_config(with_set).connect


class DeafWatchBus(FakeBus):
    """A bus whose liveliness subscriber never hears a token (as one did under load): only the
    liveliness query sees what is alive."""

    def watch_liveliness(self, key: str) -> LivelinessWatch:
        return LivelinessWatch()


def test_wait_tokens_sees_a_token_the_subscriber_missed() -> None:
    bus = DeafWatchBus()
    FakeBus(bus.hub).declare_token("drs/alive/servo")
    t0 = time.monotonic()
    assert wait_tokens(bus, ["drs/alive/servo"], timeout_s=10.0) == []
    assert time.monotonic() - t0 < 5.0


def test_wait_tokens_returns_at_once_when_the_token_is_there_and_names_the_missing() -> None:
    bus = FakeBus()
    bus.declare_token("drs/alive/servo")
    t0 = time.monotonic()
    assert wait_tokens(bus, ["drs/alive/servo"], timeout_s=10.0) == []
    assert time.monotonic() - t0 < 0.2
    assert wait_tokens(bus, ["drs/alive/servo", "drs/alive/spectro"], timeout_s=0.3) == ["drs/alive/spectro"]


def test_a_missing_service_is_named_with_the_time_waited_and_where() -> None:
    bus = FakeBus()
    t0 = time.monotonic()
    with pytest.raises(client.ServiceMissing) as info:
        client.wait_for_services(bus, Keys("lab"), ["spectro"], 0.4, "tcp/127.0.0.1:7450")
    waited = time.monotonic() - t0
    text = str(info.value)
    assert "no liveliness token lab/alive/spectro" in text and "tcp/127.0.0.1:7450" in text, text
    assert f"after waiting {waited:.1f} s" in text or f"after waiting {waited - 0.1:.1f} s" in text, text


def test_a_query_without_reply_says_how_long_it_waited() -> None:
    assert "no reply after 0.0 s (no queryable answered; the timeout was 30 s)" in no_reply("k", 30.0, 0.01)
    assert "no reply within 5 s (waited 5.0 s)" in no_reply("k", 5.0, 5.0)
