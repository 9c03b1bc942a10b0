"""Fault tests: fixtures shared by the in-process fuzzing (services' real ``bootstrap`` on a
FakeBus), the stalled-consumer test and the system-level fault tests (services as processes
under supervisord, see :mod:`drs_scan.faults`).

Hypothesis runs without an example database (nothing is written into the checkout) and without
a per-example deadline (the machine is shared, example times vary)."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

settings.register_profile("faults", database=None, deadline=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                                 HealthCheck.function_scoped_fixture])
settings.load_profile("faults")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "faults: fault injection (tests/faults)")
    config.addinivalue_line("markers", "netns: needs root and network namespaces (ip netns, tc)")


@pytest.fixture(scope="session")
def untrained_models(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A models directory of freshly initialised (untrained) perception networks: enough to run
    the real perception pipeline and service, not to see anything."""
    from drs_scan.faults import write_untrained_models

    return write_untrained_models(tmp_path_factory.mktemp("untrained_models"))
