"""The system on two hosts on one machine: network namespaces joined by a veth pair
(``scripts/netns.sh``), Zenoh over explicit TCP endpoints.

- host ``drs-robot`` (10.77.0.1): robot_io, servo, spectro and the session recorder;
- host ``drs-gpu`` (10.77.0.2): perception (the oracle until perception's networks are trained).

One supervisord (in the root namespace; it is reached through its unix socket) runs every
program through ``ip netns exec <host>``. Each service listens on ``tcp/<its host>:<its port>``
and connects to every other service's endpoint (a full mesh over explicit endpoints, multicast
scouting off); the per-host Zenoh base configuration is ``deploy/zenoh/two-host-{robot,gpu}.json5``.
Across the link the scene camera goes as JPEG.

Clients have to be inside a namespace to reach the services: :meth:`TwoHostSystem.in_robot_ns`
runs ``python -m drs_scan.twohost client ACTION`` in ``drs-robot``; the action (a scan, a link
cut, a starved link) runs there with :class:`drs_scan.faults.FaultSystem` attached to the
system and prints one JSON line of measurements (robot time), which the caller parses.

``drs twohost up|down|status|scan`` is the command line; the fault tests are
``tests/faults/test_twohost.py``. Needs root and ``ip netns``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.bus import BusConfig
from common.config import from_dict, load_config, to_dict
from common.errors import DrsError

from .faults import FaultSystem, FaultSystemConfig, NetNs, Series, fresh_stamps, loss_metrics, quiet_metrics

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
ZENOH_ROBOT = DEPLOY / "zenoh" / "two-host-robot.json5"
ZENOH_GPU = DEPLOY / "zenoh" / "two-host-gpu.json5"
PORTS = {"robot_io": 7447, "perception": 7448, "servo": 7449, "spectro": 7450, "recorder": 7451}
MODULES = {"robot_io": "services.robot_io", "servo": "services.servo", "spectro": "services.spectro",
           "recorder": "drs_scan.recorder", "oracle": "drs_scan.oracle", "perception": "services.perception"}


class TwoHostError(DrsError):
    """The two-host system could not be set up, reached or measured."""


@dataclass
class TwoHostConfig:
    """What runs where (``drs twohost --set key=value``)."""

    run_dir: str = "runs/twohost"
    netns_suffix: str = ""
    """Appended to the namespace names (``drs-robot<suffix>``, ``drs-gpu<suffix>``; at most 5
    characters): a test session uses its own pair."""
    perception: str = "oracle"
    """The program on the GPU host: ``oracle`` (truth-fed stand-in) or ``perception`` (the real
    networks; needs trained weights and robot_io's cameras on)."""
    robot_services: list[str] = field(default_factory=lambda: ["robot_io", "servo", "spectro", "recorder"])
    real_time_factor: float = 1.0
    truth_hz: float = 100.0
    robot_set: list[str] = field(default_factory=list)
    servo_set: list[str] = field(default_factory=list)
    spectro_set: list[str] = field(default_factory=lambda: ["calibration.averages=3"])
    perception_set: list[str] = field(default_factory=list)
    ready_timeout_s: float = 120.0
    client_timeout_s: float = 300.0
    line_length_mm: float = 12.0
    start_height_mm: float = 2.0
    sample: str = "liver_phantom"


def load_twohost_config(overrides: Sequence[str] | None = None) -> TwoHostConfig:
    """A :class:`TwoHostConfig` from ``key=value`` overrides."""
    return load_config(TwoHostConfig, None, list(overrides or []))


class TwoHostSystem:
    """Namespaces, supervisord and the services of a two-host run (see the module docstring)."""

    def __init__(self, cfg: TwoHostConfig, net: NetNs | None = None) -> None:
        self.cfg = cfg
        self.net = net or NetNs(suffix=cfg.netns_suffix)
        self.run_dir = Path(cfg.run_dir).resolve()
        self.conf_path = self.run_dir / "supervisord.conf"
        self.sup: Any = None

    # ------------------------------------------------------------------ layout

    @property
    def programs(self) -> list[str]:
        """Every program, robot host first."""
        return [*self.cfg.robot_services, self.cfg.perception]

    def host_of(self, program: str) -> tuple[str, str]:
        """(namespace, address) of the host a program runs on."""
        if program == self.cfg.perception:
            return self.net.gpu, self.net.gpu_ip
        return self.net.robot, self.net.robot_ip

    def endpoint(self, program: str) -> str:
        """The TCP endpoint a program listens on."""
        port = PORTS["perception" if program == self.cfg.perception else program]
        return f"tcp/{self.host_of(program)[1]}:{port}"

    def endpoints(self) -> list[str]:
        """Every program's endpoint: a client joins the full mesh (peers do not forward)."""
        return [self.endpoint(p) for p in self.programs]

    def _args(self, program: str) -> list[str]:
        c = self.cfg
        sets: list[str] = []
        if program == "robot_io":
            sets = ["backend=sim", f"real_time_factor={c.real_time_factor}", f"truth_hz={c.truth_hz}",
                    "scene.encoding=jpeg", *c.robot_set]
            if c.perception == "oracle":
                sets += ["scene.enabled=false", "wrist.enabled=false"]
        elif program == "servo":
            sets = list(c.servo_set)
        elif program == "spectro":
            sets = [f"recording.dir={self.run_dir / 'spectro'}", f"calibration.dir={self.run_dir / 'calibration'}",
                    *c.spectro_set]
        elif program == "recorder":
            sets = [f"out_dir={self.run_dir / 'recordings'}"]
        elif program == c.perception:
            sets = list(c.perception_set)
        ns, _ = self.host_of(program)
        zenoh = ZENOH_GPU if ns == self.net.gpu else ZENOH_ROBOT
        others = [self.endpoint(p) for p in self.programs if p != program]
        argv = ["--zenoh-config", str(zenoh), "--listen", self.endpoint(program)]
        argv += [a for ep in others for a in ("--connect", ep)]
        argv += [a for s in sets for a in ("--set", s)]
        config = DEPLOY / f"{program}.yaml"
        if config.exists():
            argv = ["--config", str(config), *argv]
        return argv

    def command(self, program: str) -> str:
        """The supervisord command line of a program (inside its namespace)."""
        ns, _ = self.host_of(program)
        cpus = "0-1" if (os.cpu_count() or 1) >= 2 else "0"
        parts = [*self.net.exec_prefix(ns), "taskset", "-c", cpus, sys.executable, "-m", MODULES[program],
                 *self._args(program)]
        for p in parts:
            if "%" in p or " " in p:
                raise TwoHostError(f"argument {p!r} cannot go into a supervisord command line")
        return " ".join(parts)

    def supervisor_conf(self) -> str:
        """The supervisord configuration of this run (programs in their namespaces)."""
        run, logs = self.run_dir, self.run_dir / "logs"
        lines = [
            "; generated by drs_scan.twohost: every program runs inside its host's network namespace",
            "[unix_http_server]", f"file={run}/supervisor.sock", "",
            "[supervisord]", f"logfile={logs}/supervisord.log", f"pidfile={run}/supervisord.pid",
            f"childlogdir={logs}", "loglevel=info",
            'environment=MUJOCO_GL="egl",OMP_NUM_THREADS="2",MKL_NUM_THREADS="2",OPENBLAS_NUM_THREADS="2",'
            'PYTHONUNBUFFERED="1",DRS_ZENOH_CONNECT=""', "",
            "[rpcinterface:supervisor]",
            "supervisor.rpcinterface_factory = supervisor.rpcinterface:make_main_rpcinterface", "",
            "[supervisorctl]", f"serverurl=unix://{run}/supervisor.sock", "",
        ]
        for program in self.programs:
            lines += [f"[program:{program}]", f"command={self.command(program)}", f"directory={ROOT}",
                      "autostart=false", "autorestart=true", "startsecs=3", "startretries=5", "stopsignal=TERM",
                      "stopwaitsecs=10", "redirect_stderr=true", f"stdout_logfile={logs}/{program}.log", ""]
        return "\n".join(lines)

    # ------------------------------------------------------------------ life cycle

    def _supervisor(self) -> Any:
        from . import launch

        sup = launch.Supervisor(launch.LaunchConfig(run_dir=str(self.run_dir), services=self.programs))
        sup.conf = self.conf_path
        return sup

    def up(self) -> None:
        """Create the namespaces, start supervisord and every program, wait until the robot
        host sees every service (through the link for perception)."""
        reason = self.net.unavailable_reason()
        if reason:
            raise TwoHostError(reason)
        (self.run_dir / "logs").mkdir(parents=True, exist_ok=True)
        if self.conf_path.exists():
            self._supervisor().shutdown()
        self.net.up()
        self.conf_path.write_text(self.supervisor_conf() + "\n")
        (self.run_dir / "twohost.json").write_text(json.dumps(to_dict(self.cfg), indent=2) + "\n")
        self.sup = self._supervisor()
        try:
            self.sup.start_daemon()
            self.sup.start(self.programs)
            self.in_robot_ns("wait-alive")
        except (DrsError, subprocess.SubprocessError):
            self.down()
            raise
        log.info("two-host system up in %s", self.run_dir)

    def down(self) -> None:
        """Stop every program and supervisord, delete the namespaces."""
        if self.conf_path.exists():
            self._supervisor().shutdown()
        self.net.down()

    def describe(self) -> dict[str, Any]:
        """Supervisor states and, if it runs, what the robot host sees."""
        sup = self._supervisor()
        out: dict[str, Any] = {"run_dir": str(self.run_dir), "supervisor": sup.running()}
        out["programs"] = sup.status() if out["supervisor"] else {}
        if out["supervisor"]:
            out["seen_from_robot_host"] = self.in_robot_ns("wait-alive", timeout_s=30.0)
        return out

    def in_robot_ns(self, action: str, *args: str, timeout_s: float | None = None) -> dict[str, Any]:
        """Run ``python -m drs_scan.twohost client ACTION ARGS`` inside ``drs-robot``; its JSON."""
        cmd = [*self.net.exec_prefix(self.net.robot), sys.executable, "-m", "drs_scan.twohost", "client",
               "--run-dir", str(self.run_dir), action, *args]
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True,
                              timeout=timeout_s or self.cfg.client_timeout_s,
                              env={**os.environ, "DRS_ZENOH_CONNECT": "", "DRS_LOG_LEVEL": "WARNING"})
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
        if proc.returncode != 0 or not lines:
            raise TwoHostError(f"client {action} failed (exit {proc.returncode}): {proc.stderr.strip()[-2000:]}")
        return dict(json.loads(lines[-1]))

    def scan(self) -> dict[str, Any]:
        """One line across the link; the servo outcome and what it took."""
        return self.in_robot_ns("scan")


