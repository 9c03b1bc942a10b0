"""How soon the perception service is ready: wall seconds from starting ``python -m
services.perception`` (the shipped weights, its deploy/perception.yaml) to its liveliness token
and to its first valid features (tip and light both valid), and the CPU seconds it had used by
then (user + system), fed twin-rendered scene and wrist
frames at 30 Hz from the start (seed 100, the held-out sample, as ``drs bench perception``
renders them).

``python benchmarks/perception_ready.py [--runs 3] [--set runtime=torch ...] [--cwd DIR]``
prints JSON: per run the two times, and their medians. ``--cwd`` starts the service of another
checkout (e.g. an older commit's tree, to compare start-ups in one sitting); free loopback port.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def frames(n: int = 10):  # type: ignore[no-untyped-def]
    """Scene and wrist frames of the held-out sample rendered by the twin (seed 100)."""
    import tempfile

    from drs_scan.commands.perception import TEST_SAMPLES, TwinDataGenerator
    from services.perception.dataset import load_scene, load_wrist

    gen = TwinDataGenerator(seed=100, spectra=False)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            gen.scene_split(tmp, "test", TEST_SAMPLES, n)
            gen.wrist_split(tmp, "test", TEST_SAMPLES, n)
            sc, wr = load_scene(tmp, "test"), load_wrist(tmp, "test")
            return [sc.image(i) for i in range(len(sc))], list(wr.images)
    finally:
        gen.close()


def one_run(cwd: Path, sets: list[str], scenes, wrists, timeout_s: float = 60.0) -> dict[str, float | None]:  # type: ignore[no-untyped-def]
    from common import codec
    from common.bus import BusConfig, QoS, ZenohBus
    from common.keys import Keys
    from common.schemas import Features, Image

    keys = Keys()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, DRS_LOG_LEVEL="WARNING", PYTHONPATH=str(cwd))
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "services.perception", "--listen", endpoint,
                             *[a for s in sets for a in ("--set", s)]], cwd=cwd, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    alive_s = valid_s = cpu_s = None
    try:
        with ZenohBus(BusConfig(connect=[endpoint])) as bus:
            watch = bus.watch_liveliness(keys.alive("perception"))
            feats = bus.subscribe(keys.features, capacity=256)
            k = 0
            next_t = time.monotonic()
            while time.monotonic() - t0 < timeout_s and valid_s is None:
                if alive_s is None and watch.alive():
                    alive_s = time.monotonic() - t0
                k += 1
                stamp = k * 33_333_333
                i = k % len(scenes)
                bus.publish(keys.camera_scene, Image.from_array(scenes[i], stamp_ns=stamp, seq=k, camera="scene"),
                            QoS.IMAGE)
                bus.publish(keys.camera_wrist, Image.from_array(wrists[i], stamp_ns=stamp, seq=k, camera="wrist"),
                            QoS.IMAGE)
                for rx in feats.drain():
                    f = codec.decode(rx.payload, Features)
                    if f.tip_valid and f.light_valid and valid_s is None:
                        valid_s = time.monotonic() - t0
                        cpu_s = cpu_seconds(proc.pid)
                next_t += 1 / 30
                time.sleep(max(0.0, next_t - time.monotonic()))
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:  # a loaded machine: it gets its turn late
            proc.kill()
            proc.wait()
    return {"liveliness_s": None if alive_s is None else round(alive_s, 2),
            "first_valid_features_s": None if valid_s is None else round(valid_s, 2),
            "cpu_s_at_first_valid": None if cpu_s is None else round(cpu_s, 2)}


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds the process has used (Linux /proc): the start-up's cost in CPU
    time, which a loaded machine stretches less than the wall time."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--set", action="append", default=[], help="perception override KEY=VALUE")
    p.add_argument("--cwd", default=str(ROOT), help="the checkout whose service is started")
    args = p.parse_args()
    sys.path.insert(0, str(ROOT))
    scenes, wrists = frames()
    runs = [one_run(Path(args.cwd).resolve(), args.set, scenes, wrists) for _ in range(args.runs)]
    med: dict[str, float | None] = {}
    for k in ("liveliness_s", "first_valid_features_s", "cpu_s_at_first_valid"):
        got = [float(v) for r in runs if (v := r[k]) is not None]
        med[k] = statistics.median(got) if got else None
    print(json.dumps({"bench": "perception_ready", "command": " ".join(["python", *sys.argv]), "cwd": args.cwd,
                      "runs": runs, "median": med, "load_average": [round(x, 2) for x in os.getloadavg()]},
                     indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
