"""Launching the system under supervisord: ``drs up``, ``drs down``, ``drs status``.

The supervisor configuration is the static file ``deploy/supervisord.conf``; this module fills
in its ``ENV_DRS_*`` variables (interpreter, run directory, ports, CPU sets, per-service extra
arguments), starts supervisord, starts the chosen programs and waits until each service's
liveliness token is on the bus.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.bus import Bus, BusConfig, ZenohBus, wait_tokens
from common.config import load_config
from common.errors import DrsError
from common.keys import Keys

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
SERVICES = ("robot_io", "perception", "servo", "spectro", "recorder", "oracle", "console")
"""Programs of deploy/supervisord.conf (``oracle`` is an evaluation tool, started only on request;
``console`` is the surgeon's web page, deploy/console.yaml)."""


class LaunchError(DrsError):
    """The supervisor or a service could not be started, stopped or reached."""


@dataclass
class LaunchConfig:
    """How the system is launched on one host (``deploy/launch.yaml``)."""

    run_dir: str = "runs/current"
    services: list[str] = field(default_factory=lambda: list(SERVICES))
    ports: dict[str, int] = field(default_factory=lambda: {s: 7447 + i for i, s in enumerate(SERVICES)})
    cores_per_service: int = 2
    ready_timeout_s: float = 60.0
    extra_args: dict[str, str] = field(default_factory=dict)
    nice: dict[str, int] = field(default_factory=dict)
    """Niceness per program (``nice -n``; missing = 0). The loop's critical path (perception →
    servo) shares the cores with the twin's rendering, the recorder and spectro: giving those
    a higher niceness shortens the frame → twist latency (docs/index.md). A negative value
    needs the privilege; without it ``nice`` warns and runs the program at 0."""

    def endpoints(self) -> list[str]:
        """Every service's listen endpoint (the full loopback mesh)."""
        return [f"tcp/127.0.0.1:{self.ports[s]}" for s in SERVICES]


def load_launch_config(overrides: list[str] | None = None) -> LaunchConfig:
    """``deploy/launch.yaml`` plus ``key=value`` overrides."""
    return load_config(LaunchConfig, DEPLOY / "launch.yaml", overrides)


def cpu_sets(n_cpus: int, cores_per_service: int) -> dict[str, str]:
    """taskset CPU lists: disjoint pairs when the machine has enough cores, else all share
    the first ``cores_per_service`` cores (each service still sees exactly 2 cores)."""
    out = {}
    for i, svc in enumerate(SERVICES):
        first = i * cores_per_service if n_cpus >= cores_per_service * len(SERVICES) else 0
        last = min(first + cores_per_service, n_cpus) - 1
        out[svc] = f"{first}-{last}" if last > first else str(first)
    return out


def supervisor_env(cfg: LaunchConfig) -> dict[str, str]:
    """Environment for supervisord and supervisorctl (fills deploy/supervisord.conf)."""
    run_dir = Path(cfg.run_dir).resolve()
    env = dict(os.environ)
    env["DRS_RUN_DIR"] = str(run_dir)
    env["DRS_PYTHON"] = sys.executable
    env["DRS_ZENOH_CONNECT"] = ",".join(cfg.endpoints())
    for svc, cpus in cpu_sets(os.cpu_count() or 2, cfg.cores_per_service).items():
        env[f"DRS_CPUS_{svc.upper()}"] = cpus
        env[f"DRS_PORT_{svc.upper()}"] = str(cfg.ports[svc])
        env[f"DRS_{svc.upper()}_ARGS"] = cfg.extra_args.get(svc, "")
        env[f"DRS_NICE_{svc.upper()}"] = str(int(cfg.nice.get(svc, 0)))
    return env


class Supervisor:
    """Thin wrapper over supervisord/supervisorctl for one run directory."""

    def __init__(self, cfg: LaunchConfig) -> None:
        self.cfg = cfg
        self.env = supervisor_env(cfg)
        self.conf = DEPLOY / "supervisord.conf"
        self.run_dir = Path(self.env["DRS_RUN_DIR"])

    def _bin(self, name: str) -> str:
        return str(Path(sys.executable).parent / name)

    def ctl(self, *args: str, check: bool = False) -> subprocess.CompletedProcess[str]:
        """Run ``supervisorctl -c deploy/supervisord.conf ARGS``."""
        return subprocess.run([self._bin("supervisorctl"), "-c", str(self.conf), *args], env=self.env,
                              capture_output=True, text=True, check=check, timeout=60)

    def pid(self, program: str) -> int | None:
        """The pid of a supervised program (None if it is not running)."""
        out = self.ctl("pid", program).stdout.strip()
        return int(out) if out.isdigit() and int(out) > 0 else None

    def running(self) -> bool:
        """True if supervisord answers on this run directory's socket."""
        return (self.run_dir / "supervisor.sock").exists() and self.ctl("pid").returncode == 0

    def start_daemon(self) -> None:
        """Start supervisord (daemonised) unless it already runs."""
        if self.running():
            return
        (self.run_dir / "logs").mkdir(parents=True, exist_ok=True)
        proc = subprocess.run([self._bin("supervisord"), "-c", str(self.conf)], env=self.env,
                              capture_output=True, text=True, timeout=60)
        if proc.returncode != 0:
            raise LaunchError(f"supervisord failed: {proc.stderr.strip() or proc.stdout.strip()}")
        deadline = time.monotonic() + 15
        while not self.running():
            if time.monotonic() > deadline:
                raise LaunchError("supervisord did not come up (see its log in the run directory)")
            time.sleep(0.1)

    def start(self, services: list[str]) -> None:
        """Start programs (idempotent)."""
        out = self.ctl("start", *services)
        bad = [ln for ln in out.stdout.splitlines() if "ERROR" in ln and "already started" not in ln]
        if bad:
            raise LaunchError("; ".join(bad))

    def status(self) -> dict[str, str]:
        """Program name → supervisor state line."""
        out = self.ctl("status")
        rows = {}
        for line in out.stdout.splitlines():
            parts = line.split(None, 1)
            if len(parts) == 2:
                rows[parts[0]] = parts[1].strip()
        return rows

    def daemon_pid(self) -> int | None:
        """supervisord's pid from its pidfile in the run directory (None if there is none)."""
        try:
            text = (self.run_dir / "supervisord.pid").read_text().strip()
        except OSError:
            return None
        return int(text) if text.isdigit() else None

    def shutdown(self, timeout_s: float = 30.0) -> None:
        """Stop every program and supervisord, and wait until supervisord has exited: it stops
        answering on its socket while it still stops its programs and holds the socket, and a
        supervisord started in that window refuses to start ("already listening")."""
        if not self.running():
            return
        pid = self.daemon_pid()
        self.ctl("shutdown")
        deadline = time.monotonic() + timeout_s
        # the pid tells when it has exited; without a pidfile, ask its socket (a subprocess each time)
        while (_alive(pid) if pid is not None else self.running()) and time.monotonic() < deadline:
            time.sleep(0.2)
        if _alive(pid):
            log.warning("supervisord (pid %s) still running %.0f s after shutdown", pid, timeout_s)


def _alive(pid: int | None) -> bool:
    """True if a process with this pid exists (False for None)."""
    if pid is None:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def renice(pid: int | None, increment: int, all_threads: bool) -> None:
    """Change the niceness of a process we launched: its main thread, or all its threads."""
    if pid is None or increment == 0:
        return
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")] if all_threads else [pid]
    except OSError as exc:
        log.warning("could not list the threads of pid %d: %s", pid, exc)
        return
    for tid in tids:
        try:
            os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + increment)
        except OSError as exc:  # no privilege to raise priority, or the thread ended
            log.warning("could not renice thread %d of pid %d by %+d: %s", tid, pid, increment, exc)
            return