# ----------------------------------------------------------------------------- the client side


def _client_system(run_dir: Path) -> tuple[FaultSystem, TwoHostSystem]:
    """A :class:`FaultSystem` attached to the running two-host system (call inside drs-robot)."""
    cfg = from_dict(TwoHostConfig, json.loads((run_dir / "twohost.json").read_text()))
    system = TwoHostSystem(cfg)
    fcfg = FaultSystemConfig(run_dir=str(run_dir), services=system.programs, sample=cfg.sample,
                             line_length_mm=cfg.line_length_mm, start_height_mm=cfg.start_height_mm,
                             ready_timeout_s=cfg.ready_timeout_s)
    fs = FaultSystem(fcfg)
    fs.attach(system._supervisor(), BusConfig(connect=system.endpoints()))
    return fs, system


def client_wait_alive(fs: FaultSystem, system: TwoHostSystem) -> dict[str, Any]:
    """Wait for every service's token and for perception outputs across the link."""
    for program in system.programs:
        fs.wait_token(program, True, system.cfg.ready_timeout_s)
    feats = fs.bus.subscribe(fs.keys.features, capacity=4)
    got = feats.recv(timeout_s=system.cfg.ready_timeout_s)
    if got is None:
        raise TwoHostError("no perception outputs reach the robot host")
    return {"alive": system.programs, "features_across_link": True}


