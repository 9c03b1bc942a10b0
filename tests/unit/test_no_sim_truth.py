"""perception and servo never read simulation truth (drs/sim/**): they see only what a real
system would see. This scans their source for any way of reaching it."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
FORBIDDEN = re.compile(
    r"sim/truth|drs/sim|SimTruth|sim_truth|TruthSnapshot|robot_io\.sim|robot_io import sim|\.truth\(|keys\.sim"
)


@pytest.mark.parametrize("service", ["perception", "servo"])
def test_service_never_reads_simulation_truth(service: str) -> None:
    offenders = []
    for path in sorted((ROOT / "services" / service).rglob("*.py")):
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if FORBIDDEN.search(line):
                offenders.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not offenders, "simulation truth reached from a service that must not see it:\n" + "\n".join(offenders)


def test_the_guard_itself_catches_a_reader(tmp_path: Path) -> None:
    assert FORBIDDEN.search('bus.subscribe(keys.sim_truth)')
    assert FORBIDDEN.search('from services.robot_io.sim import MujocoTwin')
    assert FORBIDDEN.search('"drs/sim/truth"')
    assert not FORBIDDEN.search('bus.subscribe(keys.features)')
