"""The README is executed: the ``sh`` block of README.md's "Using it" section, read from
README.md itself, is run line by line against the system that its own ``drs up`` starts, as a
user would type it (no ``--connect`` added, ``DRS_ZENOH_*`` unset), and each line's outcome is
checked: the system up and alive, both calibrations taken, the line scanned to done, the zenoh
CLI's line scanned to done and seen on servo's status through the ``drs`` decoder, the e-stop
engaged and released on robot_io, the system down, a report of both lines written. A line the
test has no check for fails it before anything starts.

The block uses the fixed ports of deploy/launch.yaml (7447-7452): the test fails at once, naming
them, if one is taken. It runs in a fresh directory holding only a link to the checkout's
``.venv`` (what the block's paths need), so an earlier ``runs/`` in the checkout changes nothing;
the services themselves run from the checkout (deploy/supervisord.conf). Every wait is on an
event (a process ending, a line of output, a status) with a generous timeout.
"""

from __future__ import annotations

import json
import os
import queue
import re
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from common.bus import ZenohBus
from common.keys import Keys
from common.schemas import Request
from drs_scan import launch

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(1200)]  # 632 s once at load average 20-58

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
SECTION = "Using it"


def readme_block(text: str, section: str = SECTION) -> list[str]:
    """The commands of the first ``sh`` block under the heading ``## <section>``: its lines with
    backslash continuations joined, blank lines dropped (comments are left to the shell)."""
    lines = text.splitlines()
    start = next((i for i, ln in enumerate(lines) if re.fullmatch(rf"#+\s+{re.escape(section)}\s*", ln)), None)
    assert start is not None, f"README.md has no heading {section!r}"
    level = len(lines[start]) - len(lines[start].lstrip("#"))
    body: list[str] = []
    in_block = False
    for ln in lines[start + 1:]:
        heading = re.match(r"(#+)\s", ln)
        if not in_block and heading and len(heading.group(1)) <= level:
            break
        if not in_block and ln.strip() in ("```sh", "```bash", "```shell"):
            in_block = True
        elif in_block and ln.strip() == "```":
            break
        elif in_block:
            body.append(ln)
    assert in_block, f"README.md's {section!r} section has no sh block"
    commands: list[str] = []
    pending = ""
    for ln in body:
        if ln.rstrip().endswith("\\"):
            pending += ln.strip()[:-1].strip() + " "
            continue
        full = (pending + ln.strip()).strip()
        pending = ""
        if full:
            commands.append(full)
    return commands


def test_readme_block_is_read_from_the_markdown() -> None:
    """The parser on a small document: the right section, continuations joined."""
    doc = "# x\n```sh\nnot this\n```\n## Using it\ntext\n```sh\na \\\n  b\n\nc  # d\n```\n```sh\nz\n```\n## Next\n"
    assert readme_block(doc) == ["a b", "c  # d"]
    commands = readme_block(README.read_text())
    assert commands[0].startswith("source ") and any(c.startswith("drs down") for c in commands)


def _busy_ports(ports: list[int]) -> list[int]:
    busy = []
    for port in ports:
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                busy.append(port)
    return busy


def _docs(text: str) -> list[dict]:
    """The JSON objects printed in ``text`` (one after the other, possibly multi-line)."""
    out, dec, i = [], json.JSONDecoder(), 0
    while (i := text.find("{", i)) >= 0:
        try:
            obj, end = dec.raw_decode(text, i)
        except json.JSONDecodeError:
            i += 1
            continue
        out.append(obj)
        i = end
    return out


