"""The emulator and the controller as two processes on a real vcan0 (the issue's must-show tests).

``dad-hil emulate --bus vcan0 --lockstep`` stands in for the rig and ``dad-hil run --bus vcan0`` controls
it, each in its own process, every frame through the kernel's CAN stack; the tests also talk to vcan0
themselves (a test-side socket, ``candump``, ``cansend``, ``ip``/``tc``). No mocks. What they show:

1. the two-process lockstep run gives the same metrics and series as the in-process lockstep run;
2. ``candump -L`` records the run and every frame in it decodes with cantools and our DBC;
3. malformed frames of our ids and foreign frames injected with ``cansend`` are counted, not fatal;
4. a controller killed with SIGKILL leaves the drives cut by their own watchdog (FAULT/WATCHDOG);
5. ``ip link set vcan0 down`` stops the controller with one clear line, and its log reads back;
6. ENOBUFS (a tx queue that refuses frames) is retried and counted, never an unhandled exception.

Waits are on what is on the wire (the emulator's boot STATUS, SETPOINT frames) and are bounded only as
hang guards; nothing asserts how fast anything is. Everything runs in lockstep at 100 Hz with short
runs, because under the VM's software emulation Python is 10-50x slower (docs/design.md §6).
"""

from __future__ import annotations

import contextlib
import errno
import functools
import re
import shutil
import signal
import subprocess
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
import pytest
import yaml
from rig_processes import (
    CHANNEL,
    PROCESS_WAIT_S,
    DadHilProcess,
    FrameWatcher,
    LinkControl,
    boot_status_seen,
    dad_hil_process,
    emulate_args,
    frame_watcher,
    rig_session,
    run_args,
    setpoints_seen,
    write_rig_config,
)

from dad_hil.config import parse_config
from dad_hil.loop.run import run_rig
from dad_hil.results.metrics import MEASURED_SIGNALS, METRIC_KEYS
from dad_hil.wire.protocol import (
    DriveState,
    FaultCode,
    FeedbackFrame,
    MessageKind,
    Protocol,
    ProtocolError,
    StatusFrame,
)

pytestmark = pytest.mark.socketcan

RUN_S = 2.0
"""Rig seconds of the compared runs: 200 cycles at 100 Hz, a few seconds of wall time in the VM."""
LONG_RUN_S = 600.0
"""--duration of runs that a test ends itself (kill, link down): never reached."""
UNDER_WAY_SETPOINTS = 20
"""SETPOINT frames on the wire before a test disturbs a run: ten cycles, past the start-up."""

# Series columns that lockstep makes deterministic (timing columns are not).
DETERMINISTIC_SERIES = (
    *MEASURED_SIGNALS,
    "feedback_ok",
)


@functools.cache
def _lockstep_reference(cfg_yaml: str, duration: float) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The in-process lockstep run of a config (embedded emulator on a virtual bus): report, series.

    Cached by the config's text, so the tests that compare against the same rig pay for it once.
    """
    cfg = parse_config(yaml.safe_load(cfg_yaml), source="reference")
    result, report = run_rig(cfg, lockstep=True, duration=duration)
    assert result.error is None, f"reference run failed: {result.error}"
    return report, result.series


def _assert_metrics_equal(got: dict[str, Any], want: dict[str, Any]) -> None:
    """Every metric of ``want`` in ``got``: counts, flags and None exactly, floats to rounding."""
    for key in METRIC_KEYS:
        assert key in got, f"metric {key} missing from the run's JSON"
        w = want[key]
        if w is None or isinstance(w, bool | int):
            assert got[key] == w, f"{key}: {got[key]!r} != {w!r}"
        else:
            assert got[key] == pytest.approx(w, rel=1e-9, abs=1e-12), key


def _stderr_lines(proc: DadHilProcess) -> list[str]:
    return [line for line in proc.stderr().splitlines() if line.strip()]


REPORT_LINES = ("dad-hil: shutdown ", "dad-hil: wrote ")
"""stderr lines a run prints beside its error under --json: what became of the drives when it did
not end cleanly, and where its files went."""


def _one_clear_error_line(proc: DadHilProcess) -> str:
    """The process's stderr is one ``dad-hil: error: ...`` line (no traceback) besides the run's
    report lines (:data:`REPORT_LINES`); return it."""
    lines = _stderr_lines(proc)
    assert "Traceback" not in proc.stderr(), proc.describe()
    errors = [line for line in lines if not line.startswith(REPORT_LINES)]
    assert len(errors) == 1, f"want one error line on stderr\n{proc.describe()}"
    assert errors[0].startswith("dad-hil: error: "), proc.describe()
    return errors[0]


def _shutdown_line(proc: DadHilProcess) -> str:
    """The run's one ``dad-hil: shutdown ...`` line on stderr (an unclean shutdown)."""
    (line,) = [line for line in _stderr_lines(proc) if line.startswith("dad-hil: shutdown ")]
    return line


