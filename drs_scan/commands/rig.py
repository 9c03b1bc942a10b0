"""``drs rig check``: the cameras, arm and spectrometer this host finds, in one table, with the
fix for each that is missing (``--json FILE`` too). See :mod:`drs_scan.rig`."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("rig", help="the real cell: what this host finds (drs rig check)")
    rig_sub = p.add_subparsers(dest="rig_command", required=True, metavar="COMMAND")
    c = rig_sub.add_parser("check", help="probe the cameras, the arm and the spectrometer; print one table")
    c.add_argument("--config", default=None, help="robot_io YAML (default deploy/robot_io.yaml)")
    c.add_argument("--spectro-config", default=None, help="spectro YAML (default deploy/spectro.yaml)")
    c.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="robot_io override, e.g. backend=iiwa, wrist.source=realsense")
    c.add_argument("--spectro-set", action="append", default=[], metavar="KEY=VALUE", help="spectro override")
    c.add_argument("--frames", type=int, default=5, help="frames read from each camera (default 5)")
    c.add_argument("--arm-steps", type=int, default=200, help="control steps of the twin/kinematic arm")
    c.add_argument("--json", default=None, metavar="FILE", help="also write the rows as JSON")
    c.set_defaults(func=cmd_rig_check)


def cmd_rig_check(args: argparse.Namespace) -> int:
    """Print the table; 0 if every enabled part was found, 1 otherwise."""
    from common.config import load_config
    from services.robot_io.config import RobotIoConfig
    from services.spectro.config import SpectroConfig

    from ..rig import ROBOT_IO_YAML, SPECTRO_YAML, all_found, format_table, rig_check, write_json

    robot_cfg = load_config(RobotIoConfig, args.config or ROBOT_IO_YAML, args.set)
    spectro_cfg = load_config(SpectroConfig, args.spectro_config or SPECTRO_YAML, args.spectro_set)
    rows = rig_check(robot_cfg, spectro_cfg, frames=args.frames, arm_steps=args.arm_steps)
    print(format_table(rows))
    if args.json:
        write_json(rows, args.json)
        print(f"drs: rig check written to {args.json}")
    return 0 if all_found(rows) else 1