@dataclass
class Run:
    """The block's shell state and what the checks need to know about the system."""

    cwd: Path
    env: dict[str, str]
    prelude: list[str] = field(default_factory=list)
    """Lines that set up the shell (``source``, ``export``), run again before every later line."""
    bus: ZenohBus | None = None
    keys: Keys = field(default_factory=Keys)
    drs_line_id: str = ""
    zenoh_line_id: str = ""
    log: list[str] = field(default_factory=list)

    def supervisor(self) -> launch.Supervisor:
        """The supervisor of the block's ``drs up``: deploy/launch.yaml, run directory under ``cwd``."""
        cfg = launch.load_launch_config()
        cfg.run_dir = str(self.cwd / cfg.run_dir)
        return launch.Supervisor(cfg)

    def script(self, command: str) -> str:
        return "\n".join(["set -e -o pipefail", *self.prelude, command])

    def run(self, command: str, timeout_s: float) -> subprocess.CompletedProcess[str]:
        t0 = time.monotonic()
        proc = subprocess.run(["bash", "-c", self.script(command)], cwd=self.cwd, env=self.env, text=True,
                              capture_output=True, timeout=timeout_s)
        self.log.append(f"{command!r}: rc {proc.returncode} in {time.monotonic() - t0:.1f} s")
        assert proc.returncode == 0, (f"README line failed ({proc.returncode}): {command}\n{proc.stdout}\n"
                                      f"{proc.stderr}\n{self.log_tails()}")
        return proc

    def log_tails(self, lines: int = 15) -> str:
        """The last lines of every service's log (what a failure needs)."""
        logs = sorted((Path(self.supervisor().run_dir) / "logs").glob("*.log"))
        return "\n".join(f"--- {p.name}\n" + "\n".join(p.read_text(errors="replace").splitlines()[-lines:])
                         for p in logs)

    def robot_status(self) -> dict:
        assert self.bus is not None
        return self.bus.query(self.keys.robot_cmd("status"), Request("status"), timeout_s=10.0).data

    def wait_robot(self, cond: Callable[[dict], bool], timeout_s: float, what: str) -> dict:
        """Poll robot_io's status (the test's own session) until ``cond`` holds."""
        deadline = time.monotonic() + timeout_s
        while True:
            st = self.robot_status()
            if cond(st):
                return st
            assert time.monotonic() < deadline, f"robot_io never showed {what} within {timeout_s} s: {st}"
            time.sleep(0.2)


# ---------------------------------------------------------------------------- one check per line


def check_source(run: Run, command: str) -> None:
    run.run(command + "\ncommand -v drs zenoh", 60)
    run.prelude.append(command)


def check_up(run: Run, command: str) -> None:
    cfg = launch.load_launch_config()
    busy = _busy_ports(list(cfg.ports.values()))
    assert not busy, (f"the README block needs the fixed ports of deploy/launch.yaml free, but {busy} are in use "
                      "(`ss -ltnp`; another system left running?)")
    out = run.run(command, 240).stdout
    assert "drs: up" in out, out
    run.bus = ZenohBus(launch.client_bus_config(cfg))
    run.wait_robot(lambda st: st["mode"] != "", 60, "a status")


def check_status(run: Run, command: str) -> None:
    out = run.run(command, 120).stdout
    alive = re.search(r"alive on the bus: (.*)", out)
    assert alive and {"robot_io", "perception", "servo", "spectro", "recorder"} <= set(alive.group(1).split(", ")), out
    assert "robot: {" in out and "unavailable" not in out, out


def check_calibrate(run: Run, command: str) -> None:
    out = run.run(command, 240).stdout
    replies = _docs(out)
    assert len(replies) == command.count("drs calibrate"), out
    assert run.bus is not None
    status = run.bus.query(run.keys.spectro_cmd("status"), Request("status"), timeout_s=10.0).data
    assert status["calibrated"] is True, status


def check_line(run: Run, command: str) -> None:
    out = run.run(command, 600).stdout
    docs = _docs(out)
    assert docs and docs[0].get("published") and docs[-1]["outcome"] == "done", out
    run.drs_line_id = docs[0]["published"]


def check_zenoh_put(run: Run, command: str) -> None:
    out = run.run(command, 60)
    assert "Traceback" not in out.stderr, out.stderr