def _decoded(proto: Protocol, frames: Sequence[can.Message]) -> list[Any]:
    """Each frame decoded with our protocol, or None (foreign or malformed), index for index."""
    out: list[Any] = []
    for msg in frames:
        try:
            out.append(proto.parse(msg))
        except ProtocolError:
            out.append(None)
    return out


def _key(msg: can.Message) -> tuple[int, bool, bool, bytes]:
    return (msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, bytes(msg.data or b""))


# --- 1 and 2: one clean run, recorded by candump ----------------------------------------------------


@dataclass
class CleanRun:
    """What the clean two-process run left behind."""

    proto: Protocol
    controller: dict[str, Any]
    controller_series: dict[str, np.ndarray]
    emulator: dict[str, Any]
    reference: dict[str, Any]
    reference_series: dict[str, np.ndarray]
    candump_log: Path


@contextlib.contextmanager
def _candump(path: Path) -> Iterator[subprocess.Popen[bytes]]:
    """``candump -L vcan0 > path`` for the block; stopped with SIGINT so it flushes its file."""
    tool = shutil.which("candump")
    if tool is None:
        pytest.skip("candump not found (apt-get install can-utils)")
    with path.open("wb") as out:
        proc = subprocess.Popen([tool, "-L", CHANNEL], stdout=out, stdin=subprocess.DEVNULL)
    try:
        yield proc
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=PROCESS_WAIT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory: pytest.TempPathFactory) -> CleanRun:
    """candump, then ``dad-hil emulate --lockstep``, then ``dad-hil run --lockstep --json`` to the end.

    The in-process reference run is computed while the emulator process starts (its start is the
    slow part in the VM). candump starts first and records the whole session, boot STATUS included.
    """
    tmp = tmp_path_factory.mktemp("clean-run")
    cfg_path = tmp / "rig.yaml"
    cfg = write_rig_config(cfg_path)
    cfg_yaml = cfg_path.read_text(encoding="utf-8")
    proto = Protocol.from_config(cfg)
    candump_log = tmp / "candump.log"
    out = tmp / "out"
    with contextlib.ExitStack() as stack:
        watcher = stack.enter_context(frame_watcher())
        stack.enter_context(_candump(candump_log))
        emu = stack.enter_context(dad_hil_process("emulator", emulate_args(cfg_path), tmp))
        reference, reference_series = _lockstep_reference(cfg_yaml, RUN_S)
        watcher.wait_for(boot_status_seen(proto), "boot STATUS from the emulator", PROCESS_WAIT_S, [emu])
        ctl = stack.enter_context(
            dad_hil_process("controller", run_args(cfg_path, RUN_S, "--out", str(out), "--no-plots"), tmp)
        )
        assert ctl.wait() == 0, ctl.describe()
        assert emu.running, f"the emulator must outlive the controller\n{emu.describe()}"
        assert emu.stop(signal.SIGTERM) == 0, emu.describe()
        controller, emulator = ctl.json(), emu.json()
    with np.load(out / "run.npz") as npz:
        series = {name: npz[name] for name in npz.files}
    return CleanRun(proto, controller, series, emulator, reference, reference_series, candump_log)


