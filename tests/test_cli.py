"""The ``dad-hil`` entry point itself: lazy subcommand imports, and how errors reach the user."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import pytest

from dad_hil import cli
from dad_hil.commands import COMMANDS

HEAVY = ("numba", "matplotlib", "cantools", "can")
"""Packages a start that only prints must not import (numba, matplotlib and cantools are the issue's;
python-can alone costs ~0.4 s of imports)."""

# Runs what the console script runs, in a fresh interpreter, then reports sys.modules.
_PROBE = """\
import json, sys
from dad_hil.cli import main
try:
    code = main(sys.argv[1:])
except SystemExit as exc:
    code = exc.code
print(json.dumps({"code": code, "heavy": [m for m in %r if m in sys.modules]}), file=sys.stderr)
"""


def _probe(*argv: str) -> tuple[str, dict[str, object]]:
    """stdout of ``dad-hil ARGV`` run in a subprocess, and its exit code and heavy imports."""
    res = subprocess.run(
        [sys.executable, "-c", _PROBE % (HEAVY,), *argv], capture_output=True, text=True, timeout=120
    )
    report = json.loads(res.stderr.strip().splitlines()[-1])
    return res.stdout, report


@pytest.mark.parametrize("argv", [["--help"], ["--version"], ["-h"]])
def test_help_and_version_import_no_heavy_package(argv: list[str]) -> None:
    out, report = _probe(*argv)
    assert report == {"code": 0, "heavy": []}
    assert out.strip()


def test_help_lists_every_subcommand_with_its_help_line() -> None:
    out, _ = _probe("--help")
    for command in COMMANDS:
        assert command.name in out
        # argparse may wrap a long help line: compare word by word.
        assert " ".join(command.help.split()) in " ".join(out.split())


def test_subcommand_help_imports_what_it_needs() -> None:
    # The probe itself can fail: loading `analyze` imports the DBC machinery.
    out, report = _probe("analyze", "--help")
    assert report["code"] == 0 and "--jobs" in out
    assert "cantools" in report["heavy"]  # type: ignore[operator]


def test_placeholders_show_what_the_real_parsers_show() -> None:
    """The cheap top-level parser's --help is the full parser's, character for character."""
    assert cli.build_parser(load=()).format_help() == cli.build_parser().format_help()


@pytest.mark.parametrize("command", [c.name for c in COMMANDS])
def test_each_subcommand_loads_and_keeps_its_options(command: str) -> None:
    full = cli.build_parser()
    lazy = cli.build_parser(load=(command,))
    assert _subparser(lazy, command).format_help() == _subparser(full, command).format_help()
    assert "--debug" in _subparser(lazy, command).format_help()


def _subparser(parser: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            sub: argparse.ArgumentParser = action.choices[name]
            return sub
    raise AssertionError("no subparsers")


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        ([], "the following arguments are required: COMMAND"),
        (["nosuch"], "invalid choice: 'nosuch'"),
        (["--bogus"], "the following arguments are required: COMMAND"),
        (["run", "--bogus"], "unrecognized arguments: --bogus"),
        (["run", "--duration", "abc"], "expected a number"),
    ],
)
def test_usage_errors_are_one_line_exit_2(
    argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as info:
        cli.main(argv)
    assert info.value.code == cli.EXIT_USAGE
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and needle in err and "(see --help)" in err
