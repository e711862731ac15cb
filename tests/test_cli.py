"""The ``dad-hil`` entry point itself: lazy subcommand imports, and how errors reach the user."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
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


def _probe(*argv: str) -> tuple[str, dict[str, Any]]:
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
    # The probe does see heavy imports when there are some: loading `analyze` imports the DBC machinery.
    out, report = _probe("analyze", "--help")
    assert report["code"] == 0 and "--jobs" in out
    assert "cantools" in report["heavy"]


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


# --- errors: DadHilError is the user's, anything else is ours ------------------------------------


def test_every_user_error_class_is_a_dadhilerror() -> None:
    from dad_hil.config import ConfigError
    from dad_hil.errors import BusOpenError, DadHilError, LogError, SafetyStop, UsageError
    from dad_hil.logs.frames import LogFormatError
    from dad_hil.wire.busload import BusLoadError
    from dad_hil.wire.protocol import DbcError, ErrorFrameError, ProtocolError

    # (class, still a ValueError: callers and tests have always caught these as ValueError)
    tree = [
        (UsageError, True),
        (ConfigError, True),
        (ProtocolError, True),
        (ErrorFrameError, True),
        (DbcError, True),
        (BusLoadError, True),
        (LogError, True),
        (LogFormatError, True),
        (BusOpenError, False),
        (SafetyStop, False),
    ]
    for cls, value_error in tree:
        assert issubclass(cls, DadHilError), cls
        assert issubclass(cls, ValueError) == value_error, cls
    assert issubclass(LogFormatError, LogError) and issubclass(ErrorFrameError, ProtocolError)


def test_a_user_error_is_one_line_exit_1(capsys: pytest.CaptureFixture[str]) -> None:
    # A bad sweep assignment is caught before any simulation.
    assert cli.main(["sweep", "no-equals-sign"]) == cli.EXIT_ERROR
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == [
        "dad-hil: error: sweep: expected KEY=V1,V2,... (e.g. rig.gear.backlash_deg=0.5,1,2), got 'no-equals-sign'"
    ]


def test_a_bad_sweep_value_is_a_user_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["sweep", "rig.gear.backlash_deg={"]) == cli.EXIT_ERROR
    assert capsys.readouterr().err.strip().splitlines() == [
        "dad-hil: error: sweep: rig.gear.backlash_deg: '{' is not a YAML value"
    ]


def test_a_user_error_with_debug_shows_the_traceback_then_the_line(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert cli.main(["--debug", "sweep", "no-equals-sign"]) == cli.EXIT_ERROR
    err = capsys.readouterr().err
    assert err.startswith("Traceback (most recent call last):") and "UsageError" in err
    assert err.strip().splitlines()[-1].startswith("dad-hil: error: sweep: expected KEY=V1")


def test_node_ids_that_collide_on_the_wire_are_a_config_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from dad_hil.config import default_config_path

    # Node 112's DRIVE_COMMAND id is 0x010 + 112 = 0x080, SYNC's: the config's own checks let it through.
    text = default_config_path().read_text(encoding="utf-8").replace("node_id: 2", "node_id: 112")
    path = tmp_path / "n112.yaml"
    path.write_text(text, encoding="utf-8")
    assert cli.main(["run", "--config", str(path), "--duration", "0.1"]) == cli.EXIT_ERROR
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"dad-hil: error: {path}: drives: node ids [1, 112]")
    assert "share CAN id 0x080" in lines[0]


def test_a_config_that_is_not_utf8_is_a_user_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "latin1.yaml"
    path.write_bytes("rig: {}  # Lüfter\n".encode("latin-1"))
    assert cli.main(["check-config", str(path)]) == cli.EXIT_ERROR
    assert capsys.readouterr().err.splitlines() == [
        f"dad-hil: error: {path}: not UTF-8 text (invalid start byte at byte 12)"
    ]


def test_an_unwritable_output_is_a_user_error(tmp_path: Path) -> None:
    from dad_hil.errors import DadHilError
    from dad_hil.results.output import write_metrics, write_series

    blocker = tmp_path / "a-file"
    blocker.write_text("", encoding="utf-8")
    with pytest.raises(DadHilError, match="cannot write"):
        write_metrics({"x": 1.0}, blocker / "m.json")
    with pytest.raises(DadHilError, match="cannot write"):
        write_series({"t": np.zeros(3)}, blocker / "s", "csv")


def _boom(exc: BaseException) -> object:
    def raiser(*_args: object, **_kwargs: object) -> object:
        raise exc

    return raiser


def test_any_other_exception_is_an_internal_error_without_traceback(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import dad_hil.config_layers as shared  # what every command reads its config files with

    # A ValueError is no longer taken for the user's mistake: only DadHilError is.
    monkeypatch.setattr(shared, "read_yaml", _boom(ValueError("index out of step")))
    assert cli.main(["check-config", "whatever.yaml"]) == cli.EXIT_ERROR
    assert capsys.readouterr().err.splitlines() == [
        "dad-hil: internal error: ValueError: index out of step"
        " (run with --debug for the traceback; please report it)"
    ]


def test_an_internal_error_with_debug_shows_the_traceback(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import dad_hil.config_layers as shared  # what every command reads its config files with

    monkeypatch.setattr(shared, "read_yaml", _boom(RuntimeError("boom")))
    assert cli.main(["check-config", "whatever.yaml", "--debug"]) == cli.EXIT_ERROR
    err = capsys.readouterr().err
    assert err.startswith("Traceback (most recent call last):")
    assert "raise exc" in err and "RuntimeError: boom" in err
    assert err.strip().splitlines()[-1] == "dad-hil: internal error: RuntimeError: boom (please report it)"


def test_ctrl_c_is_still_interrupted_130(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import dad_hil.config_layers as shared  # what every command reads its config files with

    monkeypatch.setattr(shared, "read_yaml", _boom(KeyboardInterrupt()))
    assert cli.main(["check-config", "whatever.yaml"]) == 130
    assert capsys.readouterr().err.splitlines() == ["dad-hil: interrupted"]


_PATCHED_ENTRY = """\
import sys
import dad_hil.config_layers as layers