def test_two_process_lockstep_run_equals_the_in_process_run(clean_run: CleanRun) -> None:
    """Over vcan0 between two processes, lockstep gives exactly the in-process lockstep run.

    Same metrics (counts exactly, floats to rounding) and the same series point by point: the kernel
    bus, the process boundary and the real socket timing change nothing in a lockstep run.
    """
    got, want = clean_run.controller, clean_run.reference
    loop = got["loop"]
    assert loop["stop_reason"] == "completed" and loop["error"] is None, loop
    assert loop["bus"] == f"interface socketcan channel {CHANNEL}"
    assert loop["cycles"] == want["loop"]["cycles"] == round(RUN_S / 0.01)
    assert loop["missed_feedback"] == {"drive1": 0, "drive2": 0}
    for counter in ("stale_feedback", "error_frames", "malformed_frames", "foreign_frames", "tx_failures"):
        assert loop[counter] == 0, (counter, loop[counter])
    _assert_metrics_equal(got, want)
    for name in DETERMINISTIC_SERIES:
        np.testing.assert_array_equal(
            clean_run.controller_series[name], clean_run.reference_series[name], err_msg=name
        )
    emu = clean_run.emulator
    assert emu["interface"] == "socketcan" and emu["channel"] == CHANNEL
    assert emu["syncs"] == loop["cycles"]
    assert emu["sessions"] == 1
    for counter in ("malformed_frames", "foreign_frames", "tx_errors", "recv_errors", "wall_watchdog_trips"):
        assert emu[counter] == 0, (counter, emu[counter])


def test_candump_recording_of_the_run_decodes_with_the_dbc(clean_run: CleanRun) -> None:
    """Every frame candump saw on the clean vcan0 is ours and decodes with cantools and the DBC.

    And it is the run: the emulator's boot STATUS first, one SYNC per cycle with consecutive counters,
    both drives' FEEDBACK answering each SYNC's counter while ENABLED, ENABLE then DISABLE per drive.
    """
    db = cantools.database.load_file(str(clean_run.proto.dbc_path))
    assert isinstance(db, cantools.database.can.Database)
    with can.LogReader(clean_run.candump_log) as reader:
        # In candump's file a frame can come after one it caused: the kernel delivers a frame to
        # each socket in turn, and a vCPU paused between the receiver's socket and candump's lets
        # the receiver's answer reach candump first. The timestamp is the one the frame got on
        # entering the stack, before any socket had it, so ordering by it restores the causal order.
        frames = sorted(reader, key=lambda m: m.timestamp)
    assert frames, "candump recorded nothing"
    cycles = clean_run.controller["loop"]["cycles"]
    names: list[str] = []
    decoded: list[dict[str, Any]] = []
    for i, msg in enumerate(frames):
        where = f"frame {i} {msg}"
        assert not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd), where
        try:
            m = db.get_message_by_frame_id(msg.arbitration_id)
        except KeyError:
            pytest.fail(f"foreign frame on the clean vcan0: {where}")
        assert msg.dlc == m.length, where
        values = m.decode(bytes(msg.data), decode_choices=False, scaling=True)
        assert isinstance(values, dict), where
        decoded.append(values)
        names.append(m.name)
    assert set(names[:2]) == {"STATUS_DRIVE1", "STATUS_DRIVE2"}, "candump missed the emulator's boot"
    sync_counters = [int(d["counter"]) for n, d in zip(names, decoded, strict=True) if n == "SYNC"]
    assert sync_counters == [k % 256 for k in range(cycles)]
    last_sync: int | None = None
    answered = {"FEEDBACK_DRIVE1": 0, "FEEDBACK_DRIVE2": 0}
    for i, (name, d) in enumerate(zip(names, decoded, strict=True)):
        if name == "SYNC":
            last_sync = int(d["counter"])
        elif name in answered:
            # The neighbourhood with candump's timestamps, so a failure says late, early or duplicate.
            around = "\n".join(
                f"{j}: {frames[j].timestamp:.6f} {names[j]} {decoded[j]}"
                for j in range(max(0, i - 6), min(len(frames), i + 4))
            )
            assert last_sync is not None and d["cycle"] == last_sync % 16, f"{name} {d}\n{around}"
            assert d["state"] == DriveState.ENABLED, (name, d)
            answered[name] += 1
    assert answered == {"FEEDBACK_DRIVE1": cycles, "FEEDBACK_DRIVE2": cycles}
    for node in (1, 2):
        commands = [
            int(d["command"])
            for n, d in zip(names, decoded, strict=True)
            if n == f"DRIVE_COMMAND_DRIVE{node}"
        ]
        assert commands == [1, 2], f"drive{node}: want ENABLE, DISABLE; got {commands}"


