"""``drs bench latency --json FILE``: camera frame → twist at robot_io, during a real scan.

Launches the system as ``drs up`` does (:func:`drs_scan.launch.up`: robot_io on the twin with
both cameras rendering, the real perception service with the weights in ``models/perception``,
servo, spectro, the session recorder; under supervisord, each service pinned as deployed) on
free loopback ports in a run directory of its own, resets the twin, calibrates the
spectrometer, starts the latency listener (:mod:`drs_scan.latency`: a separate process with its
own Zenoh session, its threads reniced by ``--listener-nice``) and runs ``--lines`` approach +
scan trials on ``--sample`` (:func:`drs_scan.trials.run_trials`: place the tip, send the
``Target``, follow it to done or aborted). Then it pairs every fresh twist sent during
approach or scan with the scene frame whose stamp it carries (:func:`drs_scan.latency.pair`).

Reported: ``e2e_latency_ms_p50`` / ``e2e_latency_ms_p99`` (wall ms from the frame's arrival to
the twist's arrival, both at the listener on the same host: the frame as perception receives it,
the twist as robot_io does), the per-hop split (frame → features, features → twist), the sample
count, the load average before and after, and the robot's real-time factor (robot_io's own
figure and the one seen in its state stream). Target: p99 ≤ 50 ms (issue 6).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

from ._bench_registry import add_bench, emit_json

log = logging.getLogger(__name__)
TARGET_P99_MS = 50.0


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def run_bench(args: argparse.Namespace) -> dict[str, Any]:
    """Launch, scan, measure, shut down; the JSON-able result."""
    from common.bus import ZenohBus
    from common.keys import Keys

    from .. import launch
    from ..client import SystemClient
    from ..evaluation import h_star_of, servo_config
    from ..latency import Listener, pair, stream_rtf, summarise
    from ..trials import TrialConfig, run_trials

    started = time.monotonic()
    load_before = _load()
    lcfg = launch.load_launch_config(args.launch_set)
    lcfg.run_dir = args.run_dir
    lcfg.ports = launch.free_ports()
    # the loop's services as `drs up` starts them, without the console (a web page on a fixed
    # HTTP port, not part of the loop measured here; name it in --services to include it)
    lcfg.services = args.services or [s for s in lcfg.services if s != "console"]
    sets = {"robot_io": args.robot_set + ([f"real_time_factor={args.rtf}"] if args.rtf is not None else []),
            "perception": args.perception_set, "servo": args.servo_set}
    lcfg.extra_args = {svc: " ".join(a for s in v for a in ("--set", s)) for svc, v in sets.items() if v}
    tcfg = TrialConfig(trials=args.lines, seed=args.seed, line_length_mm=[args.line_length_mm] * 2,
                       start_height_mm=[args.start_height_mm] * 2, start_lateral_mm=args.start_lateral_mm,
                       speed_mm_s=args.speed_mm_s)
    launch.Supervisor(lcfg).shutdown()  # a supervisord left over in this run directory
    sup = launch.up(lcfg)
    listener = None
    try:
        if args.robot_nice:  # robot_io's control loop only (its bus threads keep their priority)
            launch.renice(sup.pid("robot_io"), args.robot_nice, all_threads=False)
        with ZenohBus(launch.client_bus_config(lcfg)) as bus:
            client = SystemClient(bus, Keys())
            client.robot("reset", seed=args.twin_seed)
            if "spectro" in lcfg.services:
                client.spectro("calibrate", kind="dark")
                client.spectro("calibrate", kind="white")
            listener = Listener(lcfg.endpoints(), Path(args.run_dir) / "latency_arrivals.json")
            listener.wait_ready(60.0, nice=args.listener_nice)
            t_scan = time.monotonic()
            load_start = _load()
            h_star = h_star_of(servo_config(args.servo_set), args.sample)
            records = run_trials(client, args.sample, tcfg, h_star_mm=h_star)
            scan_wall_s = time.monotonic() - t_scan
            load_end = _load()
            robot_status = client.robot("status")
        arrivals = listener.finish()
        listener = None
    finally:
        if listener is not None:
            listener.kill()
        sup.shutdown()
    p = pair(arrivals)
    result = summarise(p, arrivals)
    p99 = result["e2e_latency_ms_p99"]
    rtf_stream = stream_rtf(arrivals)
    return {
        "bench": "latency",
        "command": " ".join(["drs", *sys.argv[1:]]),
        **result,
        "target": f"e2e_latency_ms_p99 <= {TARGET_P99_MS:g}",
        "meets_target": bool(p99 is not None and p99 <= TARGET_P99_MS),
        "load_average": {"before_launch": load_before, "scan_start": load_start, "scan_end": load_end},
        "real_time_factor": {"robot_io": robot_status.get("real_time_factor"),
                             "state_stream": round(rtf_stream, 3) if rtf_stream is not None else None,
                             "paced_to": args.rtf if args.rtf is not None else "deploy/robot_io.yaml"},
        "lines": [{k: r.row()[k] for k in ("line_id", "final_stage", "servo_reason", "success", "duration_s",
                                           "line_length_mm")} for r in records],
        "scan_wall_s": round(scan_wall_s, 1),
        "wall_s": round(time.monotonic() - started, 1),
        "services": lcfg.services,
        "robot_nice": args.robot_nice,
        "listener_nice": args.listener_nice,
        "sets": {k: v for k, v in sets.items() if v},
        "run_dir": str(Path(args.run_dir).resolve()),
    }


def cmd_bench(args: argparse.Namespace) -> int:
    result = run_bench(args)
    emit_json(result, args.json)
    return 0 if (result["meets_target"] or not args.strict) else 1


def register(sub: argparse._SubParsersAction) -> None:
    """Register ``drs bench latency``."""
    p = add_bench(sub, "latency", "camera frame -> twist at robot_io during a real scan (p50/p99, per hop)",
                  cmd_bench)
    p.add_argument("--sample", default="liver_phantom", help="sample to scan (default liver_phantom)")
    p.add_argument("--lines", type=int, default=2, help="approach + scan trials (default 2)")
    p.add_argument("--line-length-mm", type=float, default=35.0)
    p.add_argument("--start-height-mm", type=float, default=10.0, help="start pose above the surface")
    p.add_argument("--start-lateral-mm", type=float, default=5.0, help="start pose within +- this of the line start")
    p.add_argument("--speed-mm-s", type=float, default=5.0)
    p.add_argument("--seed", type=int, default=0, help="seed of the lines and start poses")
    p.add_argument("--twin-seed", type=int, default=1, help="seed of the twin's reset")
    p.add_argument("--rtf", type=float, default=None,
                   help="robot_io real-time factor to pace to (default: deploy/robot_io.yaml; 0 = as fast as possible)")
    p.add_argument("--robot-nice", type=int, default=0,
                   help="niceness added to robot_io's control-loop thread (default 0: as `drs up` launches it)")
    p.add_argument("--listener-nice", type=int, default=-10,
                   help="niceness added to the latency listener's threads (default -10; needs the privilege)")
    p.add_argument("--services", nargs="+", default=None,
                   help="programs to launch (default deploy/launch.yaml: robot_io perception servo spectro recorder)")
    p.add_argument("--launch-set", action="append", default=[], metavar="KEY=VALUE",
                   help="deploy/launch.yaml override, e.g. nice.robot_io=10")
    p.add_argument("--robot-set", action="append", default=[], metavar="KEY=VALUE", help="robot_io override")
    p.add_argument("--perception-set", action="append", default=[], metavar="KEY=VALUE", help="perception override")
    p.add_argument("--servo-set", action="append", default=[], metavar="KEY=VALUE", help="servo override")
    p.add_argument("--run-dir", default="runs/bench/latency", help="run directory (logs, recordings)")
    p.add_argument("--strict", action="store_true", help="exit 1 if p99 is over the target")
