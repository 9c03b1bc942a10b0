"""A closed loop on the MuJoCo twin for integration tests: robot_io (the real service; the twin,
or the twin behind the FRI stand-in), servo (shipped model) and the oracle perception, each in
its own Zenoh session over loopback, plus the user's client."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from common.bus import BusConfig, ZenohBus
from common.keys import Keys
from drs_scan.client import SystemClient
from drs_scan.oracle import OracleConfig
from drs_scan.oracle import bootstrap as oracle_bootstrap
from services.robot_io.config import RobotIoConfig
from services.robot_io.iiwa import IiwaConfig
from services.robot_io.service import RobotIoService
from services.robot_io.service import bootstrap as robot_bootstrap
from services.servo.config import ServoConfig
from services.servo.service import bootstrap as servo_bootstrap
from tests.conftest import free_port, wait_for


@contextmanager
def closed_loop(backend: str) -> Iterator[tuple[SystemClient, RobotIoService, Any]]:
    """robot_io (twin, or twin behind the FRI stand-in), servo and the oracle; yields the user's
    client, the robot_io service and the arm it drives."""
    from services.robot_io.sim import make_twin
    from services.robot_io.sim.fri_standin import FriTwin

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    keys = Keys(f"drsfri{port}")
    cfg = RobotIoConfig(backend=backend, real_time_factor=1.0)
    cfg.scene.enabled = cfg.wrist.enabled = False
    twin = make_twin(render_threads=False)
    arm = FriTwin(twin, IiwaConfig()) if backend == "iiwa-twin" else twin
    stop = threading.Event()
    with ZenohBus(BusConfig(listen=[endpoint])) as robot_bus, ZenohBus(BusConfig(connect=[endpoint])) as servo_bus, \
            ZenohBus(BusConfig(connect=[endpoint])) as oracle_bus, ZenohBus(BusConfig(connect=[endpoint])) as user:
        robot = robot_bootstrap(cfg, bus=robot_bus, twin=arm, keys=keys)
        servo = servo_bootstrap(ServoConfig(), bus=servo_bus, keys=keys)
        assert servo.controller.estimator.method == "gmm-lls"  # the shipped model loaded
        oracle = oracle_bootstrap(OracleConfig(pixel_noise_px=0.5, height_noise_mm=0.05, latency_s=0.04),
                                  bus=oracle_bus, keys=keys)
        threads = [threading.Thread(target=servo.run, args=(stop,), daemon=True),
                   threading.Thread(target=oracle.run, args=(stop,), daemon=True)]
        robot.start()
        for t in threads:
            t.start()
        try:
            watch = user.watch_liveliness(f"{keys.prefix}/alive/*")
            wait_for(lambda: len(watch.alive_keys()) == 3, 30.0, what="robot_io, servo and oracle tokens")
            yield SystemClient(user, keys), robot, arm
        finally:
            stop.set()
            for t in threads:
                t.join(timeout=10)
            robot.close()
            servo.close()
            oracle.close()
