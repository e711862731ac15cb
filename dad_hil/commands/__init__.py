"""CLI subcommands; each module exposes ``add_subparser(subparsers)`` (cantools' pattern)."""

from __future__ import annotations

import argparse
from types import ModuleType

from dad_hil.commands import analyze, check_config, compare, emulate, replay, run, simulate, sweep

COMMANDS: tuple[ModuleType, ...] = (run, simulate, compare, sweep, check_config, emulate, analyze, replay)


def common_parent() -> argparse.ArgumentParser:
    """Options every subcommand accepts."""
    parent = argparse.ArgumentParser(add_help=False)
    parent.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    return parent
