"""The emulated CiA 402 drives on a real python-can virtual bus, driven by canopen's own master
side (``canopen.Network`` + ``BaseNode402``): boot-up, NMT, SDO, PDO mapping, the CiA 402 state
machine, cyclic synchronous torque in lockstep with the physics, mode refusal, faults, reset.

No mocks: the master and the emulator are two python-can buses on one virtual channel.
Assertions are on states and values only; waits are bounded (``eventually``) but never timed.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import can
import canopen
import numpy as np
import pytest
from canopen.profiles.p402 import BaseNode402
from canopen.sdo import SdoAbortedError

from dad_hil.config import Config
from dad_hil.wire.cia402 import amps_per_permille
from firmware_model.cia402 import Cia402Rig, State, eds_path
from firmware_model.cia402 import objects as obj
from firmware_model.physics import Rig

MASTER_ID = 100
"""The node id the master's heartbeat uses in the heartbeat-consumer test."""


def eventually(pred: Callable[[], bool], timeout: float = 3.0) -> bool:
    """Poll ``pred`` until it holds (frames cross threads); False if it never does."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.002)
    return pred()


@dataclass
class Bench:
    """The master network with one BaseNode402 per drive, and the emulated rig."""

    cfg: Config
    master: canopen.Network
    drives: tuple[BaseNode402, BaseNode402]
    rig: Cia402Rig
    frames: dict[int, list[bytes]] = field(default_factory=dict)

    def record(self, cob_id: int) -> list[bytes]:
        """Collect the data of every frame with ``cob_id`` the master hears from now on."""
        got: list[bytes] = self.frames.setdefault(cob_id, [])
        self.master.subscribe(cob_id, lambda _c, data, _t: got.append(bytes(data)))
        return got

    def start_cycle(self, node: BaseNode402, period_s: float = 0.002) -> None:
        """SYNC and the node's RPDO1 sent periodically by the master (how BaseNode402 works)."""
        self.master.sync.start(period_s)
        node.rpdo[1].start(period_s)

    def enable_by_sdo(self, node: BaseNode402) -> None:
        """Mode CST and the walk to OPERATION ENABLED by SDO alone (no SYNC needed)."""
        node.sdo[obj.MODES_OF_OPERATION].raw = obj.MODE_CST
        for cw in (0x06, 0x07, 0x0F):
            node.sdo[obj.CONTROLWORD].raw = cw


@pytest.fixture
def hanging_cfg(cfg_with: Callable[..., Config]) -> Config:
    """A pendulum hanging at rest, so any motion is the drives' doing."""
    return cfg_with(**{"rig.pendulum.configuration": "hanging", "rig.pendulum.initial_angle_rad": 0.0})


class PatientNode402(BaseNode402):
    """canopen's own master, with its state-switch waits widened.

    Its defaults (0.4-0.8 s) assume a drive answering within a few SYNCs of a real-time master;
    here the emulated drive's statusword comes back on SYNCs a test thread sends, which a loaded
    shared machine can hold up for longer. These are bounds on a wait, not timing assertions:
    a walk that works returns as soon as the state is reached.
    """

    TIMEOUT_SWITCH_OP_MODE = 10.0
    TIMEOUT_SWITCH_STATE_FINAL = 20.0
    TIMEOUT_SWITCH_STATE_SINGLE = 10.0
    TIMEOUT_CHECK_TPDO = 2.0


