"""The console's own costs, in a real browser, with the twin left out (its render rate on a
shared machine would set the frame rate): a synthetic source publishes 640×480 rgb8 scene frames
at ``--fps`` of wall time (``stamp_ns`` = the wall clock since the epoch, so the page can time a
frame from its publication to the screen), grey wrist frames at 10 Hz, features and robot states
at 100 Hz, on real Zenoh; the console runs as its own process; headless Chromium shows the page.

Measured (wall, one host): the browser's frame rate; publish → drawn delay per frame (the page
draws in a requestAnimationFrame after decoding); page e-stop click → EStop on the bus (the
click's time taken in the page, the arrival in this process). The robot side of the e-stop (the
arm still after the command) is the browser test's figure on the twin (docs/console.md).

    .venv/bin/python benchmarks/console_bench.py --seconds 20 --json docs/bench/console.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.bus import BusConfig, QoS, ZenohBus  # noqa: E402
from common.keys import Keys  # noqa: E402
from common.schemas import Features, Image, RobotState  # noqa: E402
from tests import chromium  # noqa: E402
from tests.conftest import free_port  # noqa: E402


def publish(bus: ZenohBus, keys: Keys, fps: float, stop: threading.Event) -> None:
    """Scene frames at ``fps``, wrist frames every third, features and robot states (wall-paced)."""
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    wrist = rng.integers(0, 255, (240, 320), dtype=np.uint8)
    period = 1.0 / fps
    t_next = time.monotonic()
    seq = 0
    while not stop.is_set():
        now_ns = time.time_ns()
        frame = np.roll(base, 4 * seq, axis=1)  # something that moves
        bus.publish(keys.camera_scene, Image.from_array(frame, stamp_ns=now_ns, seq=seq, camera="scene"), QoS.IMAGE)
        if seq % 3 == 0:
            bus.publish(keys.camera_wrist, Image.from_array(wrist, stamp_ns=now_ns, seq=seq // 3, camera="wrist"),
                        QoS.IMAGE)
        u = 320 + 100 * np.sin(seq / 20)
        bus.publish(keys.features, Features(now_ns, seq, [u, 240.0], [u + 5, 250.0], [1, 0, 0, 1], [1, 0, 0, 1],
                                            True, True))
        for k in range(3):
            bus.publish(keys.robot_state, RobotState(now_ns + k, 3 * seq + k, [0.0] * 7, [0.0] * 7, [0.6, 0, 0.1],
                                                     [1, 0, 0, 0], [0.0] * 3, [0.0] * 3, "idle"))
        seq += 1
        t_next += period
        time.sleep(max(0.0, t_next - time.monotonic()))


def wait(cond, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(0.1)
    raise SystemExit(f"console bench: timed out waiting for {what}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=20.0, help="how long the frame rate and delay are sampled")
    p.add_argument("--fps", type=float, default=30.0, help="scene frames published per second (wall)")
    p.add_argument("--estops", type=int, default=10, help="e-stop clicks timed")
    p.add_argument("--json", default="", help="write the result here as well")
    args = p.parse_args()
    if not chromium.available():
        raise SystemExit(chromium.MISSING)
    keys = Keys()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    web = free_port()
    stop = threading.Event()
    with ZenohBus(BusConfig(listen=[endpoint])) as bus, tempfile.TemporaryDirectory() as tmp:
        estops: list[int] = []
        bus.subscribe(keys.estop, 64, handler=lambda rx: estops.append(time.time_ns()))
        console = subprocess.Popen([sys.executable, "-m", "services.console", "--connect", endpoint,
                                    "--set", f"port={web}", "--set", "reports_dir="], cwd=ROOT,
                                   env=dict(os.environ, PYTHONUNBUFFERED="1"), stdout=subprocess.DEVNULL,
                                   stderr=open(Path(tmp) / "console.log", "w"))  # noqa: SIM115
        source = threading.Thread(target=publish, args=(bus, keys, args.fps, stop), daemon=True)
        source.start()
        driver = chromium.start_chromium(Path(tmp) / "profile")
        try:
            wait(lambda: _get(driver, web), 180, "the console page")
            js = driver.execute_script
            wait(lambda: js("return window.drsConsole && drsConsole.stats.scene && drsConsole.stats.scene.frames > 30"),
                 180, "frames in the page")
            frames0 = js("return drsConsole.stats.scene.frames")
            fps: list[float] = []
            t0 = time.monotonic()
            while time.monotonic() - t0 < args.seconds:
                time.sleep(1.0)
                fps.append(float(js("return drsConsole.stats.scene.fps")))
            elapsed = time.monotonic() - t0
            frames = js("return drsConsole.stats.scene.frames") - frames0
            log = js("return drsConsole.stats.scene.log")
            delays = [drawn_ms - stamp_ns / 1e6 for _, stamp_ns, drawn_ms in log]
            clicks: list[float] = []
            for _ in range(args.estops):
                n = len(estops)
                clicks.append(float(js("const t = Date.now(); document.getElementById('estop').click(); return t;")))
                wait(lambda n=n: len(estops) > n, 10, "the e-stop on the bus")
                time.sleep(0.3)
            click_ms = [(estops[i] / 1e6) - clicks[i] for i in range(len(clicks))]
        finally:
            driver.quit()
            stop.set()
            console.terminate()
            console.wait(15)
    out = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores (shared), load {os.getloadavg()[0]:.1f}",
        "published_fps": args.fps,
        "browser_fps_median": statistics.median(fps), "browser_fps_min": min(fps),
        "browser_frames_per_s": frames / elapsed,
        "publish_to_screen_ms": {"median": statistics.median(delays), "p90": float(np.percentile(delays, 90)),
                                 "max": max(delays), "n": len(delays)},
        "estop_click_to_bus_ms": {"median": statistics.median(click_ms), "max": max(click_ms), "n": len(click_ms)},
        "command": "python benchmarks/console_bench.py " + " ".join(sys.argv[1:]),
    }
    text = json.dumps(out, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


def _get(driver, port: int) -> bool:
    try:
        driver.get(f"http://127.0.0.1:{port}/")
    except Exception:  # noqa: BLE001 - the console may still be starting
        return False
    return True


if __name__ == "__main__":
    sys.exit(main())
