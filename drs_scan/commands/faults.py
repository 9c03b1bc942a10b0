"""Fault injection from the command line, two hosts, and the soak benchmark.

- ``drs sim fault flood --key K [--count N] [--size B | --target]``: publish a burst on one key
  (``--target``: valid ``Target`` messages, as the 10 000-message flood of the fault tests);
- ``drs sim fault junk SERVICE [--count N] [--seed S]``: malformed and hostile payloads on every key
  the service subscribes to (``drs_scan.faults.SUBSCRIPTIONS``), queryables included;
- ``drs sim fault signal SERVICE KILL|STOP|CONT [--set run_dir=...]``: signal a supervised service;
- ``drs sim fault net up|down|cut|restore|starve [--rate R]|unstarve``: the two-namespace link
  (``scripts/netns.sh``, needs root);
- ``drs sim twohost up|down|scan|status``: the system on two hosts (network namespaces) with explicit
  Zenoh endpoints (:mod:`drs_scan.twohost`);
- ``drs bench soak --duration-s S``: repeated scans with a fault every few minutes
  (``benchmarks/soak.py``).

``drs fault`` and ``drs twohost`` are kept as aliases of ``drs sim fault`` and ``drs sim twohost``.
Every command takes the global ``--connect`` (default: ``DRS_ZENOH_CONNECT`` or the local launch).
"""

from __future__ import annotations

import argparse
import importlib.util
import itertools
import json
import signal
import sys
import time
from pathlib import Path
from typing import Any

from ._bench_registry import add_bench, emit_json
from ._groups import add_sim

