"""CiA 402 between two processes on vcan0: ``dad-hil emulate`` and ``dad-hil run`` with a cia402 config.

(a) A lockstep run recorded with ``candump -L``: it completes and equals the in-process lockstep
    run, and the recording has the cycle on the wire -- one SYNC per cycle, each answered by both
    drives' TPDO1 and drive 1's TPDO2 and followed by both RPDO1 -- checked with dad_hil's own
    :mod:`dad_hil.wire.cia402` layouts; and the same recording decodes frame by frame in cantools
    with the DBC that ``dad-hil export-dbc`` writes for the config, to the same values.
(b) The controller killed with SIGKILL mid-run: the emulated drives lose the master's heartbeat
    (their 0x1016 consumer) and, per 0x6007 = 1, go to FAULT with EMCY 0x8130; the test then
    reads their statusword by SDO and sends SYNCs itself: FAULT, torque actual 0.

Waits are bounded (hang guards), never timing assertions.
"""

from __future__ import annotations

import contextlib
import shutil
import signal
import subprocess
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import canopen
import cantools
import pytest
import yaml
from rig_processes import (
    CHANNEL,
    PROCESS_WAIT_S,
    DadHilProcess,
    FrameWatcher,
    dad_hil_argv,
    dad_hil_process,
    frame_watcher,
    run_args,
    write_rig_config,
)

from dad_hil.config import parse_config, shipped_file
from dad_hil.loop.run import run_rig
from dad_hil.results.metrics import METRIC_KEYS
from dad_hil.wire import cia402 as w
from dad_hil.wire.cia402 import PdoLayout, state_name

pytestmark = pytest.mark.socketcan

RUN_S = 2.0
"""200 cycles at the test rig's 100 Hz."""
LONG_RUN_S = 600.0
CIA402_DRIVES = [
    {"name": "drive1", "node_id": 1, "profile": "cia402"},
    {"name": "drive2", "node_id": 2, "profile": "cia402"},
]
INT16, UINT16, INT32 = 0x0003, 0x0006, 0x0004
TPDO1 = {
    n: PdoLayout.from_mapping(
        w.TPDO1_BASE + n,
        [(w.STATUSWORD, 0, 16, UINT16), (w.POSITION_ACTUAL, 0, 32, INT32), (w.TORQUE_ACTUAL, 0, 16, INT16)],
    )
    for n in (1, 2)
}
RPDO1 = {
    n: PdoLayout.from_mapping(
        w.RPDO1_BASE + n, [(w.CONTROLWORD, 0, 16, UINT16), (w.TARGET_TORQUE, 0, 16, INT16)]
    )
    for n in (1, 2)
}
TPDO2_DRIVE1 = w.TPDO2_BASE + 1
LOSS_CODES = {w.EMCY_HEARTBEAT, w.EMCY_SYNC_TIMEOUT, w.EMCY_RPDO_TIMEOUT}
"""The EMCYs a drive sends when a deadline for its master's traffic expires."""


def _emulate_args(cfg_path: Path) -> list[str]:
    return ["emulate", "--bus", CHANNEL, "--lockstep", "--json", "--config", str(cfg_path)]


def _booted(frames: list[can.Message]) -> bool:
    """Both drives' boot-up (0x700 + id, data 00): the emulator listens."""
    return {m.arbitration_id for m in frames if bytes(m.data) == b"\x00"} >= {0x701, 0x702}


@contextlib.contextmanager
def _session(
    cfg_path: Path, tmp: Path, watcher: FrameWatcher, duration: float
) -> Iterator[tuple[DadHilProcess, DadHilProcess]]:
    """``emulate`` and a pre-started ``run``, the run let go once both drives booted."""
    with (
        dad_hil_process("emulator", _emulate_args(cfg_path), tmp) as emu,
        dad_hil_process("controller", run_args(cfg_path, duration), tmp, prestart=True) as ctl,
    ):
        # Twice the usual hang guard: on 2026-12-21 the loaded host's VM took 421 s to boot and
        # two fresh processes did not reach the boot-up within 240 s (the SIGKILL test's did).
        watcher.wait_for(_booted, "boot-up of both CiA 402 drives", 2 * PROCESS_WAIT_S, [emu, ctl])
        ctl.go()
        yield emu, ctl