def client_scan(fs: FaultSystem, system: TwoHostSystem) -> dict[str, Any]:
    """Calibrate, reset, run one line; outcome, robot time it took, spectra of the scan."""
    fs.client.robot("reset", seed=1)
    fs.calibrate()
    line = fs.start_line()
    t0 = fs.trace.now_ns
    end = fs.wait_stage(line, ["done", "aborted"], 120.0)
    fs.spectra.pump()
    scan_spectra = [s for s in fs.spectra.items if s.line_id == line and s.stage == "scan"]
    return {"line_id": line, "stage": end.stage, "reason": end.reason, "robot_s": (end.stamp_ns - t0) / 1e9,
            "scan_spectra": len(scan_spectra)}


def client_link_fault(fs: FaultSystem, system: TwoHostSystem, fault: str, hold_s: float,
                      rate: str) -> dict[str, Any]:
    """Cut (both ways) or starve the link mid-scan for ``hold_s`` of robot time, then restore it.

    Measured (robot time): the hold/stop/abort/retract of servo after the last fresh feature
    (:func:`drs_scan.faults.loss_metrics`), the time from the restore until perception outputs
    reach the robot host again, motion in the 2 s after that (nothing may resume), and whether a
    new line then works across the link."""
    fs.client.robot("reset", seed=1)
    features = Series(fs.bus.subscribe(fs.keys.features, capacity=100_000), _features_type())
    line = fs.start_line()
    mid = fs.mid_scan(line)
    t_fault = fs.trace.now_ns
    wall_fault = time.monotonic()
    if fault == "cut":
        system.net.cut()
    else:
        system.net.starve(rate)
    try:
        fs.trace.wait_robot_time(t_fault + int(hold_s * 1e9), 120.0)
    finally:
        if fault == "cut":
            system.net.restore()
        else:
            system.net.unstarve()
    t_restore, wall_restore = fs.trace.now_ns, time.monotonic()
    features.pump()
    back = next((f for f in features.items if f.stamp_ns >= t_restore), None) or \
        features.wait(lambda f: f.stamp_ns >= t_restore, 120.0, "perception outputs after the restore")
    wall_back = time.monotonic()
    fs.status.pump()
    stages = sorted({s.stage for s in fs.status.items if s.line_id == line and s.stamp_ns >= t_fault})
    out: dict[str, Any] = {"fault": fault, "hold_s": hold_s, "rate": rate if fault == "starve" else None,
                           "fault_wall_s": round(wall_restore - wall_fault, 3), "stages_after_fault": stages}
    out.update(loss_metrics(fs, line, features, mid.stamp_ns - 1_000_000_000))
    out["outputs_back_after_restore_ms"] = (back.stamp_ns - t_restore) / 1e6
    out["outputs_back_wall_s"] = round(wall_back - wall_restore, 3)
    out["features_stamped_during_fault"] = sum(t_fault < f.stamp_ns < t_restore for f in features.items)
    out["fresh_features_during_fault"] = sum(
        t_fault + 200_000_000 < s < t_restore for s in fresh_stamps(fs, features, t_fault))
    end = fs.wait_stage(line, ["done", "aborted"], 60.0)
    out["line_end"] = {"stage": end.stage, "reason": end.reason}
    # servo ends its retract by falling silent: robot_io runs the last (upward) command until its
    # 100 ms watchdog, so the quiet window starts once that is over
    settled = max(end.stamp_ns + 300_000_000, back.stamp_ns)
    fs.trace.wait_robot_time(settled, 60.0)
    out["after_restore"] = quiet_metrics(fs, settled, 2.0)
    out["link_healthy_after_restore_ms"] = _wait_fresh_stream(fs, features, t_restore)
    fs.recover()
    again = fs.start_line()
    last = fs.wait_stage(again, ["done", "aborted"], 120.0)
    out["new_line_after_restore"] = last.stage
    out["new_line_reason"] = last.reason
    return out


