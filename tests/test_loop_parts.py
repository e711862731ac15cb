"""The pieces around the control loop: the series schema, the status observer, the OS switches,
recording through the Link into a real log file, and the library run function."""

from __future__ import annotations

import gc
import io
import os
import sys
from collections.abc import Callable
from pathlib import Path

import can
import numpy as np
import pytest

from dad_hil import series
from dad_hil.config import Config
from dad_hil.loop.controller import LoopStats
from dad_hil.loop.ostune import SHARED_GIL_SWITCH_INTERVAL_S, os_switches
from dad_hil.loop.recording import Recorder
from dad_hil.loop.run import RunOutcome, run_rig
from dad_hil.loop.status import StatusLine
from dad_hil.transport.link import Link
from dad_hil.wire.protocol import DriveState, MessageKind, Protocol
from firmware_model.physics import TRUTH_SIGNALS

# --- the series schema ----------------------------------------------------------------------------


def test_every_row_constant_names_its_row_in_the_record_it_indexes() -> None:
    measured = {"T": "t", "THETA": "theta", "I1_CMD": "i1_cmd", "MOTOR2_COUNTS": "motor2_counts"}
    for const, name in measured.items():
        row = getattr(series, const)
        assert series.SIM_SIGNALS[row] == series.LOOP_SIGNALS[row] == name
    assert series.SIM_SIGNALS[series.TRUE_THETA] == "true_theta"
    assert series.SIM_SIGNALS[series.TRUE_PEAK_MESH] == "true_peak_mesh_tau"
    assert series.LOOP_SIGNALS[series.SYNC_S] == "sync_s"
    assert series.SIM_SIGNALS[len(series.MEASURED) :] == TRUTH_SIGNALS


def test_as_series_names_the_rows_without_copying() -> None:
    rec = np.arange(len(series.LOOP_SIGNALS) * 3, dtype=float).reshape(len(series.LOOP_SIGNALS), 3)
    named = series.as_series(rec, series.LOOP_SIGNALS)
    assert list(named) == list(series.LOOP_SIGNALS)
    assert np.shares_memory(named["lateness_s"], rec)
    np.testing.assert_array_equal(named["lateness_s"], rec[series.LATENESS_S])
    with pytest.raises(ValueError, match="rows"):
        series.as_series(rec, series.SIM_SIGNALS)


# --- the status observer --------------------------------------------------------------------------


def test_status_line_shows_the_cycle_and_the_counters() -> None:
    rec = np.full((len(series.LOOP_SIGNALS), 10), np.nan)
    k = 4
    rec[series.T, k] = 0.004
    rec[series.THETA, k] = 0.0123
    rec[series.ERROR, k] = -0.5
    rec[series.I1_CMD, k], rec[series.I2_CMD, k] = 1.25, -0.75
    rec[series.LATENESS_S, : k + 1] = 0.002  # 2 ms late every cycle
    stats = LoopStats(overruns=3, error_frames=7, missed_feedback={"drive1": 1, "drive2": 2})
    out = io.StringIO()
    line = StatusLine(out, interval_s=0.5)
    line.update(rec, k, stats)
    text = out.getvalue()
    assert text.startswith("\r")
    assert "t=   0.00s θ=+0.0123 e=-0.5000 rad i=(+1.250,-0.750) A" in text
    assert "late p99=2.00 ms overruns=3 missed=3 errfr=7" in text
    line.close()
    assert out.getvalue().endswith("\n") and line.interval_s == 0.5


def test_a_run_reports_to_its_status_observer(default_cfg: Config) -> None:
    out = io.StringIO()
    result, _ = run_rig(default_cfg, lockstep=True, duration=0.05, status=StatusLine(out, interval_s=0.0))
    assert result.error is None, result.error
    lines = out.getvalue().split("\r")[1:]
    assert len(lines) == result.stats.cycles == 50, "interval 0: one update per cycle"
    assert lines[-1].startswith(f"t={result.series['t'][-1]:7.2f}s") and lines[-1].endswith("\n")


# --- the OS switches ------------------------------------------------------------------------------


def test_os_switches_warn_about_what_they_cannot_apply_and_undo_the_rest(
    cfg_with: Callable[..., Config],
) -> None:
    cpus = os.sched_getaffinity(0)
    before = (gc.isenabled(), sys.getswitchinterval(), os.sched_getscheduler(0))
    cfg = cfg_with(**{"realtime.cpu": 4095, "realtime.gc_freeze": True})  # no such CPU here
    with os_switches(cfg.realtime, share_gil=True) as notes:
        assert notes == [f"CPU pinning to 4095 not applied ({_einval()})"]
        assert not gc.isenabled()
        assert sys.getswitchinterval() == pytest.approx(SHARED_GIL_SWITCH_INTERVAL_S)
        assert os.sched_getaffinity(0) == cpus
    assert (gc.isenabled(), sys.getswitchinterval(), os.sched_getscheduler(0)) == before