@contextlib.contextmanager
def _candump(path: Path) -> Iterator[None]:
    tool = shutil.which("candump")
    if tool is None:
        pytest.skip("candump not found (apt-get install can-utils)")
    with path.open("wb") as out:
        proc = subprocess.Popen([tool, "-L", CHANNEL], stdout=out, stdin=subprocess.DEVNULL)
    try:
        yield
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=PROCESS_WAIT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@dataclass
class Cia402Run:
    """What the clean two-process cia402 run left behind."""

    controller: dict[str, Any]
    emulator: dict[str, Any]
    reference: dict[str, Any]
    candump_log: Path
    """``candump -L`` of the whole session (boot-up to the emulator's end)."""
    cfg_path: Path
    """The rig config both processes ran with."""


@pytest.fixture(scope="module")
def cia402_run(tmp_path_factory: pytest.TempPathFactory) -> Cia402Run:
    tmp = tmp_path_factory.mktemp("cia402-run")
    cfg_path = tmp / "rig.yaml"
    cfg = write_rig_config(cfg_path, drives=CIA402_DRIVES)
    log = tmp / "candump.log"
    # The in-process reference first: computed while the session ran, it kept the emulator waiting
    # after the controller's exit for as long as it took (minutes without numba in the VM).
    reference = run_rig(
        parse_config(yaml.safe_load(cfg_path.read_text()), source="ref"), lockstep=True, duration=RUN_S
    )
    with frame_watcher() as watcher, _candump(log), _session(cfg_path, tmp, watcher, RUN_S) as (emu, ctl):
        assert ctl.wait() == 0, ctl.describe()
        assert emu.running, f"the emulator must outlive the controller\n{emu.describe()}"
        assert emu.stop(signal.SIGTERM) == 0, emu.describe()
        out = Cia402Run(ctl.json(), emu.json(), reference.report, log, cfg_path)
    assert cfg.profile.value == "cia402"
    return out


def test_two_process_cia402_lockstep_run_completes_and_equals_the_in_process_run(
    cia402_run: Cia402Run,
) -> None:
    loop = cia402_run.controller["loop"]
    assert loop["stop_reason"] == "completed" and loop["error"] is None, loop
    assert loop["cycles"] == round(RUN_S / 0.01)
    assert loop["missed_feedback"] == {"drive1": 0, "drive2": 0}
    for key in METRIC_KEYS:  # the process boundary and the kernel bus change nothing in lockstep
        got, want = cia402_run.controller[key], cia402_run.reference[key]
        if want is None or isinstance(want, bool | int):
            assert got == want, key
        else:
            assert got == pytest.approx(want, rel=1e-9, abs=1e-12), key
    emu = cia402_run.emulator
    assert emu["profile"] == "cia402" and emu["interface"] == "socketcan"
    assert emu["syncs"] == loop["cycles"] + 2  # and the shutdown's two SYNCs
    assert emu["sessions"] == 1
    for d in ("drive1", "drive2"):
        # 0 or a loss: once the controller has exited, its heartbeat stops and each drive's 0x1016
        # consumer times out (3 periods, 0.3 s) while the emulator waits for its SIGTERM, as a real
        # drive's would (seen in the VM: 33072 = 0x8130); the RPDO event timer may report too. The
        # run itself had no EMCY: it completed.
        assert emu[d]["error_code"] in {0} | LOSS_CODES, (d, hex(emu[d]["error_code"]))
        assert emu[d]["rpdo_length_errors"] == 0


