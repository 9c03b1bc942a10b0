"""Two hosts on one machine (network namespaces, a veth pair, Zenoh over explicit endpoints):
a scan across the link, the link cut both ways and restored, the link starved (``tc tbf``).

perception (the oracle, see ``test_system_faults``) runs in ``drs-gpu``; robot_io, servo,
spectro and the recorder in ``drs-robot``. Each scenario runs inside ``drs-robot``
(:meth:`drs_scan.twohost.TwoHostSystem.in_robot_ns`) and returns its measurements, taken on the
robot clock; the assertions are here. Needs root and ``ip netns`` (skipped otherwise).
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

from drs_scan.faults import NetNs
from drs_scan.twohost import TwoHostConfig, TwoHostSystem

REASON = NetNs.unavailable_reason()
pytestmark = [pytest.mark.integration, pytest.mark.faults, pytest.mark.netns,
              pytest.mark.skipif(bool(REASON), reason=REASON or "network namespaces available")]
STOP_BOUND_MS = 150.0
HOLD_BOUND_MS = 300.0
ABORT_BOUND_MS = 500.0  # servo aborts within 0.5 s of losing perception (issue #7)


@pytest.fixture(scope="module")
def twohost(tmp_path_factory) -> Iterator[TwoHostSystem]:
    system = TwoHostSystem(TwoHostConfig(run_dir=str(tmp_path_factory.mktemp("twohost") / "run"),
                                         netns_suffix=str(os.getpid() % 100_000)))
    system.up()
    try:
        yield system
    finally:
        system.down()


def record_all(record_property, measured: dict) -> None:
    for k, v in measured.items():
        if isinstance(v, int | float | str) or v is None:
            record_property(k, v)
        elif isinstance(v, dict):
            for kk, vv in v.items():
                record_property(f"{k}.{kk}", vv)


def test_a_scan_works_across_the_two_hosts(twohost, record_property):
    out = twohost.scan()
    record_all(record_property, out)
    assert out["stage"] == "done", out
    assert out["scan_spectra"] > 0


def test_link_cut_both_ways_mid_scan_then_restored(twohost, record_property):
    m = twohost.in_robot_ns("cut", "--hold-s", "3")
    record_all(record_property, m)
    assert m["hold_after_lost_ms"] <= HOLD_BOUND_MS and m["stop_after_hold_ms"] <= STOP_BOUND_MS, m
    assert m["abort_retract_after_lost_ms"] is not None and m["abort_retract_after_lost_ms"] <= ABORT_BOUND_MS, m
    assert m["retract_mm"] >= 15.0
    assert m["line_end"]["stage"] == "aborted", m
    assert m["after_restore"]["max_speed_mm_s"] < 0.1 and m["after_restore"]["moved_mm"] < 0.05, \
        f"motion resumed by itself after the link came back: {m['after_restore']}"
    assert m["new_line_after_restore"] == "done", m


def test_link_starved_mid_scan(twohost, record_property):
    m = twohost.in_robot_ns("starve", "--hold-s", "3", "--rate", "50kbit")
    record_all(record_property, m)
    assert m["hold_after_lost_ms"] <= HOLD_BOUND_MS and m["stop_after_hold_ms"] <= STOP_BOUND_MS, m
    assert m["line_end"]["stage"] == "aborted", m
    assert m["after_restore"]["max_speed_mm_s"] < 0.1 and m["after_restore"]["moved_mm"] < 0.05, \
        f"motion resumed by itself after the link recovered: {m['after_restore']}"
    assert m["new_line_after_restore"] == "done", m
