"""Faults on a real vcan0 against the two-process rig (``dad-hil emulate`` + ``dad-hil run``).

The README's Safety table says what the controller does for each fault class; the in-process
matrix (``tests/test_faults.py``) checks it for faults the emulator injects. These two come from
outside the rig, through the kernel's CAN stack, as they would on a wire:

1. a babbling node: ``cangen`` floods a high-priority id (0x001) at full rate (no gap) during a
   run. The table: foreign frames, counted and ignored. On vcan there is no arbitration, but the
   flood can overrun a process's socket receive buffer and the kernel then drops frames, SYNCs
   and FEEDBACK among them: that is a dropped-frame burst, whose rule is hold and count, and a
   safe stop once feedback is missing for ``realtime.stale_feedback_cycles`` cycles. So the run
   either completes (with exactly the undisturbed run's metrics when none of our frames was
   dropped: not one flood frame taken as data; within a few held cycles' effect when some were),
   or stops with one line (that one, or a drive's WATCHDOG fault when the dropped frames were its
   setpoints); either way its log reads back complete and both drives end off.
2. a dropped-frame burst: the emulator process is stopped (SIGSTOP) mid-run, so no FEEDBACK comes.
   The controller stops after ``stale_feedback_cycles`` cycles with one line naming the drive, its
   log is complete, and once the emulator runs again (SIGCONT) it reads the zero setpoints and the
   DISABLE that were sent meanwhile: both drives end off, at zero current.

Lockstep at 100 Hz as in ``test_two_processes.py`` (docs/design.md §6: the VM is 10-50x slower).
"""

from __future__ import annotations

import signal
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import pytest
from rig_processes import (
    CHANNEL,
    PROCESS_WAIT_S,
    DadHilProcess,
    frame_watcher,
    rig_session,
    run_args,
    setpoints_seen,
    write_rig_config,
)

from dad_hil.loop.run import run_rig
from dad_hil.results.metrics import METRIC_KEYS
from dad_hil.wire.protocol import Protocol

pytestmark = pytest.mark.socketcan

RUN_S = 2.0
"""Rig seconds of the babble run (200 cycles at 100 Hz)."""
LONG_RUN_S = 600.0
"""--duration of the run the test stops by stopping the emulator: never reached."""
BABBLE_FRAMES = 3000
"""Frames of the flood: bounded, so the test ends by itself; far more than a socket buffer holds."""
STALE_CYCLES = 5
"""Both tests' ``realtime.stale_feedback_cycles``: lockstep waits ``startup_timeout_s`` for each
cycle's feedback, so a run that lost its frames stops within 5 cycles of 5 s, not 50 of 30 s."""
FAST_STOP = {"realtime.stale_feedback_cycles": STALE_CYCLES, "realtime.startup_timeout_s": 5.0}


def _with_log(cfg_path: Path, duration: float, log: Path) -> list[str]:
    """The run's arguments, recording to ``log`` and its output beside it (no figures)."""
    return run_args(cfg_path, duration, "--log", str(log), "--no-plots", "--out", str(log.parent / "out"))


def _log_is_complete(log: Path, loop: dict[str, Any]) -> None:
    """The controller's recording holds every frame its link sent and received."""
    with can.LogReader(str(log)) as reader:
        frames = sum(1 for _ in reader)
    assert frames == loop["frames_sent"] + loop["frames_received"] > 0


def _one_error_line(proc: DadHilProcess) -> str:
    lines = [line for line in proc.stderr().splitlines() if line.strip()]
    assert "Traceback" not in proc.stderr(), proc.describe()
    errors = [line for line in lines if line.startswith("dad-hil: error: ")]
    assert len(errors) == 1, proc.describe()
    return errors[0]


def _drives_off(emulator: dict[str, Any]) -> None:
    for d in emulator["drives"]:
        assert d["state"] != "ENABLED" and d["applied_current_a"] == 0.0, d


def _ours_lost_at_the_emulator(loop: dict[str, Any], emulator: dict[str, Any]) -> int:
    """How many of the controller's frames the emulator never handled (its socket's receive
    buffer overflowed): the controller sends only SYNCs, COMMANDs and SETPOINTs, and an emulator
    that heard them all counted exactly as many (an undisturbed 200-cycle run: 610 and 610)."""
    heard = emulator["syncs"] + emulator["commands"] + emulator["setpoints"]
    assert heard <= loop["frames_sent"], (heard, loop["frames_sent"])
    return int(loop["frames_sent"] - heard)