def test_candump_recording_has_sync_tpdos_and_rpdos_every_cycle(cia402_run: Cia402Run) -> None:
    frames = list(can.LogReader(str(cia402_run.candump_log)))
    cycles: list[list[can.Message]] = []
    for msg in frames:
        if msg.arbitration_id == w.SYNC_COB_ID:
            cycles.append([])
        elif cycles:
            cycles[-1].append(msg)
    run_cycles = cia402_run.controller["loop"]["cycles"]
    assert len(cycles) == run_cycles + 2
    for k, after in enumerate(cycles[:run_cycles]):
        ids = [m.arbitration_id for m in after]
        for cob in (TPDO1[1].cob_id, TPDO1[2].cob_id, TPDO2_DRIVE1):
            assert ids.count(cob) == 1, (k, hex(cob), [hex(i) for i in ids])
        # The last cycle's RPDOs are followed by the shutdown's first (torque 0) before its SYNC.
        for cob in (RPDO1[1].cob_id, RPDO1[2].cob_id):
            assert ids.count(cob) == (2 if k == run_cycles - 1 else 1), (k, hex(cob), [hex(i) for i in ids])
        for n in (1, 2):
            tpdo = next(m for m in after if m.arbitration_id == TPDO1[n].cob_id)
            sw, _pos, _torque = TPDO1[n].codec.unpack(bytes(tpdo.data))
            # The first SYNC's answer still shows the state the start-up left: OPERATION ENABLED.
            assert state_name(sw) == "OPERATION ENABLED", (k, n, hex(sw))
            rpdo = next(m for m in after if m.arbitration_id == RPDO1[n].cob_id)
            cw, _permille = RPDO1[n].codec.unpack(bytes(rpdo.data))
            assert cw == w.CW_ENABLE_OPERATION
    # The shutdown: torque 0 with enable operation, then disable voltage.
    last = [RPDO1[1].codec.unpack(bytes(m.data)) for m in frames if m.arbitration_id == RPDO1[1].cob_id][-2:]
    assert last == [(w.CW_ENABLE_OPERATION, 0), (w.CW_DISABLE_VOLTAGE, 0)]


def test_candump_recording_decodes_frame_by_frame_with_the_exported_dbc(
    cia402_run: Cia402Run, tmp_path: Path
) -> None:
    dbc = tmp_path / "rig.dbc"
    argv = [*dad_hil_argv(), "export-dbc", "--config", str(cia402_run.cfg_path), "--out", str(dbc)]
    done = subprocess.run(
        argv, capture_output=True, text=True, timeout=PROCESS_WAIT_S, stdin=subprocess.DEVNULL
    )
    assert done.returncode == 0, done.stderr
    db = cantools.database.load_file(str(dbc))
    layouts = {**{t.cob_id: t for t in TPDO1.values()}, **{r.cob_id: r for r in RPDO1.values()}}
    names: dict[str, int] = {}
    for msg in can.LogReader(str(cia402_run.candump_log)):
        message = db.get_message_by_frame_id(msg.arbitration_id)  # KeyError: a frame without a message
        decoded = db.decode_message(msg.arbitration_id, bytes(msg.data), decode_choices=False)
        names[message.name] = names.get(message.name, 0) + 1
        layout = layouts.get(msg.arbitration_id)
        if layout is not None:  # cantools and the master's own struct read the same values
            ordered = [decoded[s.name] for s in sorted(message.signals, key=lambda s: s.start)]
            assert tuple(ordered) == tuple(layout.codec.unpack(bytes(msg.data))), message.name
    cycles = cia402_run.controller["loop"]["cycles"]
    assert names["SYNC"] == cycles + 2
    for drive in ("drive1", "drive2"):
        assert names[f"{drive}_TPDO1"] >= cycles and names[f"{drive}_RPDO1"] >= cycles
        assert names[f"{drive}_SDO_REQUEST"] > 0 and names[f"{drive}_SDO_RESPONSE"] > 0
    assert names["drive1_TPDO2"] >= cycles and names["MASTER_HEARTBEAT"] > 0


