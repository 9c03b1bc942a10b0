"""``drs --help``: operating commands first, the twin and testing tools under ``drs sim``, their
old top-level names still accepted but not listed."""

from __future__ import annotations

import argparse

import pytest

from drs_scan.cli import build_parser
from drs_scan.commands import _groups

SIM_TOOLS = ("oracle", "twin-up", "twin-trials", "twin-report", "fault", "twohost")


def _top_level(parser: argparse.ArgumentParser) -> argparse._SubParsersAction:
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))


def _listed(parser: argparse.ArgumentParser) -> list[str]:
    """The command names in the order ``drs --help`` lists them."""
    return [a.dest for a in _top_level(parser)._choices_actions]


def test_help_lists_operating_commands_first_then_the_tool_groups() -> None:
    parser = build_parser()
    listed = _listed(parser)
    assert listed[:len(_groups.FIRST)] == list(_groups.FIRST)
    first_tool = min(listed.index(t) for t in _groups.TOOLS if t in listed)
    operating = listed[:first_tool]
    assert {"up", "line", "estop", "report", "calibrate", "demo", "eval", "spectro"} <= set(operating)
    assert not set(SIM_TOOLS) & set(listed), "testing tools must not be listed at the top level"
    assert all(name in _groups.TOOLS for name in listed[first_tool:])
    text = parser.format_help()
    assert text.index(" up ") < text.index(" sim ") < text.index(" bench ")


def test_sim_group_lists_every_testing_tool() -> None:
    parser = build_parser()
    sim = _top_level(parser).choices["sim"]
    assert set(SIM_TOOLS) <= set(_top_level(sim).choices)
    sim_line = next(a for a in _top_level(parser)._choices_actions if a.dest == "sim")
    assert all(t in sim_line.help for t in SIM_TOOLS)


@pytest.mark.parametrize("argv", [
    ["twin-report", "a.json"], ["fault", "signal", "servo", "KILL"], ["oracle"], ["twohost", "status"],
])
def test_old_names_are_aliases_of_the_sim_tools(argv: list[str]) -> None:
    parser = build_parser()
    old, new = parser.parse_args(argv), parser.parse_args(["sim", *argv])
    assert old.func is new.func
    assert (old.command, new.command, new.sim_command) == (argv[0], "sim", argv[0])
    same = {k: v for k, v in vars(old).items() if k != "command"}
    assert same == {k: v for k, v in vars(new).items() if k not in ("command", "sim_command")}
