"""Where a subcommand shows in ``drs --help``.

- A command that operates the system is added the usual way, ``sub.add_parser(NAME, help=...)``
  in a module's ``register(sub)``: it is listed first (the ones in :data:`FIRST` in that order,
  then the rest in the order they were registered).
- A digital-twin or testing tool is added with :func:`add_sim`: it becomes ``drs sim NAME``,
  and its old top-level name stays an alias that ``drs --help`` does not list (scripts and older
  docs keep working).
- The top-level groups in :data:`TOOLS` (``sim``, ``bench``, the data and training tools) are
  listed after the operating commands.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

SIM = "sim"
FIRST = ("up", "down", "status", "calibrate", "line", "estop", "report")
"""The operating commands at the top of ``drs --help``, in the order a session uses them."""
TOOLS = (SIM, "bench", "dataset", "train", "perception", "jacobian")
"""Top-level groups for developers and tests, listed after the operating commands."""


def sim_subparsers(sub: argparse._SubParsersAction) -> argparse._SubParsersAction:
    """The subparsers of ``drs sim`` (created by the first module that asks)."""
    parser = sub.choices.get(SIM)
    if parser is None:
        parser = sub.add_parser(SIM, help="the digital twin and testing tools",
                                description="The digital twin and testing tools (not needed to operate the system).")
        return parser.add_subparsers(dest="sim_command", required=True, metavar="TOOL")
    for action in parser._subparsers._group_actions if parser._subparsers else []:
        if isinstance(action, argparse._SubParsersAction):
            return action
    raise RuntimeError("drs sim has no subcommands")  # unreachable: created above with them


def add_sim(sub: argparse._SubParsersAction, name: str, help_text: str,
            configure: Callable[[argparse.ArgumentParser], None]) -> None:
    """Add ``drs sim NAME`` and the unlisted alias ``drs NAME``; ``configure(parser)`` adds the
    arguments (and ``set_defaults(func=...)``) to each."""
    configure(sim_subparsers(sub).add_parser(name, help=help_text, description=help_text))
    # add_parser without help=: argparse does not list it in `drs --help`
    configure(sub.add_parser(name, description=f"{help_text} (old name of `drs {SIM} {name}`)"))


def order_help(sub: argparse._SubParsersAction) -> None:
    """List the operating commands first (:data:`FIRST`, then the others as registered), then
    :data:`TOOLS`; ``drs sim``'s line names its tools."""
    sim = sub.choices.get(SIM)
    if sim is not None:
        tools = list(sim_subparsers(sub).choices)
        for action in sub._choices_actions:
            if action.dest == SIM:
                action.help = f"the digital twin and testing tools: {', '.join(tools)}"

    def rank(action: argparse.Action) -> tuple[int, int]:
        name = action.dest
        if name in FIRST:
            return 0, FIRST.index(name)
        if name in TOOLS:
            return 2, TOOLS.index(name)
        return 1, 0

    sub._choices_actions.sort(key=rank)  # stable: the rest keep their registration order