def free_ports() -> dict[str, int]:
    """A loopback TCP port per service, each free right now (a launch that must not collide
    with another system, or with the last one's ports still being released)."""
    import socket

    ports: dict[str, int] = {}
    socks = []
    try:
        for svc in SERVICES:  # hold each socket until all are chosen: no port twice
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            socks.append(s)
            ports[svc] = int(s.getsockname()[1])
    finally:
        for s in socks:
            s.close()
    return ports


def client_bus_config(cfg: LaunchConfig, connect: list[str] | None = None) -> BusConfig:
    """Bus configuration of a CLI client joining the launched system."""
    return BusConfig(connect=connect or cfg.endpoints())


def wait_alive(bus: Bus, keys: Keys, services: list[str], timeout_s: float) -> None:
    """Wait until every service's liveliness token is seen (wall time: this is start-up;
    :func:`common.bus.wait_tokens`)."""
    t0 = time.monotonic()
    missing = wait_tokens(bus, [keys.alive(s) for s in services], timeout_s)
    if missing:
        names = [k.rsplit("/", 1)[-1] for k in missing]
        raise LaunchError(f"services not alive after {time.monotonic() - t0:.0f} s: {names} "
                          f"(no liveliness token {', '.join(missing)}; see logs in the run directory)")


def program_states(sup: Supervisor) -> dict[str, tuple[str, int | None]]:
    """Program name → (supervisor state, pid or None) from one ``supervisorctl status``, e.g.
    ``{"robot_io": ("RUNNING", 1234), "servo": ("BACKOFF", None)}``."""
    out = {}
    for name, line in sup.status().items():
        parts = line.split()
        pid = None
        if "pid" in parts[:-1]:
            raw = parts[parts.index("pid") + 1].rstrip(",")
            pid = int(raw) if raw.isdigit() else None
        out[name] = (parts[0] if parts else "UNKNOWN", pid)
    return out


