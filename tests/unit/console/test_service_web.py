"""The console service on a FakeBus behind its real web app (Starlette's TestClient): the page
and its files, the commands over HTTP and the control socket (what reaches the bus, what is
logged with its origin), the token and origin rules, the video socket's packets and reports."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
from starlette.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from common import codec
from common.bus import FakeBus, FakeHub, QoS
from common.errors import ConfigError
from common.keys import Keys
from common.schemas import EStop, Features, Image, Reply, RobotState, ServoStatus, Stage, Target
from services.console.config import ConsoleConfig
from services.console.service import bootstrap, read_token
from services.console.video import unpack
from services.console.web import build_app

KEYS = Keys()


class Rig:
    """A console on a fake network with a 'system' bus beside it."""

    def __init__(self, cfg: ConsoleConfig | None = None, token: str = "") -> None:
        self.hub = FakeHub()
        self.system = FakeBus(self.hub)
        self.log_lines: list[str] = []
        self.svc = bootstrap(cfg or ConsoleConfig(), bus=FakeBus(self.hub), token=token,
                             command_sink=self.log_lines.append)
        self.client = TestClient(build_app(self.svc), base_url="http://127.0.0.1:8470")

    def published(self, key: str) -> list:
        return [codec.decode(p) for k, p in self.system.published + self.svc.bus.published if k == key]  # type: ignore[attr-defined]

    def robot(self, stamp_ns: int, vel=(0.0, 0.0, 0.0), estop: bool = False) -> None:
        self.system.publish(KEYS.robot_state, RobotState(stamp_ns, 0, [0.0] * 7, [0.0] * 7, [0.6, 0, 0.1],
                                                         [1, 0, 0, 0], list(vel), [0.0] * 3, "servo", estop=estop))


def test_page_and_its_files_are_served_by_the_console_itself() -> None:
    rig = Rig()
    page = rig.client.get("/")
    assert page.status_code == 200 and 'id="estop"' in page.text
    for src in ("/static/console.js", "/static/console.css"):
        assert src in page.text and rig.client.get(src).status_code == 200
    assert "http" not in page.text.replace('name="viewport"', "")  # no CDN, no external font
    assert "http" not in rig.client.get("/static/console.css").text


def test_estop_and_a_line_reach_the_bus_and_the_log_with_their_origin() -> None:
    rig = Rig()
    rig.robot(5_000_000)
    r = rig.client.post("/api/command", json={"type": "estop", "reason": "test"})
    assert r.json() == {"ok": True}
    (e,) = rig.published(KEYS.estop)
    assert e == EStop(True, "console: test", e.source, 5_000_000) and e.source.startswith("console testclient")
    r = rig.client.post("/api/command", json={"type": "line", "start": [250, 300], "end": [380, 300],
                                              "speed_mm_s": 5, "tissue": "lamb_liver"}).json()
    (t,) = rig.published(KEYS.target)
    assert r["ok"] and t == Target([250.0, 300.0], [380.0, 300.0], 5.0, r["line_id"], "lamb_liver")
    bad = rig.client.post("/api/command", json={"type": "line", "start": [1], "end": [2, 3]})
    assert bad.status_code == 400 and "start must be" in bad.json()["error"]
    rows = [json.loads(x) for x in rig.log_lines]
    assert [(x["command"], x["ok"]) for x in rows] == [("estop", True), ("line", True), ("line", False)]
    assert all(x["origin"].startswith("testclient:") for x in rows)


def test_estop_goes_out_at_control_priority() -> None:
    sent: list[QoS] = []
    rig = Rig()
    original = rig.svc.bus.publish

    def spy(key, msg, qos=QoS.DATA):
        sent.append(qos)
        original(key, msg, qos)

    rig.svc.bus.publish = spy  # type: ignore[method-assign]
    rig.svc.command({"type": "estop"}, "127.0.0.1:1")
    assert sent == [QoS.CONTROL]


def test_release_over_the_control_socket_takes_the_confirmation() -> None:
    rig = Rig()
    with rig.client.websocket_connect("/ws/control") as ws:
        def ask(body):
            ws.send_json(body)
            while True:
                msg = ws.receive_json()
                if msg["type"] == "reply" and msg["id"] == body["id"]:
                    return msg

        state = ws.receive_json()
        assert state["type"] == "state" and state["robot"] is None
        refused = ask({"id": 1, "type": "release_confirm", "nonce": "guess"})
        assert not refused["ok"] and "no pending release" in refused["error"]
        assert rig.published(KEYS.estop) == []
        nonce = ask({"id": 2, "type": "release_request"})["nonce"]
        assert ask({"id": 3, "type": "release_confirm", "nonce": nonce})["ok"]
        (e,) = rig.published(KEYS.estop)
        assert e.engage is False
        assert not ask({"id": 4, "type": "teleport"})["ok"]


def test_abort_asks_servo_and_reports_its_answer() -> None:
    rig = Rig()
    box = rig.system.queryable(KEYS.servo_cmd("abort"))

    def servo() -> None:
        q = box.recv(5.0)
        assert q is not None and "console" in q.request().args["reason"]
        q.reply(Reply(True, data={"was_active": True, "stage": Stage.RETRACT}))

    t = threading.Thread(target=servo)
    t.start()
    r = rig.client.post("/api/command", json={"type": "abort"}).json()
    t.join()
    assert r["ok"] and r["servo"]["stage"] == Stage.RETRACT
    rig2 = Rig()  # no servo on the bus: refused with the reason, not hung
    r = rig2.client.post("/api/command", json={"type": "abort"}).json()
    assert not r["ok"] and "no queryable" in r["error"]


def test_token_is_required_everywhere_once_set() -> None:
    rig = Rig(ConsoleConfig(host="0.0.0.0"), token="tok")
    assert rig.client.get("/").status_code == 401
    assert rig.client.get("/static/console.js").status_code == 401
    assert rig.client.post("/api/command", json={"type": "estop"}).status_code == 401
    with pytest.raises(WebSocketDisconnect), rig.client.websocket_connect("/ws/control") as ws:
        ws.receive_json()
    assert rig.published(KEYS.estop) == []
    page = rig.client.get("/?token=tok")  # the page sets a cookie the rest of the page uses
    assert page.status_code == 200
    assert rig.client.get("/static/console.js").status_code == 200
    assert rig.client.post("/api/command", json={"type": "estop"}, headers={"X-DRS-Token": "tok"}).json()["ok"]


def test_cross_origin_pages_may_not_drive_the_arm() -> None:
    rig = Rig()
    r = rig.client.post("/api/command", json={"type": "estop"}, headers={"Origin": "http://evil.example"})
    assert r.status_code == 403
    with pytest.raises(WebSocketDisconnect), \
            rig.client.websocket_connect("/ws/control", headers={"Origin": "http://evil.example"}) as ws:
        ws.receive_json()
    assert rig.published(KEYS.estop) == []
    ok = rig.client.post("/api/command", json={"type": "estop"}, headers={"Origin": "http://127.0.0.1:8470"})
    assert ok.status_code == 200


def test_read_token_from_a_file(tmp_path) -> None:
    (tmp_path / "t").write_text("abc\n")
    assert read_token(ConsoleConfig(token_file=str(tmp_path / "t"))) == "abc"
    (tmp_path / "e").write_text("\n")
    with pytest.raises(ConfigError, match="empty"):
        read_token(ConsoleConfig(token_file=str(tmp_path / "e")))
    with pytest.raises(ConfigError, match="needs a token"):
        bootstrap(ConsoleConfig(host="192.168.1.5"), bus=FakeBus())


def test_video_socket_sends_jpeg_packets_with_the_overlay_and_waits_for_acks() -> None:
    rig = Rig()
    rig.robot(2_000_000_000)
    rig.system.publish(KEYS.features, Features(1, 0, [100.0, 120.0], [110.0, 121.0], [1, 0, 0, 1], [1, 0, 0, 1],
                                               True, True))
    frame = np.zeros((480, 640, 3), np.uint8)
    frame[100:200, 100:200] = (255, 0, 0)
    with rig.client.websocket_connect("/ws/video/scene") as ws:
        deadline = 0
        while not rig.svc.video.watched("scene"):
            deadline += 1
            assert deadline < 10_000
        rig.system.publish(KEYS.camera_scene, Image.from_array(frame, stamp_ns=1_990_000_000, seq=7, camera="scene"))
        header, jpeg = unpack(ws.receive_bytes())
        assert header["camera"] == "scene" and header["seq"] == 7 and header["width"] == 640
        assert header["age_ms"] == pytest.approx(10.0) and header["overlay"]["tip"] == [100.0, 120.0]
        import cv2

        img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (480, 640, 3) and img[150, 150, 2] > 200  # red stays red (RGB -> BGR)
        ws.send_text("ack")
    assert not rig.svc.video.watched("scene")


def test_frames_nobody_watches_are_not_encoded_and_bad_frames_are_counted() -> None:
    rig = Rig()
    assert not any(key == KEYS.camera_scene for key, _ in rig.hub.subs)  # no frames cross until a page watches
    rig.system.publish(KEYS.camera_scene, Image.from_array(np.zeros((4, 4, 3), np.uint8), stamp_ns=1, seq=0,
                                                           camera="scene"))
    assert rig.svc.video.encoded["scene"] == 0
    rig.system.publish(KEYS.camera_scene, b"not msgpack")
    assert rig.svc.decoder.total == 0  # frames nobody watches are not even decoded
    rig.system.publish(KEYS.servo_status, b"\x81\xa1x\x01")
    assert rig.client.get("/api/state").json()["rejected_payloads"] == {KEYS.servo_status: 1}


def test_targets_from_anyone_become_the_planned_path() -> None:
    rig = Rig()
    rig.system.publish(KEYS.target, b'{"start": [10, 20], "end": [200, 20], "id": "cli-1"}\n')
    rig.system.publish(KEYS.servo_status, ServoStatus(5, 0, Stage.APPROACH, "cli-1"))
    planned = rig.client.get("/api/state").json()["planned"]
    assert planned["line_id"] == "cli-1" and planned["state"] == Stage.APPROACH and not planned["from_console"]


def test_reports_are_listed_and_served_inside_their_directory_only(tmp_path) -> None:
    (tmp_path / "demo" / "report").mkdir(parents=True)
    (tmp_path / "demo" / "report" / "report.md").write_text("# drs-scan demo: lamb_liver\n\ntext\n")
    (tmp_path / "secret.txt").write_text("no")
    rig = Rig(ConsoleConfig(reports_dir=str(tmp_path / "demo")))
    (row,) = rig.client.get("/api/reports").json()
    assert row["path"] == "report/report.md" and row["title"] == "drs-scan demo: lamb_liver"
    assert "lamb_liver" in rig.client.get("/reports/report/report.md").text
    assert rig.client.get("/reports/../secret.txt").status_code == 404
    assert rig.client.get("/reports/%2e%2e/secret.txt").status_code == 404


def test_deploy_yaml_holds_only_valid_overrides() -> None:
    from common.config import load_config
    from common.service import DEPLOY_DIR

    assert load_config(ConsoleConfig, DEPLOY_DIR / "console.yaml") == ConsoleConfig()


def test_drs_console_refuses_a_public_bind_without_a_token(capsys) -> None:
    from drs_scan.cli import main

    assert main(["console", "--host", "0.0.0.0", "--port", "1"]) == 1
    assert "needs a token" in capsys.readouterr().err


def test_an_area_goes_out_as_json_and_anyone_s_area_is_the_planned_region() -> None:
    rig = Rig()
    r = rig.client.post("/api/command", json={"type": "area", "polygon": [[100, 100], [200, 100], [150, 180]],
                                              "spacing_mm": 2, "speed_mm_s": 5, "tissue": ""}).json()
    assert r["ok"]
    (payload,) = [p for k, p in rig.svc.bus.published if k == KEYS.target]  # type: ignore[attr-defined]
    assert json.loads(payload)["id"] == r["line_id"] and json.loads(payload)["spacing_mm"] == 2.0
    rig.system.publish(KEYS.target, b'{"polygon": [[1, 1], [50, 1], [20, 40]], "id": "cli-area"}')
    planned = rig.client.get("/api/state").json()["planned"]
    assert planned["line_id"] == "cli-area" and planned["polygon"] == [[1.0, 1.0], [50.0, 1.0], [20.0, 40.0]]
    assert rig.svc.decoder.total == 0  # an area is not a malformed line


def test_frames_over_the_rate_are_not_encoded() -> None:
    from services.console.config import VideoConfig
    from services.console.video import VideoHub

    hub = VideoHub(VideoConfig(wrist_max_fps=10.0))
    hub.listen("wrist", lambda: None)
    img = Image.from_array(np.zeros((8, 8), np.uint8), stamp_ns=0, seq=0, camera="wrist")
    sent = [hub.on_image("wrist", img, t_ms, {}) for t_ms in (0.0, 33.0, 66.0, 100.0, 133.0, 200.0)]
    assert sent == [True, False, False, True, False, True] and hub.encoded["wrist"] == 3
