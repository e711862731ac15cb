"""What ``dad-hil run`` (and the other writing commands) tell the user: the start banner, progress
lines off a terminal, scheduled vs executed cycles, the drives' shutdown as the bus answered it,
and the one line of what was written where. Real runs against the embedded emulator."""

from __future__ import annotations

import io
import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from dad_hil import cli
from dad_hil.config import Config
from dad_hil.loop.drives import ZEROED_AND_DISABLED, shutdown_outcome
from dad_hil.loop.run import run_rig
from dad_hil.loop.status import ProgressLines
from dad_hil.wire.protocol import DriveState

COMPILE_LINE = "dad-hil: compiling numeric kernels"  # dad_hil.jit's first-compile notice


def test_run_says_what_it_starts_how_it_ran_how_it_stopped_and_what_it_wrote(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, log = tmp_path / "out", tmp_path / "rec" / "run.blf"
    log.parent.mkdir()
    argv = ["run", "--lockstep", "--duration", "0.3", "--out", str(out), "--log", str(log), "--no-plots"]
    assert cli.main(argv) == 0
    cap = capsys.readouterr()
    banner = cap.err.splitlines()[0]
    assert banner == (
        "dad-hil run: bus embedded emulator (in-process virtual bus); drives drive1=node 1, drive2=node 2"
        f" (native); 1000 Hz for 0.3 s (lockstep); allocation dad-constant; log {log}; out {out}"
    )
    lines = cap.out.splitlines()
    loop = next(line for line in lines if line.startswith("loop: "))
    assert loop.startswith("loop: 300 of 300 scheduled cycles executed, 0 slots skipped (completed)")
    assert "shutdown (completed): both drives zeroed and disabled (drive1, drive2)" in lines
    wrote = lines[-1]
    assert wrote.startswith("wrote 3 files (") and wrote.endswith(
        f"{out / 'run.npz'}, {out / 'run.metrics.json'}, {log}"
    )


def test_run_json_keeps_stdout_json_and_reports_the_shutdown_in_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["run", "--lockstep", "--duration", "0.1", "--json"]) == 0
    cap = capsys.readouterr()
    report = json.loads(cap.out)
    assert report["loop"]["shutdown"] == {"drive1": ZEROED_AND_DISABLED, "drive2": ZEROED_AND_DISABLED}
    assert cap.err == ""  # nothing needs attention: no banner, no wrote-line for nothing written


def test_a_drive_in_fault_is_reported_as_such_at_shutdown(capsys: pytest.CaptureFixture[str]) -> None:
    argv = [
        "run",
        "--lockstep",
        "--duration",
        "0.5",
        "--fault",
        "overcurrent:drive=drive2,duration_cycles=50",
    ]
    assert cli.main(argv) == 1
    lines = capsys.readouterr().out.splitlines()
    assert "shutdown (safety stop): drive1 zeroed and disabled; drive2 in FAULT (output off)" in lines
    assert cli.main([*argv, "--json"]) == 1  # under --json too, on stderr: it needs a look
    err = capsys.readouterr().err.splitlines()
    assert "dad-hil: shutdown (safety stop): drive1 zeroed and disabled; drive2 in FAULT (output off)" in err


def test_a_drive_that_does_not_answer_is_not_claimed_disabled(capsys: pytest.CaptureFixture[str]) -> None:
    # The emulator's transmit side hangs: the zero and DISABLE go out, no STATUS comes back.
    argv = ["run", "--lockstep", "--duration", "0.5", "--fault", "stall:duration_cycles=400"]
    assert cli.main(argv) == 1
    shutdown = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("shutdown"))
    assert shutdown == (
        "shutdown (safety stop): drive1 zero and DISABLE sent, no answer; drive2 zero and DISABLE sent, no answer"
    )


def test_shutdown_outcome_words() -> None:
    assert shutdown_outcome(None, DriveState.DISABLED) == ZEROED_AND_DISABLED
    assert shutdown_outcome("CanOperationError: down", None) == "not reached: CanOperationError: down"
    assert shutdown_outcome(None, DriveState.ENABLED) == "still ENABLED after DISABLE"
    assert shutdown_outcome(None, None) == "zero and DISABLE sent, no answer"


def test_progress_lines_are_whole_lines_with_the_schedule(default_cfg: Config) -> None:
    stream = io.StringIO()
    outcome = run_rig(default_cfg, lockstep=True, duration=0.3, status=ProgressLines(stream, every_s=0.0))
    lines = stream.getvalue().splitlines()
    assert lines and all(line.startswith("run: t=") for line in lines)
    assert "scheduled cycles executed, 0 slots skipped, lateness p99" in lines[-1]
    assert outcome.result.stats.cycles == 300


SCRIPT = Path(sys.executable).with_name("dad-hil")


@pytest.mark.skipif(not SCRIPT.exists(), reason="the dad-hil console script is not installed next to python")
def test_ctrl_c_on_a_piped_run_shows_progress_then_says_the_drives_were_zeroed(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [str(SCRIPT), "run", "--lockstep", "--duration", "600", "--no-plots"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stderr is not None
    seen = [proc.stderr.readline()]
    while not seen[-1].startswith("run: t=") and seen[-1]:  # the first progress line (stderr is a pipe)
        seen.append(proc.stderr.readline())
    # A kernel missing from the cache (whatever ran before) adds the one compile notice: not the subject.
    seen = [line for line in seen if not line.startswith(COMPILE_LINE)]
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=300)
    assert seen[0].startswith("dad-hil run: bus embedded emulator"), seen
    assert seen[-1].startswith("run: t=") and "scheduled cycles executed" in seen[-1], (seen, err)
    assert proc.returncode == 130, err
    assert (
        "shutdown (stopped by SIGINT): both drives zeroed and disabled (drive1, drive2)" in out.splitlines()
    )
    assert out.splitlines()[-1] == "wrote nothing"


def test_simulate_json_says_on_stderr_what_it_wrote(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sim"
    assert cli.main(["simulate", "--duration", "0.05", "--no-plots", "--json", "--out", str(out)]) == 0
    cap = capsys.readouterr()
    json.loads(cap.out)  # stdout stays JSON only
    assert cap.err.splitlines()[-1].startswith(f"dad-hil: wrote 2 files to {out} (")
    assert cap.err.splitlines()[-1].endswith("): dad-constant.npz, dad-constant.metrics.json")


def test_missed_feedback_reads_by_drive_and_stays_a_dict_under_json(
    capsys: pytest.CaptureFixture[str],
) -> None:
    # One FEEDBACK of drive1 dropped (the embedded emulator's fault): held, counted, reported.
    argv = ["run", "--lockstep", "--duration", "0.2", "--fault", "drop-feedback"]
    assert cli.main(argv) == 0
    lines = capsys.readouterr().out.splitlines()
    assert any(line.startswith("      missed feedback drive1 1, drive2 0, stale 0,") for line in lines), lines
    assert cli.main([*argv, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["loop"]["missed_feedback"] == {"drive1": 1, "drive2": 0}