def check_zenoh_subscribe(run: Run, command: str, timeout_s: float = 600.0) -> None:
    """The subscription runs until Ctrl-C: read its lines until servo has scanned the zenoh CLI's
    line (a new line id, seen scanning, then done), then send it SIGINT."""
    proc = subprocess.Popen(["bash", "-c", run.script(command)], cwd=run.cwd, env=run.env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    lines: queue.Queue[str | None] = queue.Queue()

    def pump() -> None:
        assert proc.stdout is not None
        for ln in proc.stdout:
            lines.put(ln)
        lines.put(None)

    threading.Thread(target=pump, daemon=True).start()
    stages: dict[str, list[str]] = {}
    seen: list[str] = []
    deadline = time.monotonic() + timeout_s
    outcome = ""
    try:
        while not outcome:
            left = deadline - time.monotonic()
            assert left > 0, f"the zenoh CLI's line did not end within {timeout_s} s: {stages}\n{''.join(seen[-20:])}"
            try:
                ln = lines.get(timeout=min(left, 1.0))
            except queue.Empty:
                continue
            assert ln is not None, f"zenoh subscribe ended by itself (rc {proc.wait()}):\n{''.join(seen[-20:])}"
            seen.append(ln)
            m = re.search(r"\{.*\}", ln)
            st = json.loads(m.group(0)) if m else {}
            if st.get("_schema") != "drs.ServoStatus" or st.get("line_id") in ("", run.drs_line_id):
                continue
            line_stages = stages.setdefault(st["line_id"], [])
            if not line_stages or line_stages[-1] != st["stage"]:
                line_stages.append(st["stage"])
            if st["stage"] in ("done", "aborted"):
                outcome, run.zenoh_line_id = st["stage"], st["line_id"]
    finally:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
    run.log.append(f"{command!r}: servo status decoded, lines {stages}")
    assert outcome == "done" and any("scan" in s for s in stages.values()), stages


def check_estop(run: Run, command: str) -> None:
    out = run.run(command, 120).stdout
    (reply,) = _docs(out)
    assert reply["robot_io_seen"] is True, out
    if "--release" in command:
        run.wait_robot(lambda st: st["estop"] is False, 30, "the e-stop released")
    else:
        st = run.wait_robot(lambda st: st["estop"] is True, 30, "the e-stop engaged")
        assert st["mode"] == "estop", st


def check_report(run: Run, command: str) -> None:
    out = run.run(command, 300).stdout
    m = re.search(r"written to (\S+)", out)
    assert m, out
    report = run.cwd / m.group(1) if not Path(m.group(1)).is_absolute() else Path(m.group(1))
    text = report.read_text()
    for line_id in (run.drs_line_id, run.zenoh_line_id):
        m = re.search(rf"## Line `{re.escape(line_id)}`.*?(\d+) scan spectra", text, re.S)
        assert m and int(m.group(1)) > 0, f"the report has no scan spectra of the line {line_id}:\n{text[:3000]}"


def check_down(run: Run, command: str) -> None:
    if run.bus is not None:
        run.bus.close()
        run.bus = None
    out = run.run(command, 180).stdout
    assert "drs: down" in out, out
    assert not run.supervisor().running(), "supervisord still answers after drs down"


CHECKS: list[tuple[str, Callable[[Run, str], None]]] = [
    (r"source \S+/activate\b", check_source),
    (r"drs up\b", check_up),
    (r"drs status\b", check_status),
    (r"drs calibrate\b", check_calibrate),
    (r"drs line\b", check_line),
    (r"zenoh\b.* put --encoder drs\b", check_zenoh_put),
    (r"zenoh\b.* subscribe --decoder drs\b", check_zenoh_subscribe),
    (r"drs estop\b", check_estop),
    (r"drs report\b", check_report),
    (r"drs down\b", check_down),
]


def _check_of(command: str) -> Callable[[Run, str], None]:
    for pattern, check in CHECKS:
        if re.match(pattern, command):
            return check
    raise AssertionError(f"README line with no check in tests/e2e/test_readme.py (add one): {command}")


def test_the_readme_block_runs_as_written(tmp_path) -> None:
    commands = readme_block(README.read_text())
    checks = [_check_of(c) for c in commands]  # every line is checked: fail before starting anything
    assert any(c.startswith("drs down") for c in commands), "the block must stop the system it starts"
    (tmp_path / ".venv").symlink_to(ROOT / ".venv")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("DRS_", "VIRTUAL_ENV"))}
    env["MUJOCO_GL"] = env.get("MUJOCO_GL", "egl")
    run = Run(tmp_path, env)
    t0 = time.monotonic()
    try:
        for command, check in zip(commands, checks, strict=True):
            check(run, command)
    finally:
        if run.bus is not None:
            run.bus.close()
        run.supervisor().shutdown()  # whatever failed, nothing is left running
        print("\n".join(run.log + [f"README block: {time.monotonic() - t0:.0f} s"]))