# --- 3: injected malformed and foreign frames ----------------------------------------------------------

# (cansend frame, what it is). The counts below are checked against our protocol first.
MALFORMED_OURS = (
    ("202#01", "SETPOINT drive2 with DLC 1 (want 3)"),
    ("012#09", "DRIVE_COMMAND drive2 with undefined command 9"),
    ("201#R", "remote frame on the SETPOINT drive1 id"),
    ("201#112700", "SETPOINT drive1 of 10.001 A, out of the DBC's range"),
    ("00000201#E80300", "extended id that collides with SETPOINT drive1 (would be 1 A)"),
    ("181#00", "FEEDBACK drive1 with DLC 1 (want 8)"),
)
FOREIGN = (
    ("7FF#00", "11-bit id that is not ours"),
    ("123#", "11-bit id that is not ours, DLC 0"),
    ("1ABCDEF0#0011223344556677", "29-bit id"),
)
RX_ERRORS_PER_DRIVE = {"drive1": 3, "drive2": 2}
"""Malformed frames addressed to each drive (COMMAND/SETPOINT ids): the drive's own rx_errors."""


def _cansend_message(frame: str) -> can.Message:
    """The python-can message cansend makes of ``frame`` (the syntax this table uses)."""
    ident, _, payload = frame.partition("#")
    if payload == "R":
        return can.Message(
            arbitration_id=int(ident, 16), is_extended_id=len(ident) == 8, is_remote_frame=True
        )
    return can.Message(
        arbitration_id=int(ident, 16), is_extended_id=len(ident) == 8, data=bytes.fromhex(payload)
    )


def _verdict(proto: Protocol, msg: can.Message) -> str:
    """What our protocol makes of ``msg``: "malformed", "foreign" or "ours"."""
    try:
        return "foreign" if proto.parse(msg) is None else "ours"
    except ProtocolError:
        return "malformed"


