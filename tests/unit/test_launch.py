"""The launch configuration: CPU pinning, ports, niceness and the supervisord programs that use them."""

from __future__ import annotations

import configparser
import subprocess
import threading
import time

import pytest

from common.bus import FakeBus, FakeHub
from common.keys import Keys
from drs_scan.launch import (
    DEPLOY,
    SERVICES,
    LaunchConfig,
    LaunchError,
    Supervisor,
    cpu_sets,
    load_launch_config,
    supervisor_env,
    wait_running,
)


def test_two_cores_are_shared_and_enough_cores_give_disjoint_pairs() -> None:
    assert set(cpu_sets(2, 2).values()) == {"0-1"}
    many = cpu_sets(2 * len(SERVICES), 2)
    assert len(set(many.values())) == len(SERVICES)
    assert many["robot_io"] == "0-1" and many["perception"] == "2-3"


def test_the_environment_carries_every_program_setting() -> None:
    cfg = LaunchConfig(nice={"robot_io": 5, "perception": -5}, extra_args={"servo": "--set twist_hz=40"})
    env = supervisor_env(cfg)
    assert env["DRS_NICE_ROBOT_IO"] == "5" and env["DRS_NICE_PERCEPTION"] == "-5"
    assert env["DRS_NICE_SERVO"] == "0"  # not named: 0
    assert env["DRS_SERVO_ARGS"] == "--set twist_hz=40" and env["DRS_ROBOT_IO_ARGS"] == ""
    assert env["DRS_PORT_SPECTRO"] == str(cfg.ports["spectro"])
    assert env["DRS_ZENOH_CONNECT"].count("tcp/127.0.0.1:") == len(SERVICES)


def test_every_supervised_program_is_niced_pinned_and_on_its_port() -> None:
    conf = configparser.RawConfigParser()
    conf.read(DEPLOY / "supervisord.conf")
    for svc in SERVICES:
        cmd = conf.get(f"program:{svc}", "command")
        up = svc.upper()
        assert cmd.startswith(f"nice -n %(ENV_DRS_NICE_{up})s taskset -c %(ENV_DRS_CPUS_{up})s "), cmd
        assert f"%(ENV_DRS_PORT_{up})s" in cmd and f"%(ENV_DRS_{up}_ARGS)s" in cmd


def test_the_shipped_launch_config_yields_the_cores_to_the_critical_path_and_takes_overrides() -> None:
    cfg = load_launch_config()
    assert cfg.nice.get("perception", 0) <= 0 and cfg.nice.get("servo", 0) <= 0
    assert cfg.nice.get("robot_io", 0) > 0 and cfg.nice.get("recorder", 0) > 0
    assert load_launch_config(["nice={}"]).nice == {}
    assert load_launch_config(["nice.robot_io=0"]).nice["robot_io"] == 0


class _StoppingSupervisor(Supervisor):
    """supervisord as it shuts down: no longer answering on its socket, still alive (a child
    process standing in for it, reaped by a thread so that its pid goes away when it ends)."""

    def __init__(self, cfg: LaunchConfig, daemon: subprocess.Popen[bytes]) -> None:
        super().__init__(cfg)
        self.answering = True
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "supervisord.pid").write_text(f"{daemon.pid}\n")

    def running(self) -> bool:
        return self.answering

    def ctl(self, *args: str, check: bool = False) -> subprocess.CompletedProcess[str]:
        assert args == ("shutdown",)
        self.answering = False  # stops answering at once, exits later
        return subprocess.CompletedProcess(args, 0, "", "")


def test_shutdown_waits_until_supervisord_has_exited_not_just_stopped_answering(tmp_path) -> None:
    daemon = subprocess.Popen(["sleep", "1"])
    reaper = threading.Thread(target=daemon.wait, daemon=True)
    reaper.start()
    sup = _StoppingSupervisor(LaunchConfig(run_dir=str(tmp_path / "run")), daemon)
    assert sup.daemon_pid() == daemon.pid
    t0 = time.monotonic()
    sup.shutdown(timeout_s=20)
    assert time.monotonic() - t0 >= 0.9  # waited for the process (sleep 1), not just the socket
    reaper.join(timeout=1.0)
    assert not reaper.is_alive() and daemon.returncode == 0


def test_no_pidfile_means_no_daemon_pid(tmp_path) -> None:
    assert Supervisor(LaunchConfig(run_dir=str(tmp_path))).daemon_pid() is None


class ScriptedSupervisor:
    """supervisorctl's answers from a script: each program's states in turn (the last one
    stays) with the pid it runs under; ``start`` is recorded."""

    def __init__(self, states: dict[str, list[str]], pids: dict[str, int]) -> None:
        self.states, self.pids, self.started = states, pids, []

    def status(self) -> dict[str, str]:
        now = {name: seq[0] for name, seq in self.states.items()}
        for seq in self.states.values():
            if len(seq) > 1:
                seq.pop(0)
        return {name: f"{state}   pid {self.pids[name]}, uptime 0:00:01" for name, state in now.items()}

    def ctl(self, *args: str) -> None:
        if args[0] == "start":
            self.started.extend(args[1:])
            for name in args[1:]:
                self.states[name] = ["STARTING", "RUNNING"]


def _alive_bus(services: list[str]) -> FakeBus:
    hub = FakeHub()
    for s in services:
        FakeBus(hub).declare_token(Keys().alive(s))
    return FakeBus(hub)


def test_the_system_is_whole_again_once_every_program_runs_and_every_token_is_back() -> None:
    sup = ScriptedSupervisor({"robot_io": ["BACKOFF", "STARTING", "RUNNING"], "servo": ["RUNNING"],
                              "spectro": ["FATAL"]}, {"robot_io": 42, "servo": 7, "spectro": 9})
    pids = wait_running(sup, _alive_bus(list(sup.states)), Keys(), list(sup.states), timeout_s=5.0)  # type: ignore[arg-type]
    assert pids == {"robot_io": 42, "servo": 7, "spectro": 9}
    assert sup.started == ["spectro"]  # supervisord had given up on it: started once, the others left to it


def test_a_program_that_never_comes_back_is_named_in_the_error() -> None:
    sup = ScriptedSupervisor({"robot_io": ["BACKOFF"], "servo": ["RUNNING"]}, {"robot_io": 0, "servo": 7})
    with pytest.raises(LaunchError, match="not whole after 0 s: supervisor states .*'robot_io': 'BACKOFF'"):
        wait_running(sup, _alive_bus(["servo"]), Keys(), ["robot_io", "servo"], timeout_s=0.3)  # type: ignore[arg-type]
    assert sup.started == []  # BACKOFF is supervisord's own retrying


def test_a_running_program_without_its_token_is_not_whole() -> None:
    sup = ScriptedSupervisor({"robot_io": ["RUNNING"]}, {"robot_io": 42})
    with pytest.raises(LaunchError, match=r"no liveliness token from \['robot_io'\]"):
        wait_running(sup, _alive_bus([]), Keys(), ["robot_io"], timeout_s=0.3)  # type: ignore[arg-type]