def boom(*args, **kwargs):
    raise RuntimeError("boom")

layers.read_yaml = boom  # what check-config reads its file with
from dad_hil.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.parametrize("debug", [False, True])
def test_internal_error_in_a_real_process(debug: bool) -> None:
    argv = ["check-config", "whatever.yaml", *(["--debug"] if debug else [])]
    res = subprocess.run(
        [sys.executable, "-c", _PATCHED_ENTRY, *argv], capture_output=True, text=True, timeout=120
    )
    assert res.returncode == cli.EXIT_ERROR and res.stdout == ""
    lines = res.stderr.strip().splitlines()
    if debug:
        assert lines[0] == "Traceback (most recent call last):" and "RuntimeError: boom" in lines
        assert lines[-1] == "dad-hil: internal error: RuntimeError: boom (please report it)"
    else:
        assert lines == [
            "dad-hil: internal error: RuntimeError: boom (run with --debug for the traceback; please report it)"
        ]


def test_analyze_of_a_folder_says_it_is_a_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["analyze", str(tmp_path)]) == cli.EXIT_ERROR
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"dad-hil: error: {tmp_path}: is a folder; name the log files in it (e.g. {tmp_path}/*.blf)"
    ]


def test_a_truncated_mf4_is_one_line_without_a_destructor_traceback(tmp_path: Path) -> None:
    """asammdf's MDF4.__del__ raised on the half-opened file and Python printed it after our line."""
    pytest.importorskip("asammdf")
    import can

    log = tmp_path / "whole.mf4"
    writer = can.Logger(str(log))  # python-can's own MF4 writer, as `run --log` uses it
    for k in range(2000):
        writer.on_message_received(can.Message(timestamp=k * 1e-3, arbitration_id=0x80, data=[k % 256]))
    writer.stop()
    truncated = tmp_path / "truncated.mf4"
    truncated.write_bytes(log.read_bytes()[: log.stat().st_size // 3])
    out = subprocess.run(
        [sys.executable, "-m", "dad_hil", "analyze", str(truncated), "--json"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == cli.EXIT_ERROR
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"dad-hil: error: {truncated}: "), out.stderr
    assert "python-can cannot open it" in lines[0]


def test_output_folders_are_never_reused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Two runs with the default folder get two folders (even within one second), and an --out
    that already holds files is not written into: the next free name is used, and said."""
    import dad_hil.commands._shared as shared

    monkeypatch.chdir(tmp_path)
    first = shared.out_dir(argparse.Namespace(out=None), "simulate")
    second = shared.out_dir(argparse.Namespace(out=None), "simulate")
    assert first != second and first.is_dir() and second.is_dir()
    named = tmp_path / "mine"
    assert shared.out_dir(argparse.Namespace(out=str(named)), "simulate") == named  # new: taken
    assert shared.out_dir(argparse.Namespace(out=str(named)), "simulate") == named  # still empty
    (named / "dad-constant.metrics.json").write_text("{}", encoding="utf-8")
    capsys.readouterr()
    again = shared.out_dir(argparse.Namespace(out=str(named)), "simulate")
    assert again == tmp_path / "mine-2" and (named / "dad-constant.metrics.json").read_text() == "{}"
    assert capsys.readouterr().err == f"dad-hil: note: {named} already holds files; writing to {again}\n"
    afile = tmp_path / "a-file"
    afile.write_text("", encoding="utf-8")
    with pytest.raises(shared.DadHilError, match="exists and is not a folder"):
        shared.out_dir(argparse.Namespace(out=str(afile)), "simulate")


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        (("node_id: 2", "node_id: 112"), "drives: node ids [1, 112]"),
        (("bitrate: 1000000", "bitrate: 500000"), "bus: 1000 Hz schedule needs"),
    ],
    ids=["sync-id-clash", "bus-load"],
)
def test_check_config_refuses_what_run_refuses(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], change: tuple[str, str], expected: str
) -> None:
    from dad_hil.config import default_config_path

    path = tmp_path / "c.yaml"
    path.write_text(default_config_path().read_text(encoding="utf-8").replace(*change), encoding="utf-8")
    assert cli.main(["check-config", str(path)]) == cli.EXIT_ERROR
    check = capsys.readouterr().err.strip().splitlines()
    assert len(check) == 1 and check[0].startswith(f"dad-hil: error: {path}: {expected}")
    assert cli.main(["run", "--config", str(path), "--duration", "0.1"]) == cli.EXIT_ERROR
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("run.txt", "cannot record in '.txt': use one of .asc .blf .csv .db .log .mf4 .trc"),
        ("run", "cannot record in 'a file without a suffix'"),
        ("run.blf.gz", "cannot record in '.blf.gz'"),
        ("existing.blf", "already exists; an earlier recording is not overwritten"),
    ],
)
def test_run_refuses_a_log_it_could_not_read_back_or_would_overwrite(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str, expected: str
) -> None:
    log = tmp_path / name
    if name.startswith("existing"):
        log.write_bytes(b"an earlier recording")
    assert cli.main(["run", "--lockstep", "--duration", "0.1", "--log", str(log)]) == cli.EXIT_ERROR
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"dad-hil: error: {log}: {expected}")
    assert (log.read_bytes() == b"an earlier recording") if name.startswith("existing") else not log.exists()
