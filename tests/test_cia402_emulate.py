"""The emulated CiA 402 rig as ``dad-hil emulate`` serves it, in real time as well as lockstep;
its heartbeats on the rig's clock, the master's heartbeat consumer, and 0x6007 from the config.

Real python-can virtual buses and canopen's real classes. The real-time physics is checked on an
injected clock (so nothing here is timed); the one run on the wall clock asserts what does not
depend on the machine's load.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from collections.abc import Callable
from typing import Any

import can
import numpy as np
import pytest

from dad_hil import cli
from dad_hil.config import Config, load_config, shipped_file
from dad_hil.errors import DadHilError
from dad_hil.loop.cia402_master import Cia402Master
from dad_hil.loop.controller import Controller, loop_link
from dad_hil.loop.run import run_rig
from dad_hil.wire import cia402 as w
from firmware_model.cia402 import Cia402Rig, State
from firmware_model.cia402 import objects as obj
from firmware_model.physics import Rig

CIA402_YAML = shipped_file("cia402.yaml")
MASTER_BEAT = w.HEARTBEAT_BASE + w.MASTER_NODE_ID


class FakeClock:
    """A clock the test moves by hand (the rig's wall clock in real time)."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _sync(bus: can.BusABC, rig: Cia402Rig) -> None:
    target = rig.syncs + 1
    bus.send(can.Message(arbitration_id=w.SYNC_COB_ID, data=b"", is_extended_id=False))
    assert rig.wait_for_syncs(target, timeout=30.0)


def _enable_locally(rig: Cia402Rig, permille: int) -> None:
    """Both drives to OPERATION ENABLED in CST with a target torque, through their own objects."""
    for s in rig.slaves:
        s.node.nmt.state = "OPERATIONAL"
        s.node.sdo[obj.MODES_OF_OPERATION].raw = obj.MODE_CST
        for cw in (0x06, 0x07, 0x0F):
            s.node.sdo[obj.CONTROLWORD].raw = cw
        s.node.sdo[obj.TARGET_TORQUE].raw = permille


def test_real_time_physics_follows_the_clock_between_syncs_and_a_sync_loss_cuts_the_torque(
    cia402_cfg: Config, channel: str
) -> None:
    clock = FakeClock()
    rig = Cia402Rig(cia402_cfg, can.Bus(interface="virtual", channel=channel), lockstep=False, clock=clock)
    master = can.Bus(interface="virtual", channel=channel)
    try:
        _enable_locally(rig, 200)
        rig.slaves[0].node.sdo[obj.COMM_CYCLE_PERIOD].raw = 1000  # SYNC deadline: the 0.1 s floor
        period = cia402_cfg.control.period_s
        reference = Rig.from_config(cia402_cfg.rig, period)
        _sync(master, rig)  # t = 0: the physics starts here, the torque is latched
        currents = [s.drive.current_a for s in rig.slaves]
        assert all(i != 0.0 for i in currents)
        clock.t += 3 * period  # three periods of wall time, no SYNC: the plant moves anyway
        rig.poll()
        for _ in range(3):
            reference.step(*currents)
        np.testing.assert_array_equal(rig.rig.state, reference.state)
        clock.t += 0.1 - 3 * period + 1e-4  # just past the SYNC deadline
        rig.poll()
        assert rig.slaves[0].drive.state is State.FAULT_REACTION_ACTIVE
        assert rig.slaves[0].drive.error_code == obj.EMCY_SYNC_TIMEOUT
        assert rig.slaves[0].drive.current_a == 0.0
        assert rig.slaves[1].drive.state is State.OPERATION_ENABLED  # its 0x1006 is 0: unwatched
    finally:
        master.shutdown()
        rig.close()


def test_the_heartbeat_runs_on_the_rig_clock_not_on_a_timer(cia402_cfg: Config, channel: str) -> None:
    clock = FakeClock()
    rig = Cia402Rig(cia402_cfg, can.Bus(interface="virtual", channel=channel), lockstep=False, clock=clock)
    sniffer = can.Bus(interface="virtual", channel=channel)
    try:
        beats = []
        for step in range(25):  # 10 ms steps of the rig's clock: a beat every 100 ms, at once first
            rig.poll()
            clock.t += 0.01
            beats += [m for m in iter(lambda: sniffer.recv(0.0), None) if m.arbitration_id == 0x701]
            if step == 12:
                rig.slaves[0].node.nmt.silent = True  # the injected fault: mute from here
        assert [bytes(m.data) for m in beats] == [b"\x7f"] * 2  # t = 0 and 0.1 s; 0.2 s was muted
        assert rig.slaves[1].counters.heartbeats == 3
        time.sleep(0.05)
        assert sniffer.recv(0.0) is None  # no clock step, no beat: there is no timer thread
    finally:
        sniffer.shutdown()
        rig.close()


def test_lockstep_heartbeats_go_on_when_syncs_start_after_a_long_wait(
    cia402_cfg: Config, channel: str
) -> None:
    """A master in another process starts long after the emulator: meanwhile the lockstep clock
    ran on by the wall (so a lost master is seen) and the beats were scheduled on it. When the
    SYNCs come, the clock goes on from there, and so do the beats: one per 0x1017 of SYNCs (the
    clock used to fall back to the SYNC count's and the drives fell silent for as long as the
    wait had been: a two-process run stopped on "sent no heartbeat")."""
    clock = FakeClock()
    rig = Cia402Rig(cia402_cfg, can.Bus(interface="virtual", channel=channel), lockstep=True, clock=clock)
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        clock.t += 30.0  # the master's process is still starting
        rig.poll()
        before = rig.now()
        period = cia402_cfg.control.period_s
        beats_per_s = 1.0 / 0.1  # 0x1017 = 100 ms in the shipped EDS
        for _ in range(round(0.5 / period)):
            _sync(bus, rig)
        assert rig.now() >= before  # monotonic
        beats = rig.slaves[0].counters.heartbeats
        assert beats >= 1 + round(0.5 * beats_per_s) - 1, beats  # the poll's beat and ~5 in 0.5 s of SYNCs
    finally:
        bus.shutdown()
        rig.close()


def test_a_drive_whose_heartbeat_stops_is_a_safe_stop_naming_it(cfg_with: Callable[..., Config]) -> None:
    cfg = load_config(CIA402_YAML).with_changes(
        faults=[{"kind": "heartbeat-silent", "drive": "drive2", "start_cycle": 50, "duration_cycles": 5000}]
    )
    outcome = run_rig(cfg, lockstep=True, duration=1.0)
    # Beats at SYNC 0 (heard), 100, 200, 300 muted: 3 periods (300 cycles) pass at cycle 301.
    assert str(outcome.result.error) == (
        "drive2 (node 2) sent no heartbeat for 301 cycles (0x1017 = 100 ms; limit 300 cycles,"
        " 3 periods); stopped the rig at cycle 301"
    )
    emu = outcome.report["emulator"]
    assert emu["drive1"]["heartbeats"] > emu["drive2"]["heartbeats"]
    for d in ("drive1", "drive2"):
        assert emu[d]["state"] == "SWITCH ON DISABLED"  # the shutdown: torque 0, disable voltage


def test_fault_kinds_of_the_other_profile_are_refused(cfg_with: Callable[..., Config]) -> None:
    with pytest.raises(DadHilError, match=r"faults\[0\].kind: profile cia402 does not inject bus-off"):
        load_config(CIA402_YAML).with_changes(faults=[{"kind": "bus-off"}])
    with pytest.raises(DadHilError, match=r"faults\[0\].kind: heartbeat-silent needs profile cia402"):
        cfg_with(faults=[{"kind": "heartbeat-silent"}])


def _cia402_with_options(cfg_with: Callable[..., Config], *options: Any) -> Config:
    return cfg_with(
        drives=[
            {"name": f"drive{i}", "node_id": i, "profile": "cia402", "abort_connection_option": o}
            for i, o in enumerate(options, start=1)
        ]
    )


MEANINGS = "0 no action, 1 fault, 2 disable voltage, 3 quick stop"


@pytest.mark.parametrize(
    ("bad", "why"),
    [(4, MEANINGS), (-1, MEANINGS), ("fault", "must be an integer"), (True, "must be an integer")],
)
def test_abort_connection_option_is_validated_with_one_line(
    cfg_with: Callable[..., Config], bad: Any, why: str
) -> None:
    with pytest.raises(DadHilError) as info:
        _cia402_with_options(cfg_with, 1, bad)
    text = str(info.value)
    assert "drives[1].abort_connection_option" in text and "\n" not in text
    assert why in text


def test_master_writes_each_drives_0x6007_and_the_drives_react_to_a_lost_master_with_torque_0(
    cfg_with: Callable[..., Config], channel: str
) -> None:
    cfg = _cia402_with_options(cfg_with, 3, 2)
    rig = Cia402Rig(cfg, can.Bus(interface="virtual", channel=channel, receive_own_messages=False))
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        master = Cia402Master(cfg, loop_link(bus, cfg, name="test bus", peer_in_process=True))
        master.listen()
        try:
            setups = master.configure()
            master.enable(clear_faults=False)
        finally:
            master.stop_listening()
        assert [s.drive.abort_option for s in rig.slaves] == [3, 2]
        bus.send(can.Message(arbitration_id=MASTER_BEAT, data=b"\x05", is_extended_id=False))
        for s in setups:
            data = s.rpdo1.codec.pack(w.CW_ENABLE_OPERATION, 100)
            bus.send(can.Message(arbitration_id=s.rpdo1.cob_id, data=data, is_extended_id=False))
        for _ in range(305):  # the master falls silent: its heartbeat times out after 300 ms
            _sync(bus, rig)
        states = [s.drive.state for s in rig.slaves]
        assert states == [State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED]
        for s in rig.slaves:
            assert s.drive.error_code == obj.EMCY_HEARTBEAT and s.drive.current_a == 0.0
    finally:
        bus.shutdown()
        rig.close()


def test_a_drive_refusing_the_configured_0x6007_stops_start_up_with_one_line(
    cfg_with: Callable[..., Config], channel: str
) -> None:
    cfg = _cia402_with_options(cfg_with, 1, 3)
    rig = Cia402Rig(cfg, can.Bus(interface="virtual", channel=channel, receive_own_messages=False))
    rig.slaves[1].drive.abort_option_accepted = lambda code: code != 3  # type: ignore[method-assign]
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        result = Controller(
            cfg, loop_link(bus, cfg, name="test bus", peer_in_process=True), lockstep=True
        ).run(0.05)
    finally:
        bus.shutdown()
        rig.close()
    assert str(result.error) == (
        "drive2 (node 2): abort connection option code (3: quick stop) 0x6007: SDO abort 0x06090030"
        " (Value range of parameter exceeded); start-up refused"
    )


def _controller_then_sigint(cfg: Config, channel: str, out: dict[str, Any]) -> None:
    """Wait for the emulated drives' boot-up, run a lockstep controller, then SIGINT the process
    (``emulate``'s handler, installed before the boot-up, stops it)."""
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        end = time.monotonic() + 60.0
        booted: set[int] = set()
        while booted != {0x701, 0x702} and time.monotonic() < end:
            msg = bus.recv(0.1)
            if msg is not None and msg.arbitration_id in (0x701, 0x702) and bytes(msg.data) == b"\x00":
                booted.add(msg.arbitration_id)
        if booted != {0x701, 0x702}:
            return  # emulate ends by its --duration
        link = loop_link(bus, cfg, name="test bus", peer_in_process=True)
        out["result"] = Controller(cfg, link, lockstep=True).run(0.2)
        os.kill(os.getpid(), signal.SIGINT)
    finally:
        bus.shutdown()


def test_emulate_serves_cia402_in_lockstep_and_stops_on_sigint(
    channel: str, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = load_config(CIA402_YAML)
    out: dict[str, Any] = {}
    t = threading.Thread(target=_controller_then_sigint, args=(cfg, channel, out), daemon=True)
    t.start()
    args = ["emulate", "--config", str(CIA402_YAML), "--interface", "virtual", "--bus", channel]
    rc = cli.main([*args, "--lockstep", "--json", "--duration", "120"])
    t.join(30.0)
    assert rc == 0
    result = out["result"]
    assert result.error is None and result.stats.cycles == 200
    captured = capsys.readouterr()
    data = json.loads(captured.out)
    assert "CiA 402 drives drive1 (node 1), drive2 (node 2)" in captured.err
    assert data["profile"] == "cia402" and data["lockstep"] is True
    assert data["syncs"] == 200 + 2  # the run's, then the shutdown's two (torque 0, disable voltage)
    assert data["sessions"] == 1
    for d in ("drive1", "drive2"):
        assert data[d]["error_code"] == 0 and data[d]["heartbeats"] >= 2
        assert data[d]["tpdos"] == data["syncs"] * (2 if d == "drive1" else 1)


def test_the_drive_names_its_emcy_codes_from_the_wire_table() -> None:
    # One table: the drive raises the wire layer's codes, and the master's lines give their meaning.
    raised = {
        obj.EMCY_SYNC_TIMEOUT: "communication error (SYNC lost)",
        obj.EMCY_HEARTBEAT: "life guard or heartbeat error",
        obj.EMCY_RPDO_LENGTH: "PDO not processed due to length error",
        obj.EMCY_RPDO_TIMEOUT: "RPDO timeout",
    }
    assert set(raised) == {w.EMCY_SYNC_TIMEOUT, w.EMCY_HEARTBEAT, w.EMCY_RPDO_LENGTH, w.EMCY_RPDO_TIMEOUT}
    for code, meaning in raised.items():
        assert w.emcy_text(code) == meaning
