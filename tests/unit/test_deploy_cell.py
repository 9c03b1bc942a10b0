"""deploy/cell/: the real cell's overrides load into the services' configs, and every service
command line of the systemd argument files parses and names files that exist."""

from __future__ import annotations

import shlex
from pathlib import Path

from common.config import load_config
from common.service import parse_service_args
from services.robot_io.config import RobotIoConfig
from services.spectro.config import SpectroConfig

ROOT = Path(__file__).resolve().parents[2]
CELL = ROOT / "deploy" / "cell"


def test_cell_overrides_load_into_the_configs():
    robot = load_config(RobotIoConfig, CELL / "robot_io.yaml")
    assert robot.backend == "iiwa" and robot.real_time_factor == 0.0
    robot.iiwa.validate()
    assert robot.iiwa.send_period_ms == 5.0 and robot.scene.encoding == "jpeg"
    assert robot.safety.speed_cap_m_s <= 0.01  # first runs are slow
    spectro = load_config(SpectroConfig, CELL / "spectro.yaml")
    assert spectro.backend == "seabreeze" and spectro.discard_after_change >= 1


def test_systemd_argument_files_parse():
    services = {}
    for env in sorted((CELL / "systemd").glob("*.env")):
        values = dict(line.split("=", 1) for line in env.read_text().splitlines() if "=" in line)
        args = parse_service_args(values["DRS_SERVICE"], shlex.split(values["DRS_ARGS"]))
        assert args.listen and args.connect and (ROOT / args.zenoh_config).exists()
        if args.config != parse_service_args(values["DRS_SERVICE"], []).config:
            assert (ROOT / args.config).exists()
        services[values["DRS_SERVICE"]] = args.listen[0]
    assert set(services) == {"robot-io", "servo", "spectro", "perception"}
    assert len(set(services.values())) == 4  # each listens on its own endpoint
