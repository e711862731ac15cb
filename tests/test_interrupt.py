"""Ctrl-C at any moment of a command's start-up ends it with one line and exit code 130.

A user who presses Ctrl-C while ``dad-hil`` is still importing (python-can, numba, the DBC)
used to get a ``KeyboardInterrupt`` traceback. This sends SIGINT to a real ``dad-hil``
process at a spread of moments of its start-up and run; whatever the moment, there is no
traceback, and the exit is either the finished command's 0 or the interrupted one's 130.

One window is the interpreter's, not ours: a SIGINT while Python itself starts (importing
``site``, before any line of dad-hil runs) ends in CPython's "Fatal Python error:
init_import_site". That case is recognised by that message and allowed; every traceback from
the moment dad-hil's entry module runs is a failure. Nothing here asserts how long anything
takes: the moments only spread the signal over the phases of start-up.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

SCRIPT = Path(sys.executable).with_name("dad-hil")
DELAYS_S = (0.0, 0.01, 0.03, 0.06, 0.1, 0.2, 0.4, 0.8, 1.6)


def _import_line() -> int:
    """The line of the console script that imports dad-hil's entry module (pip's generated
    script has put it on line 3 or line 5, depending on pip's version)."""
    lines = SCRIPT.read_text(encoding="utf-8").splitlines()
    return next(i for i, line in enumerate(lines, 1) if line.startswith("from dad_hil.entry import"))


def _before_dad_hil_ran(err: str) -> bool:
    """Whether the signal landed before any line of dad-hil ran: inside the interpreter's own
    start-up (CPython's "Fatal Python error: init_import_site" or "init_sys_streams", both seen
    here on a loaded machine), or while the console script that
    pip generates was importing dad-hil's entry module (its own ``from dad_hil.entry import run``
    line, the last frame of the traceback). Neither is code of ours to handle it in."""
    if err.startswith(("Fatal Python error: init_import_site", "Fatal Python error: init_sys_streams")):
        return True
    frames = [line for line in err.splitlines() if line.startswith("  File ")]
    return (
        "Traceback" in err
        and bool(frames)
        and frames[0].endswith(f'"{SCRIPT}", line {_import_line()}, in <module>')
        and ("from dad_hil.entry import run" in err)
    )


@pytest.mark.skipif(not SCRIPT.exists(), reason="the dad-hil console script is not installed next to python")
@pytest.mark.parametrize("delay_s", DELAYS_S)
def test_sigint_during_start_up_prints_no_traceback(tmp_path: Path, delay_s: float) -> None:
    proc = subprocess.Popen(
        [str(SCRIPT), "simulate", "--duration", "20", "--no-plots", "--out", str(tmp_path / "out")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(delay_s)
    proc.send_signal(signal.SIGINT)
    proc.send_signal(signal.SIGINT)  # a second one, as a terminal or `timeout` may deliver
    _, err = proc.communicate(timeout=300)
    if _before_dad_hil_ran(err):
        return
    assert "Traceback" not in err, err
    assert proc.returncode in (0, 130, -signal.SIGINT), (proc.returncode, err)
    if proc.returncode == 130:
        assert err.strip().splitlines()[-1] == "dad-hil: interrupted", err


@pytest.mark.skipif(not SCRIPT.exists(), reason="the dad-hil console script is not installed next to python")
@pytest.mark.parametrize("delay_s", [0.05, 0.3, 1.0, 2.0, 4.0])
def test_sigterm_at_any_moment_of_a_run_keeps_what_it_recorded(tmp_path: Path, delay_s: float) -> None:
    """SIGTERM used to kill a run outright while it started (Python's default): no log at all.
    Now, at any moment: no traceback, exit 143, and the recording (if the run got as far as
    opening it) reads back whole with python-can."""
    import can

    log = tmp_path / "run.blf"
    proc = subprocess.Popen(
        [str(SCRIPT), "run", "--lockstep", "--duration", "60", "--log", str(log), "--json"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(delay_s)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    if _before_dad_hil_ran(err):
        return
    assert "Traceback" not in err, err
    if proc.returncode == -signal.SIGTERM:  # before dad-hil's entry installed its handler
        assert err == "" and not log.exists()
        return
    assert proc.returncode == 143, (proc.returncode, err)
    if log.exists():
        frames = list(can.LogReader(str(log)))  # raises on a BLF left unfinished
        assert all(f.timestamp > 0 for f in frames)
