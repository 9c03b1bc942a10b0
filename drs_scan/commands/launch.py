"""``drs up``, ``drs down`` and ``drs status``."""

from __future__ import annotations

import argparse
import json
import time

from common import codec
from common.bus import wait_tokens
from common.errors import DrsError
from common.schemas import Request, ServoStatus

from .. import launch
from ..client import add_discover_option, cli_bus


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("up", help="start the services under supervisord and wait until they are alive")
    p.add_argument("services", nargs="*", help=f"services to start (default: all of {list(launch.SERVICES)})")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override deploy/launch.yaml (e.g. run_dir=runs/x)")
    p.add_argument("--no-wait", action="store_true", help="do not wait for liveliness tokens")
    p.set_defaults(func=cmd_up)

    p = sub.add_parser("down", help="stop every service and the supervisor")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.set_defaults(func=cmd_down)

    p = sub.add_parser("status", help="supervisor states, liveliness, robot and servo status")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    add_discover_option(p, 3.0)
    p.set_defaults(func=cmd_status)


def cmd_up(args: argparse.Namespace) -> int:
    cfg = launch.load_launch_config(args.set)
    launch.up(cfg, args.services or None, wait=not args.no_wait)
    print(f"drs: up ({', '.join(args.services or cfg.services)}); logs in {cfg.run_dir}/logs")
    return 0


def cmd_down(args: argparse.Namespace) -> int:
    cfg = launch.load_launch_config(args.set)
    launch.Supervisor(cfg).shutdown()
    print("drs: down")
    return 0


def _bus_snapshot(args: argparse.Namespace, cfg: launch.LaunchConfig) -> dict[str, object]:
    """Liveliness, robot_io's status and servo's latest status; each launched service gets up to
    ``--discover-s`` to show its token (one missing is reported, not an error)."""
    out: dict[str, object] = {}
    with cli_bus(args) as (bus, keys, _):
        status_box = bus.subscribe(keys.servo_status, capacity=1)
        watch = bus.watch_liveliness(keys.alive("*"))
        wait_tokens(bus, [keys.alive(s) for s in cfg.services], args.discover_s)
        out["alive"] = sorted(k.rsplit("/", 1)[-1] for k in watch.alive_keys() | bus.alive_tokens(keys.alive("*")))
        try:
            out["robot"] = bus.query(keys.robot_cmd("status"), Request("status"), timeout_s=2.0).data
        except DrsError as exc:
            out["robot"] = f"unavailable: {exc}"
        deadline = time.monotonic() + 1.5
        got = None
        while got is None and time.monotonic() < deadline:
            got = status_box.recv(timeout_s=0.1)
        if got is not None:
            st = codec.DecodeCounter().decode(got.key, got.payload, ServoStatus)
            out["servo"] = codec.to_jsonable(st) if st else "malformed"
    return out


def cmd_status(args: argparse.Namespace) -> int:
    cfg = launch.load_launch_config(args.set)
    snap = launch.describe(cfg)
    snap.update(_bus_snapshot(args, cfg))
    if args.json:
        print(json.dumps(snap, indent=2, default=str))
    else:
        print(f"run dir: {snap['run_dir']}  supervisor: {'running' if snap['supervisor'] else 'stopped'}")
        programs: dict[str, str] = snap["programs"]  # type: ignore[assignment]
        for name, state in programs.items():
            print(f"  {name:12s} {state}")
        print(f"alive on the bus: {', '.join(snap['alive']) or 'none'}")  # type: ignore[arg-type]
        print(f"robot: {snap['robot']}")
        if "servo" in snap:
            print(f"servo: {snap['servo']}")
    return 0