def test_injected_malformed_and_foreign_frames_are_counted_and_change_nothing(
    tmp_path: Path, can_tool: Callable[[str], str]
) -> None:
    """``cansend`` frames during a run: both processes count them exactly and carry on unchanged.

    The controller counts the malformed frames of our ids and the foreign ones it receives, the
    emulator the same (and each drive the malformed frames addressed to it); the run completes with
    metrics equal to the undisturbed in-process run, so not one of them was taken as data.
    """
    cansend = can_tool("cansend")
    cfg_path = tmp_path / "rig.yaml"
    cfg = write_rig_config(cfg_path)
    proto = Protocol.from_config(cfg)
    injected = [_cansend_message(f) for f, _ in MALFORMED_OURS + FOREIGN]
    # The test's own premise: each frame is what the table says it is, by our protocol.
    verdicts = {f: _verdict(proto, _cansend_message(f)) for f, _ in MALFORMED_OURS + FOREIGN}
    assert verdicts == {f: "malformed" for f, _ in MALFORMED_OURS} | {f: "foreign" for f, _ in FOREIGN}

    reference, _ = _lockstep_reference(cfg_path.read_text(encoding="utf-8"), RUN_S)  # cached by test 1
    with (
        frame_watcher() as watcher,
        rig_session(cfg_path, tmp_path, watcher, proto, run_args(cfg_path, RUN_S)) as (emu, ctl),
    ):
        # As early as the run is under way, so that the run is still going when all have been sent.
        watcher.wait_for(setpoints_seen(proto, 2), "the first SETPOINTs", PROCESS_WAIT_S, [emu, ctl])
        for frame, _ in MALFORMED_OURS + FOREIGN:
            subprocess.run(
                [cansend, CHANNEL, frame], check=True, timeout=PROCESS_WAIT_S, stdin=subprocess.DEVNULL
            )
        rc = ctl.wait()
        frames = watcher.snapshot()
        assert rc == 0, ctl.describe()
        assert emu.running, f"the emulator died\n{emu.describe()}"
        assert emu.stop(signal.SIGTERM) == 0, emu.describe()

    # All of them were on the wire during the run (between the first and the last SYNC), so the
    # lockstep controller, which reads its socket in order up to each cycle's feedback, read them all.
    keys = [_key(m) for m in frames]
    positions = [keys.index(_key(m)) for m in injected]
    sync_id = proto.frame_id(MessageKind.SYNC)
    syncs = [i for i, m in enumerate(frames) if m.arbitration_id == sync_id and not m.is_extended_id]
    assert syncs[0] < min(positions) and max(positions) < syncs[-1], "the run ended before all were sent"
    after = sum(i > max(positions) for i in syncs)
    print(
        f"injected after SYNC {sum(i < min(positions) for i in syncs)}; {after} SYNCs followed the last one"
    )

    report, emulator = ctl.json(), emu.json()
    loop = report["loop"]
    assert loop["stop_reason"] == "completed", loop
    assert loop["malformed_frames"] == len(MALFORMED_OURS)
    assert loop["foreign_frames"] == len(FOREIGN)
    _assert_metrics_equal(report, reference)
    assert emulator["malformed_frames"] == len(MALFORMED_OURS)
    assert emulator["foreign_frames"] == len(FOREIGN)
    assert {d["name"]: d["counters"]["rx_errors"] for d in emulator["drives"]} == RX_ERRORS_PER_DRIVE
    assert emulator["syncs"] == loop["cycles"]


# --- 4: the controller dies -----------------------------------------------------------------------


