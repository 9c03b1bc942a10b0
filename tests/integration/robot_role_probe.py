"""Run by ``test_robot_role_venv.py`` with the python of a virtual environment holding only
``drs-scan[robot]`` (no torch, no MuJoCo): imports the robot PC's services and starts robot_io
(iiwa backend, its FRI bridge a stand-in over the kinematic arm: there is no arm here), servo
and spectro as processes on real Zenoh; prints one JSON line of what it found. Not a test file.
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

BRIDGE = '''"""A stand-in FRI bridge over the kinematic arm, importable by module name (iiwa.bridge_modules)."""
from services.robot_io.backends import KinematicArm, KinematicConfig
from services.robot_io.sim.fri_standin import StandInController, make_bridge

globals().update(vars(make_bridge(StandInController(KinematicArm(KinematicConfig(control_period_s=0.005))))))
'''


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def main() -> int:
    work = Path(sys.argv[1])
    (work / "standin_fri_bridge.py").write_text(BRIDGE)
    out: dict[str, object] = {"torch_installed": importlib.util.find_spec("torch") is not None,
                              "mujoco_installed": importlib.util.find_spec("mujoco") is not None}
    import services.robot_io.iiwa  # noqa: F401
    import services.robot_io.service  # noqa: F401
    import services.servo.service  # noqa: F401
    import services.spectro.seabreeze_backend as sb
    import services.spectro.service  # noqa: F401
    from drs_scan import cli  # noqa: F401

    out["heavy_modules_loaded"] = sorted(m for m in ("torch", "mujoco", "sklearn") if m in sys.modules)
    cli_help = subprocess.run([str(Path(sys.executable).parent / "drs"), "--help"], capture_output=True, text=True,
                              timeout=120)
    out["drs_help_rc"] = cli_help.returncode
    out["drs_help_err"] = cli_help.stderr[-600:]
    out["pyseabreeze_devices"] = len(sb.import_spectrometers("pyseabreeze").list_devices())

    from common.bus import BusConfig, ZenohBus
    from common.codec import decode
    from common.keys import Keys
    from common.schemas import RobotState

    ports = {name: free_port() for name in ("robot_io", "servo", "spectro", "client")}
    prefix = f"drsrole{ports['client']}"
    env = {**os.environ, "DRS_KEY_PREFIX": prefix, "DRS_RUN_DIR": str(work / "runs"),
           "PYTHONPATH": str(work), "DRS_LOG_LEVEL": "INFO"}
    extra = {"robot_io": ["--set", "backend=iiwa", "--set", "iiwa.bridge_modules=[standin_fri_bridge]",
                          "--set", "safety.require_servo_liveliness=false"],
             "servo": [], "spectro": ["--set", "backend=sim"]}
    procs = {}
    bindir = Path(sys.executable).parent
    for name, port in ports.items():
        if name == "client":
            continue
        args = [str(bindir / f"drs-{name.replace('_', '-')}"), "--listen", f"tcp/127.0.0.1:{port}"]
        args += [a for other, p in ports.items() if other != name for a in ("--connect", f"tcp/127.0.0.1:{p}")]
        with open(work / f"{name}.log", "w") as log_file:  # the child keeps its own descriptor
            procs[name] = subprocess.Popen(args + extra[name], env=env, cwd=work, stdout=log_file,
                                           stderr=subprocess.STDOUT)
    try:
        keys = Keys(prefix)
        with ZenohBus(BusConfig(listen=[f"tcp/127.0.0.1:{ports['client']}"])) as bus:
            watch = bus.watch_liveliness(f"{prefix}/alive/*")
            states = bus.subscribe(keys.robot_state, capacity=1000)
            deadline = time.monotonic() + 90.0
            while time.monotonic() < deadline and len(watch.alive_keys()) < 3:
                if any(p.poll() is not None for p in procs.values()):
                    break
                time.sleep(0.1)
            out["alive"] = sorted(k.rsplit("/", 1)[-1] for k in watch.alive_keys())
            seen: list[dict[str, object]] = []
            deadline = time.monotonic() + 30.0
            while time.monotonic() < deadline and (not seen or seen[-1]["faults"]):
                item = states.recv(timeout_s=1.0)
                if item is not None:
                    state = decode(item.payload, RobotState)
                    seen.append({"mode": state.mode, "faults": state.faults})
            out["robot_state_first"] = seen[0] if seen else None  # during the FRI start sequence
            out["robot_state"] = seen[-1] if seen else None
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        out["exit_codes"] = {n: p.wait(timeout=20) for n, p in procs.items()}
    out["logs_tail"] = {n: (work / f"{n}.log").read_text()[-600:] for n in procs}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