def test_os_switches_pin_to_a_cpu_and_give_it_back(cfg_with: Callable[..., Config]) -> None:
    cpus = os.sched_getaffinity(0)
    cpu = min(cpus)
    with os_switches(cfg_with(**{"realtime.cpu": cpu, "realtime.gc_freeze": False}).realtime) as notes:
        assert notes == []
        assert os.sched_getaffinity(0) == {cpu}
        assert gc.isenabled()
    assert os.sched_getaffinity(0) == cpus


def test_sched_fifo_is_applied_or_named_in_a_note_and_always_undone(cfg_with: Callable[..., Config]) -> None:
    """Unprivileged, SCHED_FIFO is refused with a note; with CAP_SYS_NICE (root in a container) it
    applies. Either way the scheduler is the old one afterwards."""
    policy = os.sched_getscheduler(0)
    with os_switches(cfg_with(**{"realtime.sched_fifo_priority": 1}).realtime) as notes:
        applied = os.sched_getscheduler(0) == os.SCHED_FIFO
        if applied:
            assert notes == []
        else:
            assert len(notes) == 1 and notes[0].startswith("SCHED_FIFO priority 1 not applied (")
            assert notes[0].endswith("; running normal")
    assert os.sched_getscheduler(0) == policy


def _einval() -> str:
    try:
        os.sched_setaffinity(0, {4095})
    except OSError as exc:
        return str(exc)
    raise AssertionError("CPU 4095 exists here")  # pragma: no cover


# --- recording through the Link -------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".blf", ".log"])
def test_the_link_records_what_it_sends_and_receives_into_a_log_python_can_reads(
    default_cfg: Config, channel: str, tmp_path: Path, suffix: str
) -> None:
    proto = Protocol.from_config(default_cfg)
    path = tmp_path / f"link{suffix}"
    ours = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    peer = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        with Recorder(path) as recorder:
            link = Link(ours, recorder=recorder, stamp=True)
            assert link.send(proto.sync(7))
            assert link.send(proto.setpoint(1, 0.5, 7))
            peer.send(proto.feedback(1, 100, 200, 0.25, 7, DriveState.ENABLED))
            assert link.recv(1.0) is not None
            assert peer.recv(1.0) is not None and peer.recv(1.0) is not None
    finally:
        ours.shutdown()
        peer.shutdown()
    frames = list(can.LogReader(str(path)))
    parsed = [proto.parse(m) for m in frames]
    assert [type(p).__name__ for p in parsed] == ["SyncFrame", "SetpointFrame", "FeedbackFrame"]
    assert parsed[0].counter == 7
    assert parsed[1].node == 1 and parsed[1].current_a == pytest.approx(0.5, abs=proto.current_lsb_a)
    assert (parsed[2].load_counts, parsed[2].motor_counts) == (100, 200)
    assert all(frames[i].timestamp <= frames[i + 1].timestamp for i in range(2)), "in time order"


# --- the library run function ---------------------------------------------------------------------


def test_run_rig_returns_the_result_and_the_report(default_cfg: Config, tmp_path: Path) -> None:
    log = tmp_path / "run.log"
    outcome = run_rig(default_cfg, lockstep=True, duration=0.1, log=str(log), allocation="single")
    assert isinstance(outcome, RunOutcome)
    result, report = outcome
    assert result is outcome.result and report is outcome.report
    assert result.error is None and result.stats.cycles == 100
    assert report["allocation"] == "single" and report["loop"]["log"] == str(log)
    assert report["truth"]["available"] and "true_theta" in result.series
    assert report["emulator"]["lockstep"] is True
    sync_id = Protocol.from_config(default_cfg).frame_id(MessageKind.SYNC)
    syncs = [m for m in can.LogReader(str(log)) if m.arbitration_id == sync_id]
    assert len(syncs) == 100


def test_the_recorder_waits_for_a_slow_writer_that_makes_progress(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A writer slower in all than the stall bound, but never idle that long, finishes its file:
    the end of a run waits for progress, not for a fixed time (MF4 on a loaded machine)."""
    import time

    from dad_hil.loop import recording

    monkeypatch.setattr(recording, "STALL_S", 0.2)
    path = tmp_path / "slow.log"
    rec = Recorder(path)
    real = rec._writer.on_message_received

    def slow(msg: can.Message) -> None:  # the real writer, 10 ms a frame
        time.sleep(0.01)
        real(msg)

    rec._writer.on_message_received = slow
    frames = [can.Message(arbitration_id=0x100 + i, data=bytes([i]), is_extended_id=False) for i in range(60)]
    for msg in frames:
        rec(msg)
    rec.close()  # 0.6 s of writing, 3x the stall bound
    with can.LogReader(str(path)) as reader:
        assert [m.arbitration_id for m in reader] == [m.arbitration_id for m in frames]