@pytest.fixture
def bench(hanging_cfg: Config, channel: str) -> Iterator[Bench]:
    master = canopen.Network(can.Bus(interface="virtual", channel=channel))
    master.NOTIFIER_CYCLE = 0.02  # its receive timeout: how long disconnect() waits for it
    master.connect()
    drives = (PatientNode402(1, str(eds_path())), PatientNode402(2, str(eds_path())))
    for d in drives:
        d.sdo.RESPONSE_TIMEOUT = 5.0  # canopen's 0.3 s: a bound a loaded shared machine misses
        master.add_node(d)
    b = Bench(hanging_cfg, master, drives, rig=None)  # type: ignore[arg-type]
    b.record(0x701)  # boot-up messages and heartbeats
    b.record(0x702)
    try:
        b.rig = Cia402Rig(hanging_cfg, can.Bus(interface="virtual", channel=channel))
    except BaseException:
        master.disconnect()
        raise
    try:
        # A master waits for the boot-up (step 1 of the drive's protocol): canopen's NMT master
        # takes its state from it, and BaseNode402 refuses to set up a node still INITIALISING.
        assert eventually(lambda: all(b"\x00" in b.frames[c] for c in (0x701, 0x702)))
        yield b
    finally:
        master.sync.stop()
        b.rig.close()
        master.disconnect()


def syncs(bench: Bench, count: int) -> None:
    """Send ``count`` SYNCs and wait until the rig has handled them."""
    target = bench.rig.syncs + count
    for _ in range(count):
        bench.master.sync.transmit()
    assert bench.rig.wait_for_syncs(target, timeout=30.0)


def test_boot_up_heartbeat_and_nmt_states(bench: Bench) -> None:
    n1, n2 = bench.drives
    assert eventually(lambda: bench.frames[0x701][:1] == [b"\x00"] and bench.frames[0x702][:1] == [b"\x00"])
    # The heartbeat runs on the rig's clock, in lockstep the SYNC count (1 ms each): a new
    # 0x1017 beats at the next SYNC, then every 10 SYNCs; no SYNC, no beat.
    n1.sdo[obj.PRODUCER_HEARTBEAT].raw = 10
    beats = bench.frames[0x701]
    before = len(beats)
    syncs(bench, 25)  # SYNCs 0..24: beats at 0, 10, 20
    assert eventually(lambda: beats[before:] == [b"\x7f"] * 3), beats
    n1.nmt.state = "OPERATIONAL"
    syncs(bench, 10)  # 25..34: the beat at 30 says OPERATIONAL
    assert eventually(lambda: beats[before:] == [b"\x7f"] * 3 + [b"\x05"]), beats
    assert bench.rig.slaves[0].nmt_state == "OPERATIONAL"
    assert bench.rig.slaves[1].nmt_state == "PRE-OPERATIONAL"
    n1.nmt.state = "STOPPED"
    syncs(bench, 10)
    assert eventually(lambda: beats[-1] == b"\x04")
    assert len(bench.frames[0x702]) == 2  # boot-up + its one beat (EDS 100 ms) at SYNC 0
    # Reset node: a new boot-up, PRE-OPERATIONAL, and the objects back at their EDS values.
    n2.sdo[obj.MODES_OF_OPERATION].raw = obj.MODE_CST
    boots = bench.frames[0x702].count(b"\x00")
    n2.nmt.state = "RESET"
    assert eventually(lambda: bench.frames[0x702].count(b"\x00") == boots + 1)
    assert eventually(lambda: bench.rig.slaves[1].nmt_state == "PRE-OPERATIONAL")
    assert n2.sdo[obj.MODES_DISPLAY].raw == obj.MODE_NONE
    assert n2.sdo[obj.STATUSWORD].raw & 0x4F == 0x40  # SWITCH ON DISABLED again


def test_sdo_reads_device_type_modes_and_rated_torque(bench: Bench) -> None:
    n = bench.drives[0]
    assert n.sdo[obj.DEVICE_TYPE].raw == 0x00020192
    assert n.sdo[obj.SUPPORTED_MODES].raw == 1 << 9
    kt = bench.cfg.rig.motor.torque_constant_nm_per_a
    assert n.sdo[obj.MOTOR_RATED_TORQUE].raw == round(kt * bench.cfg.rig.drive.current_limit_a * 1000)
    assert n.sdo[0x1018][4].raw == 1  # serial number = node id
    assert n.sdo[obj.MODES_DISPLAY].raw == obj.MODE_NONE
    assert n.sdo[obj.STATUSWORD].raw & 0x4F == 0x40
    with pytest.raises(SdoAbortedError):
        n.sdo[obj.STATUSWORD].raw = 0  # read-only