def test_a_babbling_node_at_full_rate_is_ignored_or_a_safe_stop(
    tmp_path: Path, can_tool: Callable[[str], str]
) -> None:
    cangen = can_tool("cangen")
    cfg_path = tmp_path / "rig.yaml"
    cfg = write_rig_config(cfg_path, **FAST_STOP)
    proto = Protocol.from_config(cfg)
    assert proto.kind_of(0x001) is None  # the premise: 0x001 is no frame of ours
    _, reference = run_rig(cfg, lockstep=True, duration=RUN_S)
    log = tmp_path / "run.log"
    flood = [cangen, CHANNEL, "-I", "001", "-L", "8", "-D", "i", "-g", "0", "-n", str(BABBLE_FRAMES)]
    with (
        frame_watcher() as watcher,
        rig_session(cfg_path, tmp_path, watcher, proto, _with_log(cfg_path, RUN_S, log)) as (emu, ctl),
    ):
        watcher.wait_for(setpoints_seen(proto, 2), "the first SETPOINTs", PROCESS_WAIT_S, [emu, ctl])
        subprocess.run(flood, check=True, timeout=PROCESS_WAIT_S, stdin=subprocess.DEVNULL)
        rc = ctl.wait()
        assert emu.running, f"the emulator died\n{emu.describe()}"
        assert emu.stop(signal.SIGTERM) == 0, emu.describe()
        report, emulator = ctl.json(), emu.json()
    loop = report["loop"]
    _log_is_complete(log, loop)
    assert 0 < loop["foreign_frames"] <= BABBLE_FRAMES
    assert 0 < emulator["foreign_frames"] <= BABBLE_FRAMES
    lost = _ours_lost_at_the_emulator(loop, emulator)
    print(
        f"babble: controller counted {loop['foreign_frames']}, emulator {emulator['foreign_frames']}"
        f" of {BABBLE_FRAMES}; run {loop['stop_reason']}, missed {loop['missed_feedback']},"
        f" controller frames lost at the emulator {lost}"
    )
    if rc == 0:
        assert loop["stop_reason"] == "completed"
        missed = sum(loop["missed_feedback"].values()) + lost
        if missed == 0:
            # Lockstep with every frame of ours through, both ways: not one flood frame was
            # taken as data, so the run is the undisturbed one to the last bit.
            for key in METRIC_KEYS:
                want = reference[key]
                assert report[key] == (
                    pytest.approx(want, rel=1e-9, abs=1e-12) if isinstance(want, float) else want
                )
        else:
            # The kernel dropped some of our frames (a full receive buffer): a FEEDBACK lost on
            # the controller's side was held and counted (the run completed, so never the stale
            # limit in a row); a SETPOINT lost on the emulator's side left that drive at its last
            # current for a cycle (seen in CI: missed feedback 0, a metric 0.76 % off). The run stayed
            # the same run within the effect of a few held cycles (seen in CI: one held cycle,
            # 5e-4 relative on the IAE). A few: under 5 % of the run's 200 cycles.
            assert missed < 0.05 * RUN_S * 100, loop
            for key in ("iae", "ise"):
                assert report[key] == pytest.approx(reference[key], rel=0.05), key
    else:
        # Frames dropped by a full socket buffer, a safe stop either way: the controller's
        # dropped-burst rule (feedback missing for the stale limit), or the drive's own watchdog
        # when it was its SETPOINTs the kernel dropped (seen in the VM at load ~10: "drive1
        # (node 1) reported fault WATCHDOG at cycle 5").
        assert rc == 1, ctl.describe()
        line = _one_error_line(ctl)
        assert "no fresh feedback from" in line or "reported fault WATCHDOG" in line, line
        _drives_off(emulator)


def test_a_stopped_emulator_is_a_dropped_burst_and_a_safe_stop(tmp_path: Path) -> None:
    cfg_path = tmp_path / "rig.yaml"
    cfg = write_rig_config(cfg_path, **FAST_STOP)
    proto = Protocol.from_config(cfg)
    log = tmp_path / "run.log"
    with (
        frame_watcher() as watcher,
        rig_session(cfg_path, tmp_path, watcher, proto, _with_log(cfg_path, LONG_RUN_S, log)) as (emu, ctl),
    ):
        watcher.wait_for(setpoints_seen(proto, 20), "a run under way", PROCESS_WAIT_S, [emu, ctl])
        emu.send_signal(signal.SIGSTOP)
        try:
            rc = ctl.wait()
        finally:
            emu.send_signal(signal.SIGCONT)
        assert rc == 1, ctl.describe()
        line = _one_error_line(ctl)
        assert "no fresh feedback from drive1 (node 1)" in line
        assert f"for {STALE_CYCLES} cycles (limit {STALE_CYCLES})" in line
        report = ctl.json()
        assert emu.running, f"the emulator died\n{emu.describe()}"
        assert emu.stop(signal.SIGTERM) == 0, emu.describe()
        emulator = emu.json()
    loop = report["loop"]
    assert loop["stop_reason"] == "safety stop"
    _log_is_complete(log, loop)
    # Back from SIGSTOP, the emulator read what was sent meanwhile: zero setpoints, DISABLE.
    _drives_off(emulator)
