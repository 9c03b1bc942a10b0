"""The surgeon's console in a real browser (headless Debian Chromium driven by Selenium) against
the system on the twin (robot_io rendering both cameras, servo, spectro and the console under
supervisord, on free ports; perception played by the oracle, which needs a fraction of the real
networks' CPU on a loaded 2-core machine: ``DRS_TEST_PERCEPTION=perception`` runs the real one,
whose scans tests/e2e/test_scan_e2e.py covers): the video advances; a line drawn with the mouse on
the live image is scanned to done; the e-stop pressed mid-scan stops the arm; its release needs
the confirmation; a bad line is refused with servo's reason; a region clicked on the image goes
out as an area target. Screenshots of each step go to
``runs/console-browser/`` (and the test's tmp dir); the figures it measured (browser fps and
frame-to-screen delay while the scan runs, e-stop delay in robot time) to ``figures.json`` there.
"""

from __future__ import annotations

import json
import os
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common import codec
from common.keys import Keys
from common.schemas import RobotState
from drs_scan.client import SystemClient
from drs_scan.demo import default_line
from tests import chromium
from tests.conftest import free_port, wait_for

pytestmark = [pytest.mark.browser, pytest.mark.e2e, pytest.mark.timeout(900)]

SHOTS = Path(__file__).resolve().parents[2] / "runs" / "console-browser"
PERCEPTION = os.environ.get("DRS_TEST_PERCEPTION", "oracle")  # or "perception" (the shipped networks)
SAMPLE = "lamb_liver"
LINE_MM = 20.0


@pytest.fixture
def browser(tmp_path):
    """Headless Chromium through the system chromedriver (never Selenium Manager: no download)."""
    if not chromium.available():
        pytest.fail(chromium.MISSING)
    driver = chromium.start_chromium(tmp_path / "chromium-profile")
    try:
        yield driver
    finally:
        driver.quit()