def test_base_node_402_walks_the_state_machine(bench: Bench) -> None:
    n = bench.drives[0]
    n.setup_402_state_machine()
    n.nmt.state = "OPERATIONAL"
    bench.start_cycle(n)
    n.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
    assert n.op_mode == "CYCLIC SYNCHRONOUS TORQUE"
    walk = [
        "READY TO SWITCH ON",
        "SWITCHED ON",
        "OPERATION ENABLED",
        "SWITCHED ON",
        "READY TO SWITCH ON",
        "OPERATION ENABLED",
        "QUICK STOP ACTIVE",
        "OPERATION ENABLED",
        "SWITCH ON DISABLED",
    ]
    for target in walk:
        n.state = target
        assert n.state == target
        assert bench.rig.slaves[0].drive.state.value == target
    assert bench.rig.slaves[1].drive.state is State.SWITCH_ON_DISABLED


def test_master_maps_a_tpdo_by_sdo_and_it_comes_every_second_sync(bench: Bench) -> None:
    n = bench.drives[0]
    n.tpdo.read()
    t3 = n.tpdo[3]
    t3.clear()
    t3.add_variable(obj.STATUSWORD)
    t3.add_variable(obj.ADDITIONAL_POSITION, 1)
    t3.add_variable(obj.TORQUE_ACTUAL)
    t3.trans_type = 2
    t3.enabled = True
    n.tpdo.save()
    # What the drive now holds, read back by SDO.
    mapping = n.sdo[obj.TPDO_MAP + 2]
    assert [mapping[s].raw for s in range(4)] == [3, 0x60410010, 0x60E40120, 0x60770010]
    assert (n.sdo[obj.TPDO_COMM + 2][1].raw, n.sdo[obj.TPDO_COMM + 2][2].raw) == (0x381, 2)
    # An object the EDS does not let be mapped is refused with the CiA 301 abort code.
    t4 = n.tpdo[4]
    t4.clear()
    t4.add_variable(obj.MOTOR_RATED_TORQUE)
    t4.enabled = True
    with pytest.raises(SdoAbortedError) as e:
        t4.save()
    assert e.value.code == obj.ABORT_NOT_MAPPABLE

    got = bench.record(0x381)
    tpdo1 = bench.record(0x181)
    bench.master.sync.transmit()  # PRE-OPERATIONAL: no PDOs
    assert bench.rig.wait_for_syncs(1)
    n.nmt.state = "OPERATIONAL"
    for _ in range(6):
        bench.master.sync.transmit()
    assert bench.rig.wait_for_syncs(7)
    assert eventually(lambda: len(got) == 3 and len(tpdo1) == 6)
    last = got[-1]
    assert len(last) == 8
    assert int.from_bytes(last[0:2], "little") == n.sdo[obj.STATUSWORD].raw
    assert int.from_bytes(last[2:6], "little", signed=True) == n.sdo[obj.ADDITIONAL_POSITION][1].raw


