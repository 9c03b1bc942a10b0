"""``drs rig check``: the cameras, arm and spectrometer this host finds, in one table, with the
fix for each that is missing (``--json FILE`` too). See :mod:`drs_scan.rig`."""

from __future__ import annotations

import argparse

from ._bench_registry import add_bench, emit_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("rig", help="the real cell: what this host finds (drs rig check)")
    rig_sub = p.add_subparsers(dest="rig_command", required=True, metavar="COMMAND")
    c = rig_sub.add_parser("check", help="probe the cameras, the arm and the spectrometer; print one table")
    c.add_argument("--config", default=None, help="robot_io YAML (default deploy/robot_io.yaml)")
    c.add_argument("--spectro-config", default=None, help="spectro YAML (default deploy/spectro.yaml)")
    c.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="robot_io override, e.g. backend=iiwa, wrist.source=realsense")
    c.add_argument("--spectro-set", action="append", default=[], metavar="KEY=VALUE", help="spectro override")
    c.add_argument("--frames", type=int, default=5, help="frames read from each camera (default 5)")
    c.add_argument("--arm-steps", type=int, default=200, help="control steps of the twin/kinematic arm")
    c.add_argument("--json", default=None, metavar="FILE", help="also write the rows as JSON")
    c.set_defaults(func=cmd_rig_check)
    register_bench(sub)


def cmd_rig_check(args: argparse.Namespace) -> int:
    """Print the table; 0 if every enabled part was found, 1 otherwise."""
    from common.config import load_config
    from services.robot_io.config import RobotIoConfig
    from services.spectro.config import SpectroConfig

    from ..rig import ROBOT_IO_YAML, SPECTRO_YAML, all_found, format_table, rig_check, write_json

    robot_cfg = load_config(RobotIoConfig, args.config or ROBOT_IO_YAML, args.set)
    spectro_cfg = load_config(SpectroConfig, args.spectro_config or SPECTRO_YAML, args.spectro_set)
    rows = rig_check(robot_cfg, spectro_cfg, frames=args.frames, arm_steps=args.arm_steps)
    print(format_table(rows))
    if args.json:
        write_json(rows, args.json)
        print(f"drs: rig check written to {args.json}")
    return 0 if all_found(rows) else 1


def register_bench(sub: argparse._SubParsersAction) -> None:
    """``drs bench camera-clock``: the camera-only robot_io's host->robot clock map over Zenoh."""
    p = add_bench(sub, "camera-clock", "error of the camera host's robot-clock mapping over Zenoh loopback",
                  cmd_bench_camera_clock)
    p.add_argument("--seconds", type=float, default=5.0, help="run length (wall time)")
    p.add_argument("--state-hz", type=float, default=200.0, help="RobotState rate of the stand-in arm")


def cmd_bench_camera_clock(args: argparse.Namespace) -> int:
    """An arm stand-in publishes RobotState stamped ``host_ns + K`` (a known robot clock) on one
    Zenoh session; a second session maps its host clock as the camera-only robot_io does
    (:class:`~services.robot_io.cameras.ClockMap` fed with each state's stamp and arrival time).
    Every 10 ms the mapped offset is compared with K: its error is the mapping error of a frame's
    stamp (same host, so the true offset is known). Medians and p99 of |error| after the first second."""
    import threading
    import time

    import numpy as np

    from common.bus import BusConfig, QoS, ZenohBus
    from common.codec import decode
    from common.keys import Keys
    from common.rate import WallRate
    from common.schemas import RobotState
    from services.robot_io.cameras import ClockMap, host_ns

    from ..launch import free_ports

    k_ns = 123_456_789_000
    endpoint = f"tcp/127.0.0.1:{next(iter(free_ports().values()))}"
    keys = Keys()
    arm_bus, cam_bus = ZenohBus(BusConfig(listen=[endpoint])), ZenohBus(BusConfig(connect=[endpoint]))
    clock, stop = ClockMap(), threading.Event()
    latencies: list[int] = []

    def on_state(item) -> None:  # noqa: ANN001 - a bus Received
        msg = decode(item.payload, RobotState)
        clock.observe(msg.stamp_ns, item.wall_ns)
        latencies.append(item.wall_ns - (msg.stamp_ns - k_ns))

    cam_bus.subscribe(keys.robot_state, capacity=256, handler=on_state)

    def arm() -> None:
        pacer, seq = WallRate(args.state_hz), 0
        while not stop.is_set():
            cam_state = RobotState(host_ns() + k_ns, seq, [0.0] * 7, [0.0] * 7, [0.5, 0, 0.2], [0, 1, 0, 0],
                                   [0, 0, 0], [0, 0, 0], "idle")
            arm_bus.publish(keys.robot_state, cam_state, QoS.DATA)
            seq += 1
            pacer.sleep()

    thread = threading.Thread(target=arm, daemon=True)
    thread.start()
    errors, spreads = [], []
    t0 = time.monotonic()
    sampler = WallRate(100.0)
    while time.monotonic() - t0 < args.seconds:
        sampler.sleep()
        if clock.synced and time.monotonic() - t0 > 1.0:
            errors.append(clock.offset_ns - k_ns)
            spreads.append(clock.spread_ns)
    stop.set()
    thread.join(2.0)
    cam_bus.close()
    arm_bus.close()
    err_ms = np.abs(np.asarray(errors, float)) / 1e6
    result = {"bench": "camera-clock", "seconds": args.seconds, "state_hz": args.state_hz,
              "samples": len(errors), "states": len(latencies),
              "offset_error_ms_median": float(np.median(np.asarray(errors, float)) / 1e6),
              "abs_offset_error_ms_p99": float(np.percentile(err_ms, 99)),
              "abs_offset_error_ms_max": float(err_ms.max()),
              "state_latency_ms_median": float(np.median(latencies) / 1e6),
              "state_latency_ms_p99": float(np.percentile(latencies, 99) / 1e6),
              "window_spread_ms_median": float(np.median(spreads) / 1e6)}
    emit_json(result, args.json)
    return 0
