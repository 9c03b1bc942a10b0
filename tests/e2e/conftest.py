"""End-to-end fixtures: the real launcher (supervisord + services as processes) on free
loopback ports and a temporary run directory, and a client bus joined to it."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from common.bus import ZenohBus
from drs_scan import launch
from tests.conftest import free_port


@pytest.fixture
def launch_system(tmp_path) -> Iterator[Callable[..., tuple[launch.Supervisor, ZenohBus, launch.LaunchConfig]]]:
    """Factory: ``launch_system(services, extra_args={svc: "--set ..."})`` starts the services
    under supervisord and returns (supervisor, client bus, config). Everything is shut down after
    the test, whatever happens."""
    started: list[tuple[launch.Supervisor, ZenohBus]] = []

    def start(services: list[str], extra_args: dict[str, str] | None = None, timeout_s: float = 90.0):
        cfg = launch.LaunchConfig(
            run_dir=str(tmp_path / "run"),
            services=services,
            ports={s: free_port() for s in launch.SERVICES},
            ready_timeout_s=timeout_s,
            extra_args=extra_args or {},
        )
        sup = launch.up(cfg, services)
        bus = ZenohBus(launch.client_bus_config(cfg))
        started.append((sup, bus))
        return sup, bus, cfg

    yield start
    for sup, bus in started:
        bus.close()
        sup.shutdown()