def wait_running(sup: Supervisor, bus: Bus, keys: Keys, services: list[str], timeout_s: float) -> dict[str, int]:
    """Wait until the system is whole: supervisord runs every service (a program it has given up
    on, FATAL, or that is stopped is started once) and each one's liveliness token is on the bus.
    Returns each service's pid. For a client that lost a service mid-run (a crash supervisord
    restarts) and goes on once every service is back (wall time: this waits for processes)."""
    deadline = time.monotonic() + timeout_s
    watches = {s: bus.watch_liveliness(keys.alive(s)) for s in services}
    started: set[str] = set()
    while True:
        programs = program_states(sup)
        states = {s: programs.get(s, ("UNKNOWN", None))[0] for s in services}
        for s, state in states.items():
            if state in ("FATAL", "EXITED", "STOPPED") and s not in started:
                log.warning("%s is %s: starting it", s, state)
                sup.ctl("start", s)
                started.add(s)
        missing = [s for s, w in watches.items() if not w.alive()]
        pids = {s: programs.get(s, ("UNKNOWN", None))[1] or 0 for s in services}
        if not missing and all(state == "RUNNING" for state in states.values()) and all(pids.values()):
            return pids
        if time.monotonic() > deadline:
            raise LaunchError(f"system not whole after {timeout_s:.0f} s: supervisor states {states}, "
                              f"no liveliness token from {missing} (see the logs in the run directory)")
        time.sleep(0.2)


def up(cfg: LaunchConfig, services: list[str] | None = None, *, wait: bool = True) -> Supervisor:
    """Start supervisord and the given services; wait for their liveliness tokens."""
    chosen = services or cfg.services
    unknown = sorted(set(chosen) - set(SERVICES))
    if unknown:
        raise LaunchError(f"unknown service(s) {unknown}; known: {list(SERVICES)}")
    sup = Supervisor(cfg)
    sup.start_daemon()
    try:
        sup.start(chosen)
        log.info("started %s (logs in %s)", ", ".join(chosen), sup.run_dir / "logs")
        if wait:
            with ZenohBus(client_bus_config(cfg)) as bus:
                wait_alive(bus, Keys(), chosen, cfg.ready_timeout_s)
    except BaseException:
        sup.shutdown()  # a failed start leaves no supervisord and services behind
        raise
    return sup


def describe(cfg: LaunchConfig) -> dict[str, object]:
    """A snapshot for ``drs status``: supervisor states and liveliness on the bus."""
    sup = Supervisor(cfg)
    snapshot: dict[str, object] = {"run_dir": str(sup.run_dir), "supervisor": sup.running()}
    snapshot["programs"] = sup.status() if snapshot["supervisor"] else {}
    return snapshot


def config_summary(cfg: LaunchConfig) -> dict[str, object]:
    """The launch configuration as a mapping."""
    return dataclasses.asdict(cfg)
