"""CLI subcommands: one module per subcommand, imported only when that subcommand runs.

:data:`COMMANDS` names every subcommand, the module that implements it and its one-line help, so
that ``dad-hil --help`` can list them without importing a single module (they pull in numba,
cantools, python-can, matplotlib: about a second). Each module exposes
``add_subparser(subparsers)`` (cantools' pattern), which registers its real arguments through
:func:`add_command_parser`, and a ``main(args)`` the parser dispatches to. This package's own
import must stay cheap: it imports nothing beyond the standard library.
"""

from __future__ import annotations

import argparse
import importlib
from types import ModuleType
from typing import Any, NamedTuple

from dad_hil.commands._help import PlainHelpFormatter

__all__ = ["COMMANDS", "Command", "add_command_parser", "common_parent", "find_command", "load_command"]


class Command(NamedTuple):
    """One subcommand: its name on the command line, its module, its line in ``dad-hil --help``."""

    name: str
    module: str
    help: str


COMMANDS: tuple[Command, ...] = (
    Command("run", "dad_hil.commands.run", "control the rig over CAN in real time"),
    Command(
        "simulate",
        "dad_hil.commands.simulate",
        "run the emulated rig offline and write series, metrics and figures",
    ),
    Command(
        "compare",
        "dad_hil.commands.compare",
        "simulate the three allocations on the same rig (regulation and tracking) and compare them",
    ),
    Command(
        "sweep",
        "dad_hil.commands.sweep",
        "vary config keys over a grid, simulate the allocations at every point",
    ),
    Command("check-config", "dad_hil.commands.check_config", "validate a config file"),
    Command(
        "emulate",
        "dad_hil.commands.emulate",
        "emulate the two drives and the rig on a CAN bus (e.g. vcan0)",
    ),
    Command("analyze", "dad_hil.commands.analyze", "decode CAN logs into series, metrics and figures"),
    Command(
        "faults",
        "dad_hil.commands.faults",
        "inject every fault class into the embedded emulator and check the controller's reaction",
    ),
    Command(
        "export-dbc",
        "dad_hil.commands.export_dbc",
        "write the CAN database of the config's traffic (CiA 402: the PDO mapping configured)",
    ),
    Command(
        "identify",
        "dad_hil.commands.identify",
        "commission a rig: identify backlash, friction, gravity and inertia over the bus",
    ),
    Command(
        "replay",
        "dad_hil.commands.replay",
        "re-send a CAN log on a bus, or re-run the controller against it",
    ),
)
"""Every subcommand, in the order ``dad-hil --help`` lists them."""


def find_command(name: str) -> Command:
    """The :class:`Command` called ``name``; ``KeyError`` if there is none (a bug: names are fixed)."""
    for command in COMMANDS:
        if command.name == name:
            return command
    raise KeyError(name)


def load_command(name: str) -> ModuleType:
    """Import the module of subcommand ``name`` (the expensive part: it imports what it runs)."""
    return importlib.import_module(find_command(name).module)


def common_parent() -> argparse.ArgumentParser:
    """Options every subcommand accepts."""
    parent = argparse.ArgumentParser(add_help=False)
    parent.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    return parent


def add_command_parser(
    sub: Any, name: str, description: str | None, **kwargs: Any
) -> argparse.ArgumentParser:
    """Add subcommand ``name``'s parser to ``sub`` with the common options and its help from :data:`COMMANDS`.

    ``sub`` is what ``ArgumentParser.add_subparsers`` returned; ``kwargs`` go to its ``add_parser``.
    The help is plain text (:class:`~dad_hil.commands._help.PlainHelpFormatter`: the docstring's
    reST markup removed, examples on lines of their own, defaults shown), whatever
    ``formatter_class`` a command asks for (argparse's raw formatter was the way to keep examples).
    """
    kwargs["formatter_class"] = PlainHelpFormatter
    parser: argparse.ArgumentParser = sub.add_parser(
        name, parents=[common_parent()], help=find_command(name).help, description=description, **kwargs
    )
    return parser
