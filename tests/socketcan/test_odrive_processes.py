"""ODrive CAN Simple between two processes on vcan0: ``dad-hil emulate`` and ``dad-hil run`` with an odrive config.

The controller killed with SIGKILL mid-run: nobody feeds the axes' watchdogs any more, so each
emulated axis sets WATCHDOG_TIMER_EXPIRED and drops to IDLE with no current; the test sees it in
both axes' Heartbeats, then reads the errors as a new master would (Get_Motor_Error RTR) and
checks the emulator's own account. Modelled on ``test_cia402_processes.py``. Waits are bounded
(hang guards), never timing assertions.

The VM runs of 2026-12-21 passed once and failed once (output lost); on 2026-12-23 it passed twice,
once at a host load of 5. The axes' watchdog here is 3 s (see the test) and every assertion carries
both processes' stderr, so a failure says why.
"""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
from rig_processes import (
    CHANNEL,
    PROCESS_WAIT_S,
    DadHilProcess,
    FrameWatcher,
    dad_hil_process,
    frame_watcher,
    write_rig_config,
)

from dad_hil.wire import odrive as w
from dad_hil.wire.odrive import AxisState

pytestmark = pytest.mark.socketcan

LONG_RUN_S = 600.0
ODRIVE_DRIVES = [
    {"name": "drive1", "node_id": 0, "profile": "odrive"},
    {"name": "drive2", "node_id": 1, "profile": "odrive"},
]
TORQUE = {n: w.frame_id(n, w.SET_INPUT_TORQUE) for n in (0, 1)}
HEARTBEAT = {n: w.frame_id(n, w.HEARTBEAT) for n in (0, 1)}


def _heartbeats(frames: list[can.Message], n: int) -> list[w.Heartbeat]:
    return [
        w.Heartbeat.unpack(m.data) for m in frames if m.arbitration_id == HEARTBEAT[n] and len(m.data) == 8
    ]


@contextlib.contextmanager
def _session(
    cfg_path: Path, tmp: Path, watcher: FrameWatcher
) -> Iterator[tuple[DadHilProcess, DadHilProcess]]:
    """``emulate`` and a pre-started ``run``, the run let go once both axes beat."""
    emulate = ["emulate", "--bus", CHANNEL, "--lockstep", "--json", "--config", str(cfg_path)]
    run = [
        "run",
        "--bus",
        CHANNEL,
        "--lockstep",
        "--json",
        "--config",
        str(cfg_path),
        "--duration",
        f"{LONG_RUN_S:g}",
    ]
    with (
        dad_hil_process("emulator", emulate, tmp) as emu,
        dad_hil_process("controller", run, tmp, prestart=True) as ctl,
    ):
        watcher.wait_for(
            lambda fs: all(_heartbeats(fs, n) for n in (0, 1)),
            "both axes' heartbeats",
            2 * PROCESS_WAIT_S,
            [emu, ctl],
        )
        ctl.go()
        yield emu, ctl


def test_sigkilled_odrive_controller_trips_both_axis_watchdogs(
    tmp_path: Path, socketcan_timeout: float
) -> None:
    # Lockstep: the axes' watchdog runs on the wall clock (at least 0.5 s) and any frame feeds it. A
    # lockstep cycle of the live controller in the VM can pause for a second (9p, a loaded host), and
    # a trip then would end the run before the SIGKILL: 3 s keeps the trip for the kill alone.
    watchdog_s = 3.0
    cfg_path = tmp_path / "rig.yaml"
    write_rig_config(cfg_path, drives=ODRIVE_DRIVES, **{"firmware.watchdog_s": watchdog_s})

    def tripped(frames: list[can.Message]) -> bool:
        return all(
            any(hb.axis_error & 0x800 and hb.axis_state == AxisState.IDLE for hb in _heartbeats(frames, n))
            for n in (0, 1)
        )

    with frame_watcher() as watcher, _session(cfg_path, tmp_path, watcher) as (emu, ctl):
        watcher.wait_for(
            lambda fs: sum(m.arbitration_id == TORQUE[1] for m in fs) >= 20,
            "a run under way",
            PROCESS_WAIT_S,
            [emu, ctl],
        )
        ctl.send_signal(signal.SIGKILL)
        assert ctl.wait() == -signal.SIGKILL, (
            f"the controller ended before its SIGKILL\n{ctl.describe()}\n{emu.describe()}"
        )
        frames = watcher.wait_for(
            tripped, "WATCHDOG_TIMER_EXPIRED + IDLE from both axes", socketcan_timeout, [emu]
        )
        before = len(frames)
        for n in (0, 1):  # a new master reads the motor error: none, it was the watchdog
            watcher.bus.send(
                can.Message(
                    arbitration_id=w.frame_id(n, w.GET_MOTOR_ERROR),
                    is_remote_frame=True,
                    dlc=8,
                    is_extended_id=False,
                )
            )

        def answered(got: list[can.Message]) -> bool:
            ids = {m.arbitration_id for m in got[before:] if not m.is_remote_frame}
            return all(w.frame_id(n, w.GET_MOTOR_ERROR) in ids for n in (0, 1))

        frames = watcher.wait_for(answered, "Get_Motor_Error answers", socketcan_timeout, [emu])
        assert emu.stop(signal.SIGTERM) == 0, emu.describe()
    for m in frames[before:]:
        if w.split_id(m.arbitration_id)[1] == w.GET_MOTOR_ERROR and not m.is_remote_frame:
            assert w.unpack_u64(m.data) == 0
    emulator = emu.json()
    assert emulator["profile"] == "odrive"
    for d in ("drive1", "drive2"):
        assert emulator[d]["state"] == "IDLE" and emulator[d]["watchdog_trips"] == 1, (d, emulator[d])
        assert emulator[d]["axis_error"] == "WATCHDOG_TIMER_EXPIRED", (d, emulator[d])