def test_sigkilled_controller_leaves_the_drives_cut_by_their_watchdog(
    tmp_path: Path, socketcan_timeout: float, record_property: Callable[[str, object], None]
) -> None:
    """SIGKILL the controller mid-run: each drive reports FAULT/WATCHDOG by itself and its current is 0.

    The emulator keeps running; a SYNC from the test then shows both drives in FAULT with zero
    measured current; SIGTERM ends the emulator cleanly with the watchdog trips in its counters.
    The time from the last SETPOINT to each FAULT is at least the watchdog time (it cannot be shorter
    if the watchdog caused it; how much longer depends on the VM and is only reported).
    """
    watchdog_s = 1.0  # lockstep's wall-clock watchdog is max(watchdog_s, 0.5 s)
    cfg_path = tmp_path / "rig.yaml"
    cfg = write_rig_config(cfg_path, **{"firmware.watchdog_s": watchdog_s})
    proto = Protocol.from_config(cfg)
    nodes = proto.node_ids

    def faulted(frames: list[can.Message]) -> bool:
        return {
            p.node
            for p in _decoded(proto, frames)
            if isinstance(p, StatusFrame) and p.state == DriveState.FAULT and p.fault == FaultCode.WATCHDOG
        } >= set(nodes)

    with (
        frame_watcher() as watcher,
        rig_session(cfg_path, tmp_path, watcher, proto, run_args(cfg_path, LONG_RUN_S)) as (emu, ctl),
    ):
        watcher.wait_for(
            setpoints_seen(proto, UNDER_WAY_SETPOINTS), "a run under way", PROCESS_WAIT_S, [emu, ctl]
        )
        ctl.send_signal(signal.SIGKILL)
        assert ctl.wait() == -signal.SIGKILL
        frames = watcher.wait_for(faulted, "FAULT/WATCHDOG STATUS from both drives", socketcan_timeout, [emu])
        assert emu.running
        # Poke the drives like a new controller would: on SYNC they report state and current.
        before = len(frames)
        for counter in range(3):
            watcher.bus.send(proto.sync(counter))
        fb_id = {proto.frame_id(MessageKind.FEEDBACK, n) for n in nodes}

        def answered(got: list[can.Message]) -> bool:
            return sum(m.arbitration_id in fb_id for m in got[before:]) >= 3 * len(nodes)

        frames = watcher.wait_for(answered, "FEEDBACK to the test's SYNCs", socketcan_timeout, [emu])
        assert emu.running
        assert emu.stop(signal.SIGTERM) == 0, emu.describe()

    parsed = list(zip(frames, _decoded(proto, frames), strict=True))
    for n in nodes:
        sp_id = proto.frame_id(MessageKind.SETPOINT, n)
        last_setpoint = max(m.timestamp for m, _ in parsed if m.arbitration_id == sp_id)
        first_fault = min(
            m.timestamp
            for m, p in parsed
            if isinstance(p, StatusFrame) and p.node == n and p.state == DriveState.FAULT
        )
        gap = first_fault - last_setpoint
        record_property(f"node{n}_setpoint_to_fault_s", round(gap, 3))
        print(f"node {n}: FAULT/WATCHDOG {gap:.3f} s after its last SETPOINT (watchdog {watchdog_s} s)")
        assert gap >= watchdog_s - 0.01, f"node {n} faulted {gap:.3f} s after its last setpoint"
        # A fault before the kill would mean the run was not healthy when it was killed.
        assert not any(
            isinstance(p, FeedbackFrame | StatusFrame) and p.node == n and p.state == DriveState.FAULT
            for m, p in parsed
            if m.timestamp < last_setpoint
        )
        probes = [p for _, p in parsed[before:] if isinstance(p, FeedbackFrame) and p.node == n]
        assert all(p.state == DriveState.FAULT for p in probes), probes
        # The first answer latches the current of the last period; one period at 0 A later it is 0.
        assert probes[-1].current_a == 0.0, probes

    emulator = emu.json()
    assert emulator["wall_watchdog_trips"] == len(nodes)
    assert [d["counters"]["watchdog_trips"] for d in emulator["drives"]] == [1] * len(nodes)
    assert emulator["sessions"] == 1
    assert emulator["recv_errors"] == 0 and emulator["tx_errors"] == 0


# --- 5: the interface goes down ---------------------------------------------------------------------


def _wait_quiet(watcher: FrameWatcher, quiet_s: float, timeout: float) -> list[can.Message]:
    """Wait until no frame has arrived for ``quiet_s`` (the watcher has read its socket empty)."""
    deadline = time.monotonic() + timeout
    seen = -1
    while time.monotonic() < deadline:
        frames = watcher.snapshot()
        if len(frames) == seen:
            return frames
        seen = len(frames)
        time.sleep(quiet_s)
    raise AssertionError(f"vcan0 did not go quiet within {timeout:.0f} s")


