"""Heartbeats of the CiA 402 profile: what the start-up configures, the master's own heartbeat
from the cycle, and an emulated drive that loses the master's.

Real python-can virtual buses, canopen's real classes, lockstep; assertions on values, frames
and states only, nothing timed.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import can

from dad_hil.config import Config
from dad_hil.loop.cia402_master import Cia402Master
from dad_hil.loop.controller import Controller, loop_link
from dad_hil.wire import cia402 as w
from firmware_model.cia402 import Cia402Rig, State
from firmware_model.cia402 import objects as obj

MASTER_BEAT = w.HEARTBEAT_BASE + w.MASTER_NODE_ID


@contextmanager
def _rig_and_buses(cfg: Config, channel: str) -> Iterator[tuple[Cia402Rig, can.BusABC, can.BusABC]]:
    """The emulated rig, the master's bus and a sniffer, on one virtual channel."""
    rig = Cia402Rig(cfg, can.Bus(interface="virtual", channel=channel, receive_own_messages=False))
    buses = [can.Bus(interface="virtual", channel=channel, receive_own_messages=False) for _ in range(2)]
    try:
        yield rig, buses[0], buses[1]
    finally:
        for b in buses:
            b.shutdown()
        rig.close()


def _received(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := bus.recv(0.0)) is not None:
        out.append(msg)
    return out


def test_startup_configures_both_heartbeats_and_the_master_beats_every_n_cycles(
    cia402_cfg: Config, channel: str
) -> None:
    with _rig_and_buses(cia402_cfg, channel) as (_rig, bus, sniffer):
        ctl = Controller(
            cia402_cfg, loop_link(bus, cia402_cfg, name="test bus", peer_in_process=True), lockstep=True
        )
        result = ctl.run(0.35)
        assert result.error is None, result.error
        master = ctl.drives.master
        master.listen()
        try:
            for n in (1, 2):  # read back by SDO
                assert master.read(n, w.PRODUCER_HEARTBEAT, 0, "producer heartbeat time") == 100
                consumer = master.read(n, w.CONSUMER_HEARTBEAT, 1, "consumer heartbeat time")
                assert consumer == (0x7F << 16) | 300
        finally:
            master.stop_listening()
        frames = _received(sniffer)
    assert ctl.drives.heartbeat_cycles == 100
    syncs, beats_after = 0, []
    for msg in frames:
        if msg.arbitration_id == w.SYNC_COB_ID:
            syncs += 1
        elif msg.arbitration_id == MASTER_BEAT:
            assert bytes(msg.data) == bytes((w.NMT_OPERATIONAL_STATE,))
            beats_after.append(syncs)
    # Cycles 0, 100, 200, 300 of 350: each beat follows its cycle's SYNC.
    assert beats_after == [1, 101, 201, 301]


def test_an_emulated_drive_that_loses_the_master_heartbeat_faults_with_emcy_8130(
    cia402_cfg: Config, channel: str
) -> None:
    # The lockstep rig's clock runs on by the wall once no SYNC came for max(watchdog_s, 0.5 s); on a
    # loaded machine a pause that long between this test's SYNCs made the heartbeat time out early
    # (seen once). A long watchdog keeps the drives' time to the SYNC count alone.
    cfg = cia402_cfg.with_changes(**{"firmware.watchdog_s": 30.0})
    with _rig_and_buses(cfg, channel) as (rig, bus, sniffer):
        master = Cia402Master(cfg, loop_link(bus, cfg, name="test bus", peer_in_process=True))
        master.listen()
        try:
            setups = master.configure()
            master.enable(clear_faults=False)
        finally:
            master.stop_listening()
        _received(sniffer)

        def syncs(count: int) -> None:
            # The setpoints keep coming (RPDO1's deadline, the master's event timer, stays fed):
            # only the master's heartbeat stops. Some torque, so "torque 0" below means something.
            target = rig.syncs + count
            for _ in range(count):
                for s in setups:
                    data = s.rpdo1.codec.pack(w.CW_ENABLE_OPERATION, 100)
                    bus.send(can.Message(arbitration_id=s.rpdo1.cob_id, data=data, is_extended_id=False))
                bus.send(can.Message(arbitration_id=w.SYNC_COB_ID, data=b"", is_extended_id=False))
            assert rig.wait_for_syncs(target, timeout=30.0)

        bus.send(can.Message(arbitration_id=MASTER_BEAT, data=b"\x05", is_extended_id=False))
        syncs(301)  # 300 ms after the last master heartbeat: the 3-period timeout, not past it
        for slave in rig.slaves:
            assert slave.drive.state is State.OPERATION_ENABLED and slave.drive.current_a != 0.0
        syncs(3)
        emcy = [m for m in _received(sniffer) if w.EMCY_BASE < m.arbitration_id <= w.EMCY_BASE + 2]
        for slave in rig.slaves:
            assert slave.drive.state is State.FAULT
            assert slave.drive.error_code == obj.EMCY_HEARTBEAT == 0x8130
            assert slave.drive.current_a == 0.0
        codes = {(m.arbitration_id - w.EMCY_BASE, m.data[0] | m.data[1] << 8) for m in emcy}
        assert codes == {(1, 0x8130), (2, 0x8130)}