def test_sigkilled_cia402_controller_leaves_the_drives_in_fault_with_torque_0(
    tmp_path: Path, socketcan_timeout: float, record_property: Callable[[str, object], None]
) -> None:
    watchdog_s = 1.0  # lockstep: the rig's clock runs on by the wall after this long without SYNC
    cfg_path = tmp_path / "rig.yaml"
    write_rig_config(cfg_path, drives=CIA402_DRIVES, **{"firmware.watchdog_s": watchdog_s})

    def emcy_8130(frames: list[can.Message]) -> bool:
        return {
            m.arbitration_id
            for m in frames
            if m.arbitration_id in (0x81, 0x82) and bytes(m.data[:2]) == b"\x30\x81"
        } == {0x81, 0x82}

    with frame_watcher() as watcher, _session(cfg_path, tmp_path, watcher, LONG_RUN_S) as (emu, ctl):
        watcher.wait_for(
            lambda fs: sum(m.arbitration_id == RPDO1[2].cob_id for m in fs) >= 20,
            "a run under way",
            PROCESS_WAIT_S,
            [emu, ctl],
        )
        ctl.send_signal(signal.SIGKILL)
        assert ctl.wait() == -signal.SIGKILL
        frames = watcher.wait_for(
            emcy_8130, "EMCY 0x8130 (heartbeat lost) from both drives", socketcan_timeout, [emu]
        )
        statuswords = _sdo_statuswords()
        before = len(frames)
        for _ in range(3):  # poke the drives as a new master would: TPDOs answer each SYNC
            watcher.bus.send(can.Message(arbitration_id=w.SYNC_COB_ID, data=b"", is_extended_id=False))

        def answered(got: list[can.Message]) -> bool:
            return all(sum(m.arbitration_id == TPDO1[n].cob_id for m in got[before:]) >= 3 for n in (1, 2))

        frames = watcher.wait_for(answered, "TPDOs to the test's SYNCs", socketcan_timeout, [emu])
        assert emu.stop(signal.SIGTERM) == 0, emu.describe()
    assert [state_name(sw) for sw in statuswords] == ["FAULT", "FAULT"]
    for n in (1, 2):
        last_rpdo = max(m.timestamp for m in frames if m.arbitration_id == RPDO1[n].cob_id)
        fault = min(
            m.timestamp for m in frames if m.arbitration_id == w.EMCY_BASE + n and m.data[:2] == b"\x30\x81"
        )
        record_property(f"node{n}_last_rpdo_to_emcy_s", round(fault - last_rpdo, 3))
        print(f"node {n}: EMCY 0x8130 {fault - last_rpdo:.3f} s after its last RPDO")
        probes = [
            TPDO1[n].codec.unpack(bytes(m.data))
            for m in frames[before:]
            if m.arbitration_id == TPDO1[n].cob_id
        ]
        assert all(state_name(sw) == "FAULT" for sw, _p, _t in probes), probes
        assert probes[-1][2] == 0, probes  # torque actual 0 once a period at 0 A has passed
    # The RPDO event timer (0x1400:5) is as long as the heartbeat deadline, so an RPDO timeout
    # (0x8250) may be reported in the same check, before or after 0x8130: the drive's 0x603F holds
    # the last loss it reported, which must be the last loss EMCY it sent on the bus.
    emulator = emu.json()
    for n, d in ((1, "drive1"), (2, "drive2")):
        losses = [
            int.from_bytes(bytes(m.data[:2]), "little")
            for m in frames
            if m.arbitration_id == w.EMCY_BASE + n and bytes(m.data[:2]) != b"\x00\x00"
        ]
        assert 0x8130 in losses and set(losses) <= LOSS_CODES, [hex(c) for c in losses]
        assert emulator[d]["state"] == "FAULT" and emulator[d]["error_code"] == losses[-1]


def _sdo_statuswords() -> list[int]:
    """0x6041 of both drives read by SDO through canopen, on a socket of its own."""
    bus = can.Bus(interface="socketcan", channel=CHANNEL, receive_own_messages=False)
    network = canopen.Network(bus)
    eds = str(shipped_file("cia402_drive.eds"))
    nodes = [network.add_node(n, eds) for n in (1, 2)]
    for node in nodes:
        node.sdo.RESPONSE_TIMEOUT = 10.0
    network.notifier = can.Notifier(bus, network.listeners, 0.1)
    try:
        return [int(node.sdo[w.STATUSWORD].raw) for node in nodes]
    finally:
        network.notifier.stop()
        network.notifier = None
        bus.shutdown()