def test_link_down_mid_run_stops_the_controller_with_one_line_and_a_readable_log(
    tmp_path: Path, vcan_link: LinkControl, socketcan_timeout: float
) -> None:
    """``ip link set vcan0 down`` mid-run: the controller exits 1 with one clear line naming the bus.

    Its ``--log`` (candump format) reads back with python-can and holds the frames it sent before
    the link went down, as seen on the wire (plus at most the last cycle's, lost in the kernel while
    the link went down), and a prefix of the drives' answers; the emulator survives its ENETDOWN
    and stops cleanly afterwards. The kernel decides whether the controller learns of the link from
    a send or a receive; either must give the same clear stop.
    """
    cfg_path = tmp_path / "rig.yaml"
    cfg = write_rig_config(cfg_path)
    proto = Protocol.from_config(cfg)
    log = tmp_path / "run.log"
    argv = run_args(cfg_path, LONG_RUN_S, "--log", str(log))
    with (
        frame_watcher() as watcher,
        rig_session(cfg_path, tmp_path, watcher, proto, argv) as (emu, ctl),
    ):
        watcher.wait_for(
            setpoints_seen(proto, UNDER_WAY_SETPOINTS), "a run under way", PROCESS_WAIT_S, [emu, ctl]
        )
        vcan_link.down()
        rc = ctl.wait()
        # Nothing can reach the wire while it is down: once the watcher has read its socket
        # empty, it holds everything that was sent before.
        wire = _wait_quiet(watcher, 1.0, socketcan_timeout)
        vcan_link.up()
        assert emu.running, f"the emulator died with the link\n{emu.describe()}"
        assert emu.stop(signal.SIGTERM) == 0, emu.describe()

    assert rc == 1, ctl.describe()
    line = _one_clear_error_line(ctl)
    assert CHANNEL in line and "down" in line.lower(), line
    # The zero setpoints and the DISABLE could not go out: the run says so, drive by drive.
    shutdown = _shutdown_line(ctl)
    assert "drive1 not reached" in shutdown and "drive2 not reached" in shutdown, shutdown
    loop = ctl.json()["loop"]
    assert loop["error"] and line.endswith(loop["error"]), (line, loop["error"])
    assert any(e.error_code == errno.ENETDOWN for e in watcher.errors), "the link did not go down?"

    with can.LogReader(log) as reader:
        logged = list(reader)
    controller_ids = {proto.frame_id(MessageKind.SYNC)} | {
        proto.frame_id(kind, n)
        for kind in (MessageKind.COMMAND, MessageKind.SETPOINT)
        for n in proto.node_ids
    }
    assert all(proto.parse(m) is not None for m in logged), "a frame in the log is not ours"
    sent_logged = [_key(m) for m in logged if m.arbitration_id in controller_ids]
    sent_wire = [_key(m) for m in wire if m.arbitration_id in controller_ids]
    assert len(sent_wire) >= UNDER_WAY_SETPOINTS
    # The log holds what the controller sent, in order, exactly as the wire shows it -- except that
    # a send can succeed and its frame still be lost: while the kernel takes the link down, the
    # device has stopped running (so vcan's delivery of the frame to the other sockets is dropped)
    # before it stops being up (so send no longer succeeds). A lockstep controller sends at most one
    # cycle's frames (two SETPOINTs and the next SYNC) before it waits for feedback again.
    assert sent_logged[: len(sent_wire)] == sent_wire, "the log's sent frames are not the wire's"
    assert len(sent_logged) - len(sent_wire) <= 3, sent_logged[len(sent_wire) :]
    # What the controller received: the drives' frames in wire order from its first ENABLE (the
    # lockstep emulator says nothing between its boot STATUS and that), up to where it stopped reading.
    first_sent = next(i for i, m in enumerate(wire) if m.arbitration_id in controller_ids)
    rx_logged = [_key(m) for m in logged if m.arbitration_id not in controller_ids]
    rx_wire = [_key(m) for m in wire[first_sent:] if m.arbitration_id not in controller_ids]
    assert rx_logged and rx_logged == rx_wire[: len(rx_logged)]
    print(f"controller stopped by: {loop['error']}")
    # The emulator learnt of it from its next recv or send, whichever came first, and went on.
    emulator = emu.json()
    noticed = [e for e in (emulator["last_rx_error"], emulator["last_tx_error"]) if "Network is down" in e]
    assert noticed and emulator["recv_errors"] + emulator["tx_errors"] >= 1, emulator


