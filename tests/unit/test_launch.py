"""The launch configuration: CPU pinning, ports, niceness and the supervisord programs that use them."""

from __future__ import annotations

import configparser
import subprocess
import threading
import time

from drs_scan.launch import (
    DEPLOY,
    SERVICES,
    LaunchConfig,
    Supervisor,
    cpu_sets,
    load_launch_config,
    supervisor_env,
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