class Page:
    """The console page as the test sees it."""

    def __init__(self, driver: Any, out: list[Path]) -> None:
        self.d = driver
        self.out = out

    def js(self, expr: str) -> Any:
        return self.d.execute_script(f"return {expr};")

    def frames(self) -> int:
        return int(self.js("(window.drsConsole && drsConsole.stats.scene) ? drsConsole.stats.scene.frames : 0"))

    def text(self, element_id: str) -> str:
        return str(self.d.find_element("id", element_id).text)

    def stage(self) -> str:
        return self.text("stage")

    def shot(self, name: str) -> None:
        for folder in self.out:
            folder.mkdir(parents=True, exist_ok=True)
            self.d.save_screenshot(str(folder / f"{name}.png"))

    def draw(self, start: np.ndarray, end: np.ndarray) -> None:
        """Press, drag and release the mouse on the scene image from ``start`` to ``end`` (px)."""
        from selenium.webdriver.common.action_chains import ActionChains

        canvas = self.d.find_element("id", "scene")
        w, h = canvas.size["width"], canvas.size["height"]
        sx, sy = w / 640.0, h / 480.0  # the canvas shows the 640×480 image at this scale
        x0, y0 = round(start[0] * sx - w / 2), round(start[1] * sy - h / 2)  # offsets from the centre
        x1, y1 = round(end[0] * sx - w / 2), round(end[1] * sy - h / 2)
        chain = ActionChains(self.d).move_to_element_with_offset(canvas, x0, y0).click_and_hold()
        steps = 8
        for i in range(1, steps + 1):
            chain = chain.move_to_element_with_offset(canvas, x0 + (x1 - x0) * i // steps, y0 + (y1 - y0) * i // steps)
        chain.release().perform()

    def click_at(self, p: np.ndarray) -> None:
        """Click the scene image at pixel ``p``."""
        from selenium.webdriver.common.action_chains import ActionChains

        canvas = self.d.find_element("id", "scene")
        w, h = canvas.size["width"], canvas.size["height"]
        x, y = round(p[0] * w / 640.0 - w / 2), round(p[1] * h / 480.0 - h / 2)
        ActionChains(self.d).move_to_element_with_offset(canvas, x, y).click().perform()

    def click(self, element_id: str) -> None:
        self.d.find_element("id", element_id).click()

    def sent_line(self) -> str:
        return str(self.js("drsConsole.sentLine"))


def robot_still_in_estop(bus_box: Any) -> RobotState | None:
    """The newest robot state if it reports the e-stop latched with the tip still."""
    rx = bus_box.latest()
    if rx is None:
        return None
    rs = codec.decode(rx.payload, RobotState)
    speed = 1000.0 * float(np.linalg.norm(rs.tip_vel_m_s))
    return rs if rs.estop and speed < 0.5 else None


def test_console_draw_scan_estop_release_and_refusal_in_chromium(launch_system, browser, tmp_path) -> None:
    web = free_port()
    sup, bus, cfg = launch_system(["robot_io", PERCEPTION, "servo", "spectro", "console"],
                                  extra_args={"console": f"--set port={web} --set release_confirm_s=120"},
                                  timeout_s=180.0)
    keys = Keys()
    client = SystemClient(bus, keys)
    client.robot("reset", seed=1)
    centre = client.robot("sample", id=SAMPLE)["tip_pos_m"]
    client.spectro("calibrate", kind="dark")
    client.spectro("calibrate", kind="white")
    start, end = default_line(client, centre, LINE_MM)
    features_box = bus.subscribe(keys.features, capacity=64)
    height_box = bus.subscribe(keys.height, capacity=64)
    state_box = bus.subscribe(keys.robot_state, capacity=4)

    def place_above_start() -> None:
        placed = client.robot("place", x_m=centre[0] - LINE_MM / 2000 - 0.008, y_m=centre[1] + 0.006, height_mm=15.0)
        client.wait_perception_locked(features_box, height_box, int(placed["time_ns"]), 90.0)

    place_above_start()
    page = Page(browser, [tmp_path / "screens", SHOTS])
    browser.get(f"http://127.0.0.1:{web}/")

    # 1. the video advances, every service is alive on the page
    wait_for(lambda: page.frames() >= 3, 60, 0.2, "the first scene frames in the browser")
    first = page.frames()
    wait_for(lambda: page.frames() >= first + 10, 60, 0.2, "the scene video to advance")
    wait_for(lambda: all(s in page.js("drsConsole.state ? drsConsole.state.alive : []")
                         for s in ("robot_io", PERCEPTION, "servo", "spectro", "console")), 30, 0.2,
             "every service's liveliness on the page")
    page.shot("1-live")

    # 2. draw the line on the live image, start it, watch it scanned to done
    page.draw(start, end)
    drawn = page.js("drsConsole.drawn")
    assert np.allclose(drawn["start"], start, atol=2.0), (drawn, start)
    assert np.allclose(drawn["end"], end, atol=2.0), (drawn, end)
    page.click("start")
    line_id = wait_for(page.sent_line, 60, 0.1, "the page to send the line")
    wait_for(lambda: page.stage() == "scan", 240, 0.2, "the scan stage")
    fps: list[float] = []
    delays: list[float] = []
    ages: list[float] = []
    mid_shot = False
    deadline = time.monotonic() + 400
    while page.stage() in ("approach", "scan") and time.monotonic() < deadline:
        stats = page.js("drsConsole.stats.scene")
        fps.append(float(stats["fps"]))
        delays.extend(float(x) for x in stats["delays"][-5:])
        ages.extend(float(x) for x in stats["ages"][-5:])
        progress = float(page.js("drsConsole.state.servo.progress"))
        if not mid_shot and progress > 0.4:
            page.shot("2-scanning")
            mid_shot = True
        time.sleep(0.5)
    wait_for(lambda: page.stage() == "done", 120, 0.2, "the line to be done")
    assert "done" in page.text("message") and line_id in page.text("message"), page.text("message")
    track = page.js("drsConsole.state.track")
    assert len(track) > 10, "no travelled path drawn"
    assert page.js("drsConsole.state.spectrum") is not None, "no live spectrum on the page"
    page.shot("3-done")

    # 3. a second scan, e-stopped mid-scan from the page: the arm stops
    place_above_start()
    page.draw(start, end)
    page.click("start")
    wait_for(lambda: page.sent_line() != line_id, 60, 0.1, "the second line to be sent")
    wait_for(lambda: page.stage() == "scan" and float(page.js("drsConsole.state.servo.progress")) > 0.2, 240, 0.1,
             "the second line to be scanning")
    page.click("estop")
    still = wait_for(lambda: robot_still_in_estop(state_box), 10, 0.02, "the arm to stop in e-stop")
    wait_for(lambda: page.text("estop-state") == "E-STOP LATCHED", 30, 0.1, "the page to show the latch")
    estop_ms = wait_for(lambda: page.js("drsConsole.state && drsConsole.state.estop_delay_ms"), 30, 0.1,
                        "the console's e-stop timing")
    assert page.stage() == "aborted" or "e-stop" in page.text("reason"), page.text("reason")
    page.shot("4-estop")

    # 4. releasing takes the dialog's confirmation
    page.click("release")
    wait_for(lambda: browser.find_element("id", "release-dialog").is_displayed(), 30, 0.1, "the release dialog")
    assert not browser.find_element("id", "release-confirm").is_enabled()  # not before the box is ticked
    assert browser.execute_script(  # the e-stop stays on top and clickable while the dialog is open
        "const b = document.getElementById('estop').getBoundingClientRect();"
        "return document.elementFromPoint(b.x + b.width / 2, b.y + b.height / 2).closest('#estop') !== null;")
    page.shot("5-release-dialog")
    page.click("release-check")
    page.click("release-confirm")
    wait_for(lambda: page.text("estop-state") == "e-stop clear", 60, 0.1, "the e-stop released")
    assert not robot_still_in_estop(state_box)

    # 5. a bad line (too short) is refused, with servo's reason on the page
    page.draw(start, start + np.array([2.0, 0.0]))
    page.click("start")
    wait_for(lambda: "refused by servo" in page.text("message"), 60, 0.1, "the refusal on the page")
    assert "minimum" in page.text("message"), page.text("message")
    page.shot("6-refused")

    # 6. a region clicked on the image goes out as an area target and becomes the planned outline
    # (too small to scan: a servo with area targets refuses it, one without refuses its form)
    browser.find_element("css selector", "input[name=mode][value=region]").click()
    for du, dv in ((0, 0), (6, 0), (3, 5), (0, 0)):  # the last click, on the first vertex, closes it
        page.click_at(start + np.array([du, dv]))
    assert len(page.js("drsConsole.drawn.polygon")) == 3
    page.click("start")
    wait_for(lambda: page.sent_line().startswith("console-area-"), 60, 0.1, "the region sent")
    wait_for(lambda: len(page.js("(drsConsole.state.planned || {}).polygon || []")) == 3, 30, 0.1,
             "the region as the planned outline")
    page.shot("7-region")

    # every command the page sent is in the command log, with its origin
    entries = [json.loads(x) for x in (Path(cfg.run_dir) / "logs" / "console-commands.jsonl").read_text().splitlines()]
    kinds = [e["command"] for e in entries]
    assert kinds.count("line") == 3 and kinds.count("area") == 1, kinds
    assert "estop" in kinds and "release_confirm" in kinds, kinds
    assert all(e["origin"].startswith("127.0.0.1:") for e in entries), entries

    figures = {"perception": PERCEPTION, "load_avg_1min": os.getloadavg()[0],
               "estop_page_to_still_ms_robot_time": estop_ms, "still_stamp_ns": still.stamp_ns,
               "scan_fps_samples": len(fps), "scan_fps_median": statistics.median(fps) if fps else None,
               "scan_fps_min": min(fps) if fps else None,
               "frame_to_screen_ms_median": statistics.median(delays) if delays else None,
               "frame_to_screen_ms_p90": float(np.percentile(delays, 90)) if delays else None,
               "frame_age_at_console_ms_robot_median": statistics.median(ages) if ages else None,
               "note": "fps and frame-to-screen delay (console receipt -> drawn, wall) measured in the page "
                       "during approach+scan; frame age at the console: robot time from render to receipt"}
    print("console browser figures:", json.dumps(figures))
    for folder in (tmp_path, SHOTS):
        (folder / "figures.json").write_text(json.dumps(figures, indent=2) + "\n")