# --- 6: ENOBUFS -------------------------------------------------------------------------------------


def _qdisc_drops(channel: str) -> int:
    """Frames the root qdisc of ``channel`` dropped (each one an ENOBUFS to a sender)."""
    tc = shutil.which("tc") or "/sbin/tc"
    out = subprocess.run(
        [tc, "-s", "qdisc", "show", "dev", channel], capture_output=True, text=True, check=True, timeout=60
    ).stdout
    match = re.search(r"dropped (\d+)", out)
    return int(match.group(1)) if match else 0


def test_enobufs_mid_run_is_retried_and_counted_never_an_exception(
    tmp_path: Path, vcan_link: LinkControl, socketcan_timeout: float
) -> None:
    """A tx queue that refuses every frame for a while: the controller retries, counts, carries on.

    ``ip link set vcan0 txqueuelen 1`` as the issue says, which alone changes nothing on vcan (its
    ``noqueue`` qdisc hands frames over synchronously), so also a ``pfifo limit 0`` root qdisc that
    drops every frame: each ``send`` gets ENOBUFS. It stays until the qdisc has dropped enough frames
    for the controller to have had whole cycles refused, then goes. The run must complete (or stop
    with one clear line), with the refused frames in ``tx_retries``/``tx_failures``.
    """
    cfg_path = tmp_path / "rig.yaml"
    # Lockstep waits max(startup_timeout_s, 1 s) for feedback that cannot come while frames are
    # refused: 2 s per refused cycle. The drives' watchdog must outlast a few of those.
    cfg = write_rig_config(cfg_path, **{"realtime.startup_timeout_s": 2.0, "firmware.watchdog_s": 60.0})
    proto = Protocol.from_config(cfg)
    # The emulator sends only in answer to a SYNC, so while frames are refused it can add at most 12
    # drops (2 FEEDBACK + 2 heartbeat STATUS, 3 attempts each) for a SYNC that got through just
    # before; every drop beyond that is a frame of the controller's (SYNC, SETPOINT) refused.
    wanted_drops = 13
    with (
        frame_watcher() as watcher,
        rig_session(cfg_path, tmp_path, watcher, proto, run_args(cfg_path, 3.0)) as (emu, ctl),
    ):
        watcher.wait_for(
            setpoints_seen(proto, UNDER_WAY_SETPOINTS), "a run under way", PROCESS_WAIT_S, [emu, ctl]
        )
        vcan_link.set_txqueuelen(1)
        vcan_link.set_qdisc("pfifo", "limit", "0")
        deadline = time.monotonic() + PROCESS_WAIT_S
        drops = 0
        while drops < wanted_drops and ctl.running and time.monotonic() < deadline:
            time.sleep(0.2)
            drops = _qdisc_drops(CHANNEL)
        vcan_link.restore()
        assert drops >= wanted_drops, f"only {drops} frames refused\n{ctl.describe()}"
        rc = ctl.wait()
        assert emu.running, emu.describe()
        assert emu.stop(signal.SIGTERM) == 0, emu.describe()

    print(f"qdisc dropped {drops} frames; controller exit {rc}")
    assert "Traceback" not in ctl.stderr(), ctl.describe()
    assert rc in (0, 1), ctl.describe()
    loop = ctl.json()["loop"]
    if rc == 0:
        assert loop["stop_reason"] == "completed", loop
    else:
        _one_clear_error_line(ctl)
    assert loop["tx_failures"] > 0 and loop["tx_retries"] >= loop["tx_failures"], loop
    print(
        f"controller: tx_retries {loop['tx_retries']}, tx_failures {loop['tx_failures']}, {loop['stop_reason']}"
    )
