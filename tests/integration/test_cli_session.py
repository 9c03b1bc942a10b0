"""A ``drs`` command on real Zenoh waits until the service it needs is on the bus: a spectro
stand-in (queryable and liveliness token on its own session) that shows its token only a while
after the command started is still found; one that never does is named in the error."""

from __future__ import annotations

import json
import threading

import pytest

from common.bus import BusConfig, ZenohBus
from common.keys import Keys
from common.schemas import Reply
from drs_scan.cli import main
from tests.conftest import free_port

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


def _answer(bus: ZenohBus, keys: Keys, stop: threading.Event) -> None:
    inbox = bus.queryable(keys.spectro_cmd("*"))
    while not stop.is_set():
        q = inbox.recv(timeout_s=0.1)
        if q is not None:
            q.reply(Reply(ok=True, data={"command": q.request().command, "calibrated": True}))


def test_spectro_status_waits_for_the_token_then_asks(capsys, monkeypatch) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys(f"drstest{free_port()}")
    monkeypatch.setenv("DRS_KEY_PREFIX", keys.prefix)
    stop = threading.Event()
    with ZenohBus(BusConfig(listen=[endpoint])) as svc:
        threading.Thread(target=_answer, args=(svc, keys, stop), daemon=True).start()
        late = threading.Timer(1.5, svc.declare_token, args=(keys.alive("spectro"),))
        late.start()
        try:
            assert main(["--connect", endpoint, "spectro", "status", "--discover-s", "30"]) == 0
        finally:
            late.cancel()
            stop.set()
        with ZenohBus(BusConfig(connect=[endpoint])) as other:
            assert other.alive_tokens(keys.alive("*"), timeout_s=5.0) == {keys.alive("spectro")}
    out = capsys.readouterr().out
    assert json.loads(out) == {"command": "status", "calibrated": True}


def test_a_missing_service_fails_naming_its_token(capsys, monkeypatch) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys(f"drstest{free_port()}")
    monkeypatch.setenv("DRS_KEY_PREFIX", keys.prefix)
    with ZenohBus(BusConfig(listen=[endpoint])):
        assert main(["--connect", endpoint, "calibrate", "dark", "--discover-s", "1"]) == 1
        assert main(["--connect", endpoint, "line", "300", "240", "360", "240", "--discover-s", "1"]) == 1
    err = capsys.readouterr().err
    assert f"no liveliness token {keys.alive('spectro')} after waiting 1." in err, err
    assert f"no liveliness token {keys.alive('servo')} after waiting 1." in err, err
    assert endpoint in err