def _wait_fresh_stream(fs: FaultSystem, features: Series, since_ns: int, run_s: float = 1.0) -> float:
    """Wait until perception's outputs arrive fresh (< 0.1 s old) for ``run_s`` of robot time
    in a row (a starved link's queues drain first); returns the robot ms from ``since_ns``."""
    deadline = time.monotonic() + 120.0
    streak_from: int | None = None
    seen = 0
    while time.monotonic() < deadline:
        features.pump(wait_s=0.1)
        for msg, wall in list(zip(features.items, features.arrivals, strict=True))[seen:]:
            now = fs.trace.robot_time_at(wall)
            fresh = now is not None and msg.stamp_ns >= since_ns and now - msg.stamp_ns < 100_000_000
            streak_from = (streak_from or msg.stamp_ns) if fresh else None
            if streak_from is not None and msg.stamp_ns - streak_from >= run_s * 1e9:
                return (msg.stamp_ns - since_ns) / 1e6
        seen = len(features.items)
    raise TwoHostError("perception outputs never arrived fresh again after the link was restored")


def _features_type() -> type:
    from common.schemas import Features

    return Features


def client_main(argv: Sequence[str]) -> int:
    """``python -m drs_scan.twohost client --run-dir DIR ACTION [...]`` (inside drs-robot)."""
    p = argparse.ArgumentParser(prog="drs_scan.twohost client")
    p.add_argument("--run-dir", required=True)
    p.add_argument("action", choices=["wait-alive", "scan", "cut", "starve"])
    p.add_argument("--hold-s", type=float, default=3.0)
    p.add_argument("--rate", default="50kbit")
    args = p.parse_args(argv)
    fs, system = _client_system(Path(args.run_dir))
    try:
        if args.action == "wait-alive":
            out = client_wait_alive(fs, system)
        elif args.action == "scan":
            out = client_scan(fs, system)
        else:
            out = client_link_fault(fs, system, args.action, args.hold_s, args.rate)
    finally:
        if fs.bus is not None:
            fs.bus.close()
    print(json.dumps(out, sort_keys=True, default=float), flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m drs_scan.twohost`` (the in-namespace client)."""
    from common.env import read_environment
    from common.logs import setup_logging

    args = list(sys.argv[1:] if argv is None else argv)
    setup_logging(read_environment().log_level, "twohost")
    if not args or args[0] != "client":
        print("usage: python -m drs_scan.twohost client --run-dir DIR ACTION (use `drs twohost` otherwise)",
              file=sys.stderr)
        return 2
    return client_main(args[1:])


if __name__ == "__main__":
    sys.exit(main())
