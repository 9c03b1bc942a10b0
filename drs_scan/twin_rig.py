"""The closed loop on the MuJoCo twin over real Zenoh on loopback, in one process: robot_io (the
real service on the twin, cameras off), the oracle perception (:mod:`drs_scan.oracle`) and servo
(the shipped GMM-LLS model), each in its own thread and Zenoh session on a free port, and a user
session. The servo twin tests and ``drs bench area`` use it."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

from common.bus import BusConfig, ZenohBus
from common.keys import Keys
from services.robot_io.config import RobotIoConfig
from services.robot_io.service import bootstrap as robot_bootstrap
from services.servo.config import ServoConfig
from services.servo.service import bootstrap as servo_bootstrap

from .client import SystemClient
from .launch import LaunchError
from .oracle import OracleConfig
from .oracle import bootstrap as oracle_bootstrap


@contextlib.contextmanager
def twin_system(servo_cfg: ServoConfig | None = None,
                ready_timeout_s: float = 30.0) -> Iterator[tuple[SystemClient, Any]]:
    """Start the rig on a free port; yield the user's client and the twin (for truth the caller
    computes itself: the surface, the scene camera's projection)."""
    from services.robot_io.sim import make_twin

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    endpoint = f"tcp/127.0.0.1:{port}"
    keys = Keys(f"drstwin{port}")
    cfg = RobotIoConfig(real_time_factor=1.0)
    cfg.scene.enabled = cfg.wrist.enabled = False
    stop = threading.Event()
    twin = make_twin(render_threads=False)
    with ZenohBus(BusConfig(listen=[endpoint])) as robot_bus, ZenohBus(BusConfig(connect=[endpoint])) as servo_bus, \
            ZenohBus(BusConfig(connect=[endpoint])) as oracle_bus, ZenohBus(BusConfig(connect=[endpoint])) as user:
        robot = robot_bootstrap(cfg, bus=robot_bus, twin=twin, keys=keys)
        servo = servo_bootstrap(servo_cfg or ServoConfig(), bus=servo_bus, keys=keys)
        if servo.controller.estimator.method != "gmm-lls":
            raise LaunchError(f"servo runs {servo.controller.estimator.method}, not the shipped gmm-lls model")
        oracle = oracle_bootstrap(OracleConfig(pixel_noise_px=0.5, height_noise_mm=0.05, latency_s=0.04),
                                  bus=oracle_bus, keys=keys)
        threads = [threading.Thread(target=servo.run, args=(stop,), daemon=True),
                   threading.Thread(target=oracle.run, args=(stop,), daemon=True)]
        robot.start()
        for t in threads:
            t.start()
        try:
            watch = user.watch_liveliness(f"{keys.prefix}/alive/*")
            deadline = time.monotonic() + ready_timeout_s
            while len(watch.alive_keys()) < 3:
                if time.monotonic() > deadline:
                    raise LaunchError(f"robot_io, servo and oracle tokens not all seen in {ready_timeout_s} s")
                time.sleep(0.05)
            yield SystemClient(user, keys), twin
        finally:
            stop.set()
            for t in threads:
                t.join(timeout=10)
            robot.close()
            servo.close()
            oracle.close()