ROOT = Path(__file__).resolve().parents[2]
SUBSCRIBING = ("robot_io", "servo", "spectro", "perception", "oracle", "recorder")
"""Services whose subscriptions ``drs fault junk`` can hit (``drs_scan.faults.SUBSCRIPTIONS``)."""
SIGNALS = {"KILL": signal.SIGKILL, "STOP": signal.SIGSTOP, "CONT": signal.SIGCONT, "TERM": signal.SIGTERM}


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``sim fault``, ``sim twohost`` (and ``fault``, ``twohost`` as aliases) and ``bench soak``."""
    add_sim(sub, "fault", "inject faults into a running system (tests, soak, by hand)", _fault_options)
    add_sim(sub, "twohost", "the system on two hosts (network namespaces, explicit endpoints)", _twohost_options)

    p = add_bench(sub, "soak", "repeated scans with a fault every few minutes (not for CI)", cmd_soak)
    p.add_argument("--duration-s", type=float, default=3600.0, help="wall time to soak")
    p.add_argument("--fault-every-s", type=float, default=180.0, help="wall time between faults")
    p.add_argument("--run-dir", default="runs/soak")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="SoakConfig overrides")


def _fault_options(fault: argparse.ArgumentParser) -> None:
    fsub = fault.add_subparsers(dest="fault", required=True, metavar="FAULT")

    p = fsub.add_parser("flood", help="publish a burst of messages on one key")
    p.add_argument("--key", required=True, help="key expression (e.g. drs/servo/target)")
    p.add_argument("--count", type=int, default=10_000)
    p.add_argument("--size", type=int, default=1024, help="bytes of each raw payload")
    p.add_argument("--target", action="store_true", help="valid Target messages instead of raw bytes")
    p.add_argument("--qos", choices=["data", "image", "control"], default="data")
    p.add_argument("--discover-s", type=float, default=2.0, help="wait for a peer before flooding")
    p.add_argument("--estop-after", type=int, default=None, metavar="N",
                   help="after N messages publish an e-stop on the same session (the same link), print a "
                        "JSON line with the robot time it was sent at, then go on flooding")
    p.set_defaults(func=cmd_flood)

    p = fsub.add_parser("junk", help="malformed payloads on every key a service subscribes to")
    p.add_argument("service", choices=sorted(SUBSCRIBING))
    p.add_argument("--count", type=int, default=100, help="payloads per key")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--skip-queries", action="store_true", help="do not send malformed requests")
    p.set_defaults(func=cmd_junk)

    p = fsub.add_parser("signal", help="send a signal to a service run by the supervisor")
    p.add_argument("service")
    p.add_argument("sig", choices=sorted(SIGNALS))
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="launch overrides (run_dir=...)")
    p.set_defaults(func=cmd_signal)

    p = fsub.add_parser("net", help="the two-namespace link (scripts/netns.sh; root)")
    p.add_argument("action", choices=["up", "down", "cut", "restore", "starve", "unstarve"])
    p.add_argument("--rate", default="100kbit", help="tc tbf rate for starve")
    p.add_argument("--suffix", default="", help="namespace name suffix (drs-robot<suffix>, drs-gpu<suffix>)")
    p.set_defaults(func=cmd_net)


def _twohost_options(twohost: argparse.ArgumentParser) -> None:
    tsub = twohost.add_subparsers(dest="twohost", required=True, metavar="ACTION")
    for name, help_text in (("up", "create the namespaces and start the services in them"),
                            ("down", "stop the services and delete the namespaces"),
                            ("status", "supervisor states and liveliness across the link"),
                            ("scan", "start everything, run one scan across the link, print the outcome")):
        p = tsub.add_parser(name, help=help_text)
        p.add_argument("--run-dir", default="runs/twohost")
        p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="TwoHostConfig overrides (e.g. real_time_factor=0.5)")
        p.add_argument("--keep-up", action="store_true", help="scan: leave the system running")
        p.set_defaults(func=cmd_twohost)


def _wait_for_peer(bus: Any, keys: Any, timeout_s: float, service: str = "*") -> bool:
    """True once a liveliness token of ``service`` (any service by default) is on the bus."""
    from common.bus import wait_tokens

    return not wait_tokens(bus, [keys.alive(service)], timeout_s)


def cmd_flood(args: argparse.Namespace) -> int:
    """``drs fault flood``: prints ``{"key", "sent", "wall_s"}`` (and, with ``--estop-after``,
    first ``{"estop_sent_robot_ns": ...}``)."""
    from common.bus import QoS
    from common.schemas import EStop, Target

    from .. import faults
    from ..client import cli_bus

    qos = {"data": QoS.DATA, "image": QoS.IMAGE, "control": QoS.CONTROL}[args.qos]
    with cli_bus(args) as (bus, keys, _):
        seen = _wait_for_peer(bus, keys, args.discover_s)
        trace = faults.StateTrace(bus.subscribe(keys.robot_state, capacity=64)) if args.estop_after else None
        if args.target:
            msgs: Any = (Target([300.0 + i % 7, 240.0], [360.0, 240.0], 5.0, f"flood-{i}") for i in range(args.count))
        else:
            msgs = itertools.repeat(b"\xa5" * args.size, args.count)
        t0 = time.monotonic()
        sent = 0
        if trace is not None:
            sent = faults.flood(bus, args.key, itertools.islice(msgs, args.estop_after), qos)
            t_ns = trace.now_ns
            bus.publish(keys.estop, EStop(engage=True, reason="flood test", source="drs-fault"), QoS.CONTROL)
            print(json.dumps({"estop_sent_robot_ns": t_ns, "after": sent}), flush=True)
        sent += faults.flood(bus, args.key, msgs, qos)
        wall = time.monotonic() - t0
    print(json.dumps({"key": args.key, "sent": sent, "wall_s": round(wall, 3), "peer_seen": seen}))
    return 0


def cmd_junk(args: argparse.Namespace) -> int:
    """``drs fault junk``: prints the number of payloads sent per key and the queries answered."""
    from .. import faults
    from ..client import cli_bus

    with cli_bus(args) as (bus, keys, _):
        _wait_for_peer(bus, keys, 2.0, args.service)
        report = faults.send_junk(bus, keys, args.service, args.count, args.seed, queries=not args.skip_queries)
    print(json.dumps(report, sort_keys=True))
    return 0 if not report.get("unanswered") else 1


def cmd_signal(args: argparse.Namespace) -> int:
    """``drs fault signal``: prints the pid signalled."""
    from .. import faults, launch

    sup = launch.Supervisor(launch.load_launch_config(args.set))
    pid = faults.signal_service(sup, args.service, SIGNALS[args.sig])
    print(json.dumps({"service": args.service, "signal": args.sig, "pid": pid}))
    return 0


def cmd_net(args: argparse.Namespace) -> int:
    """``drs fault net``."""
    from .. import faults

    net = faults.NetNs(suffix=args.suffix)
    reason = net.unavailable_reason()
    if reason:
        print(f"drs: {reason}", file=sys.stderr)
        return 2
    action = getattr(net, args.action)
    action(args.rate) if args.action == "starve" else action()
    print(json.dumps({"net": args.action}))
    return 0


def cmd_twohost(args: argparse.Namespace) -> int:
    """``drs twohost up|down|status|scan``."""
    from common.config import to_dict

    from .. import twohost

    cfg = twohost.load_twohost_config(args.set)
    cfg.run_dir = args.run_dir
    system = twohost.TwoHostSystem(cfg)
    if args.twohost == "down":
        system.down()
        print("drs: two-host system down")
        return 0
    if args.twohost == "status":
        print(json.dumps(system.describe(), indent=2, sort_keys=True))
        return 0
    system.up()
    if args.twohost == "up":
        print(json.dumps({"up": True, "config": to_dict(cfg)}, sort_keys=True))
        return 0
    try:
        outcome = system.scan()
    finally:
        if not args.keep_up:
            system.down()
    print(json.dumps(outcome, sort_keys=True))
    return 0 if outcome.get("stage") == "done" else 1


def load_soak_module() -> Any:
    """``benchmarks/soak.py`` as a module (benchmarks/ is not an installed package)."""
    path = ROOT / "benchmarks" / "soak.py"
    spec = importlib.util.spec_from_file_location("drs_benchmarks_soak", path)
    if spec is None or spec.loader is None:
        raise FileNotFoundError(path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def cmd_soak(args: argparse.Namespace) -> int:
    """``drs bench soak``: JSON with per-hop latency p99, memory growth, unhandled exceptions."""
    soak = load_soak_module()
    cfg = soak.load_soak_config(args.set)
    cfg.duration_s, cfg.fault_every_s, cfg.run_dir, cfg.seed = args.duration_s, args.fault_every_s, args.run_dir, \
        args.seed
    result = soak.run_soak(cfg)
    emit_json(result, args.json)
    return 0 if result.get("unhandled_exceptions_total", 1) == 0 else 1