def test_positive_torque_turns_motor_and_load_forward_in_lockstep(bench: Bench) -> None:
    n = bench.drives[0]
    bench.enable_by_sdo(n)  # before any SYNC: the plant is still at its initial condition
    assert bench.rig.slaves[0].drive.state is State.OPERATION_ENABLED
    n.rpdo.read()
    positions = bench.record(0x281)  # TPDO2: position actual + load position
    n.nmt.state = "OPERATIONAL"
    r1 = n.rpdo[1]
    r1["Controlword"].raw = 0x0F
    r1["Target torque"].raw = 500
    cycles = 100
    for _ in range(cycles):
        r1.transmit()  # the frames keep their order on the bus: RPDO k lands before SYNC k
        bench.master.sync.transmit()
    assert bench.rig.wait_for_syncs(cycles)
    assert eventually(lambda: len(positions) == cycles)

    # The same plant offline under the current the drive must have applied: equal to the bit.
    kt = bench.cfg.rig.motor.torque_constant_nm_per_a
    current = 500 * amps_per_permille(n.sdo[obj.MOTOR_RATED_TORQUE].raw, kt)  # the drive's own conversion
    assert bench.rig.slaves[0].drive.current_a == pytest.approx(current)
    offline = Rig.from_config(bench.cfg.rig, bench.cfg.control.period_s)
    for _ in range(cycles - 1):
        offline.step(current, 0.0)
    load, m1, _m2 = offline.counts()  # what the drives latched at the last SYNC
    assert n.sdo[obj.POSITION_ACTUAL].raw == m1 > 0
    assert n.sdo[obj.ADDITIONAL_POSITION][1].raw == load > 0
    assert bench.drives[1].sdo[obj.ADDITIONAL_POSITION][1].raw == load
    offline.step(current, 0.0)
    assert np.array_equal(bench.rig.rig.state, offline.state)
    motor = [int.from_bytes(p[0:4], "little", signed=True) for p in positions]
    loads = [int.from_bytes(p[4:8], "little", signed=True) for p in positions]
    assert motor[-1] == m1 and loads[-1] == load
    # Forward (the motor may bounce back a little where it meets the load across the gap).
    assert 0 < motor[cycles // 2] < motor[-1] and 0 < loads[cycles // 2] < loads[-1]
    assert n.sdo[obj.TORQUE_ACTUAL].raw > 0


def test_a_refused_mode_leaves_the_mode_display_unchanged(bench: Bench) -> None:
    n = bench.drives[0]
    n.sdo[obj.MODES_OF_OPERATION].raw = obj.MODE_CST
    assert n.sdo[obj.MODES_DISPLAY].raw == obj.MODE_CST
    with pytest.raises(SdoAbortedError) as e:
        n.sdo[obj.MODES_OF_OPERATION].raw = 1  # profile position
    assert e.value.code == obj.ABORT_VALUE_RANGE
    assert n.sdo[obj.MODES_DISPLAY].raw == obj.MODE_CST
    assert n.sdo[obj.MODES_OF_OPERATION].raw == obj.MODE_CST
    with pytest.raises(TypeError):
        n.op_mode = "PROFILED POSITION"  # BaseNode402 reads 0x6502 and does not even try
    # By RPDO there is no abort to give: the drive ignores the mode and counts it.
    n.rpdo.read()
    r2 = n.rpdo[2]
    r2.enabled = True
    r2.save()
    n.nmt.state = "OPERATIONAL"
    r2["Modes of operation"].raw = 4  # profile torque
    r2.transmit()
    bench.master.sync.transmit()
    assert bench.rig.wait_for_syncs(1)
    assert bench.rig.slaves[0].counters.rpdo_refused == 1
    assert n.sdo[obj.MODES_DISPLAY].raw == obj.MODE_CST


def test_rpdo_timeout_faults_with_emcy_and_zero_torque_then_fault_reset(bench: Bench) -> None:
    n = bench.drives[0]
    slave = bench.rig.slaves[0]
    n.sdo[obj.RPDO_COMM][5].raw = 5  # RPDO1 deadline: 5 ms
    n.sdo[obj.ABORT_CONNECTION_OPTION].raw = 1  # fault on communication loss
    bench.enable_by_sdo(n)
    n.rpdo.read()
    n.nmt.state = "OPERATIONAL"
    r1 = n.rpdo[1]
    r1["Controlword"].raw = 0x0F
    r1["Target torque"].raw = 500
    for _ in range(10):
        r1.transmit()
        bench.master.sync.transmit()
    assert bench.rig.wait_for_syncs(10)
    assert slave.drive.current_a > 0
    for _ in range(10):  # the master goes on with SYNC but its RPDOs stop
        bench.master.sync.transmit()
    assert bench.rig.wait_for_syncs(20)
    assert slave.drive.state is State.FAULT
    assert slave.drive.current_a == 0.0
    assert n.sdo[obj.STATUSWORD].raw & 0x4F == 0x08
    assert n.sdo[obj.ERROR_CODE].raw == obj.EMCY_RPDO_TIMEOUT
    assert n.sdo[obj.ERROR_REGISTER].raw & obj.ERR_REG_COMMUNICATION
    assert n.sdo[obj.TORQUE_ACTUAL].raw == 0  # the motor current has decayed in the plant
    assert eventually(lambda: [e.code for e in n.emcy.log] == [obj.EMCY_RPDO_TIMEOUT])
    # Fault reset: the 0->1 edge of bit 7.
    n.sdo[obj.CONTROLWORD].raw = 0x00
    assert slave.drive.state is State.FAULT
    n.sdo[obj.CONTROLWORD].raw = 0x80
    assert slave.drive.state is State.SWITCH_ON_DISABLED
    assert n.sdo[obj.ERROR_CODE].raw == 0
    assert eventually(lambda: [e.code for e in n.emcy.log] == [obj.EMCY_RPDO_TIMEOUT, 0])
    assert n.emcy.active == []


def test_heartbeat_loss_faults_and_base_node_402_resets_the_fault(bench: Bench) -> None:
    n = bench.drives[0]
    n.sdo[obj.CONSUMER_HEARTBEAT][1].raw = (MASTER_ID << 16) | 20  # the master's, 20 ms
    n.setup_402_state_machine()
    n.nmt.state = "OPERATIONAL"
    bench.start_cycle(n)
    n.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
    n.state = "OPERATION ENABLED"
    bench.master.send_message(0x700 + MASTER_ID, [0x05])  # one heartbeat, then silence
    assert eventually(lambda: bench.rig.slaves[0].drive.state is State.FAULT)
    assert eventually(lambda: n.state == "FAULT")
    assert eventually(lambda: [e.code for e in n.emcy.log] == [obj.EMCY_HEARTBEAT])
    n.reset_from_fault()  # BaseNode402: controlword 0, then 0x80, then up to OPERATION ENABLED
    assert n.state == "OPERATION ENABLED"
    assert bench.rig.slaves[0].drive.state is State.OPERATION_ENABLED


def test_sync_loss_is_seen_by_a_poll_and_short_rpdo_gives_emcy(bench: Bench) -> None:
    n = bench.drives[0]
    n.sdo[obj.COMM_CYCLE_PERIOD].raw = 1000  # µs: SYNC lost after 1.5 ms
    bench.enable_by_sdo(n)
    n.nmt.state = "OPERATIONAL"
    bench.master.send_message(0x201, b"\x0f")  # RPDO1 maps 4 bytes: dropped
    bench.master.sync.transmit()
    assert bench.rig.wait_for_syncs(1)
    assert eventually(lambda: bench.rig.slaves[0].counters.rpdo_length_errors == 1)
    bench.rig.poll(0.0015)  # exactly 1.5 ms after the SYNC: still in time
    assert bench.rig.slaves[0].drive.state is State.OPERATION_ENABLED
    bench.rig.poll(0.0016)
    assert bench.rig.slaves[0].drive.state is State.FAULT_REACTION_ACTIVE
    bench.rig.poll(0.0017)
    assert bench.rig.slaves[0].drive.state is State.FAULT
    assert bench.rig.slaves[1].drive.state is State.SWITCH_ON_DISABLED  # its 0x1006 is 0
    codes = [obj.EMCY_RPDO_LENGTH, obj.EMCY_SYNC_TIMEOUT]
    assert eventually(lambda: [e.code for e in n.emcy.log] == codes)
