"""One emulated CiA 402 drive as a CANopen slave: a ``canopen.LocalNode`` plus what it lacks.

canopen's ``LocalNode`` brings the object dictionary (from ``config/cia402_drive.eds``), the SDO
server, the NMT slave with its heartbeat producer (0x1017) and an EMCY producer. This module adds
what a drive needs beyond that, none of which ``LocalNode`` does by itself:

* live objects: 0x6041, 0x6061, 0x6064, 0x6077, 0x60E4:1, 0x603F, 0x1001, 0x6076 are answered
  from the drive (a read callback), so SDO reads and TPDOs see the same values;
* effects of writes: 0x6040 runs the state machine, 0x6060 switches mode (other modes than 10 and
  0 are refused with abort 0x06090030, 0x6061 keeps its value), 0x6071 sets the target torque,
  0x6007 the loss reaction; PDO and supervision parameters are validated and take effect;
* the PDO engine (:mod:`firmware_model.cia402.pdo`): TPDOs on SYNC (``send_tpdos``, only in
  NMT OPERATIONAL), synchronous RPDOs held until the next SYNC (``on_sync``), asynchronous ones
  applied on reception; an RPDO shorter than its mapping is dropped with EMCY 0x8210;
* supervision (:mod:`firmware_model.cia402.supervision`) of the 0x1016 heartbeats, SYNC (0x1006)
  and RPDO event timers, checked at every SYNC and at :meth:`Cia402Slave.check`;
* NMT reset node / reset communication: ``LocalNode`` only sets its state to INITIALISING; here
  the drive resets (application and/or communication objects to their EDS values), sends its
  boot-up message again and enters PRE-OPERATIONAL, as CiA 301 has it.

Time: the slave reads no clock of its own; ``clock`` (injected) timestamps receptions and the
caller passes ``now`` to the cycle, so the lockstep harness makes everything deterministic.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import canopen
from canopen import LocalNode
from canopen.nmt import NmtSlave
from canopen.sdo import SdoAbortedError

from dad_hil.config import Config, DriveNodeConfig
from firmware_model.cia402 import objects as obj
from firmware_model.cia402.drive import Cia402Drive
from firmware_model.cia402.pdo import PdoChannel, PdoTable
from firmware_model.cia402.supervision import SYNC_TIMEOUT_FACTOR, CommSupervisor

__all__ = ["Cia402Slave", "Sensors", "SlaveCounters", "TpdoEdit"]

TpdoEdit = Callable[[list[tuple[int, bytes]]], list[tuple[int, bytes]]]
"""What injected faults make of a SYNC's TPDOs, each (COB-ID, data)."""

_NMT_RESET_NODE = 0x81
_NMT_RESET_COMM = 0x82
_LOSS_EMCY = {"heartbeat": obj.EMCY_HEARTBEAT, "sync": obj.EMCY_SYNC_TIMEOUT, "rpdo": obj.EMCY_RPDO_TIMEOUT}


@dataclass
class SlaveCounters:
    """What one slave counted since it was made."""

    rpdo_refused: int = 0
    """RPDO objects the drive refused (e.g. an unsupported mode in 0x6060)."""
    rpdo_length_errors: int = 0
    """RPDOs shorter than their mapping (dropped, EMCY 0x8210)."""
    tpdos: int = 0
    """TPDOs sent."""
    heartbeats: int = 0
    """Heartbeats sent (on the rig's clock)."""


@dataclass
class Sensors:
    """What the drive latched at the last SYNC (0x6064, 0x60E4:1 and, through K_t, 0x6077)."""

    position: int = 0
    """Own motor encoder, counts."""
    load_position: int = 0
    """Load encoder, counts."""
    current_a: float = 0.0
    """Measured motor current."""


def _live_objects(drive: Cia402Drive, sensors: Sensors) -> dict[tuple[int, int], Callable[[], int]]:
    """The objects answered from the drive rather than from the stored values."""
    return {
        (obj.STATUSWORD, 0): lambda: drive.statusword,
        (obj.MODES_DISPLAY, 0): lambda: drive.mode,
        (obj.POSITION_ACTUAL, 0): lambda: sensors.position,
        (obj.TORQUE_ACTUAL, 0): lambda: drive.torque_actual(sensors.current_a),
        (obj.ADDITIONAL_POSITION, 1): lambda: sensors.load_position,
        (obj.ERROR_CODE, 0): lambda: drive.error_code,
        (obj.ERROR_REGISTER, 0): lambda: drive.error_register,
        (obj.MOTOR_RATED_TORQUE, 0): lambda: drive.rated_torque_mnm,
    }


class _ClockedNmt(NmtSlave):
    """canopen's NMT slave without its heartbeat timer thread: the period is only recorded.

    ``NmtSlave`` sends the 0x1017 heartbeat from a python-can periodic task, on the wall clock
    of its own thread. The emulated drive beats on the rig's clock instead
    (:meth:`_DriveNode.produce_heartbeat`: the SYNC count in lockstep, deterministic; the wall
    clock in real time), so the heartbeat stops when the rig stops, and a fault can silence it.
    """

    def __init__(self, node_id: int, local_node: LocalNode) -> None:
        super().__init__(node_id, local_node)
        self.restarted: bool = False
        """A period was (re)set since the last beat: the next beat comes at once."""
        self.last_beat: float | None = None
        """The rig time of the last beat (None: none since boot-up)."""
        self.silent: bool = False
        """An injected fault: the heartbeat producer falls silent, all else goes on."""

    def start_heartbeat(self, heartbeat_time_ms: int) -> None:
        """Record the producer period (0: off); the next :meth:`_DriveNode.produce_heartbeat` beats."""
        self._heartbeat_time_ms = heartbeat_time_ms
        self.restarted = True

    def stop_heartbeat(self) -> None:
        """No heartbeat until a period is set again."""
        self._heartbeat_time_ms = 0

    def update_heartbeat(self) -> None:
        """The state byte is read when a beat is sent: nothing to update."""

    @property
    def heartbeat_s(self) -> float:
        """The producer period in seconds (0: not producing)."""
        return self._heartbeat_time_ms * 1e-3

    def due(self, now: float) -> int | None:
        """The NMT state byte to beat with if a beat is due at ``now``, else None.

        The first beat after boot-up or after a new period comes at once; then one every
        period from the last (a beat late by a poll is not followed by a burst).
        """
        period = self.heartbeat_s
        if period <= 0 or self._state == 0:
            return None
        if not (self.restarted or self.last_beat is None or now - self.last_beat >= period - 1e-9):
            return None
        self.restarted, self.last_beat = False, now
        return int(self._state)


class _DriveNode(LocalNode):
    """A LocalNode that reports each stored write (LocalNode's write callbacks run before the
    value is stored, so they can refuse it but cannot act on it) and serialises access."""

    def __init__(self, node_id: int, od: Any, after_write: Callable[[int, int], None], lock: threading.RLock):
        super().__init__(node_id, od)
        self.node_id: int = node_id
        # The heartbeat on the rig's clock (not canopen's timer thread); LocalNode registered
        # its own NMT slave's 0x1017 handler already, so it is swapped for the new one's.
        self._write_callbacks.remove(self.nmt.on_write)
        self.nmt: _ClockedNmt = _ClockedNmt(node_id, self)
        self.add_write_callback(self.nmt.on_write)
        self._after_write = after_write
        self._lock = lock

    def produce_heartbeat(self, now: float) -> bool:
        """Send the 0x1017 heartbeat if one is due at ``now`` on the rig's clock; True if sent
        (:meth:`_ClockedNmt.due`; with ``nmt.silent``, an injected fault, it keeps the schedule
        but stays mute)."""
        with self._lock:
            state = self.nmt.due(now) if self.has_network() else None
        if state is None or self.nmt.silent:
            return False
        self.network.send_message(obj.HEARTBEAT_BASE + self.node_id, bytes((state,)))
        return True

    def send_emcy(self, code: int, register: int) -> None:
        """An EMCY (code 0: "error reset"), unless off the network or NMT STOPPED (CiA 301)."""
        if not self.has_network() or self.nmt.state == "STOPPED":
            return
        if code:
            self.emcy.send(code, register)
        else:
            self.emcy.reset(register)

    def get_data(self, index: int, subindex: int, check_readable: bool = False) -> bytes:
        """LocalNode.get_data under the drive's lock."""
        with self._lock:
            return super().get_data(index, subindex, check_readable)

    def set_data(self, index: int, subindex: int, data: bytes, check_writable: bool = False) -> None:
        """LocalNode.set_data under the drive's lock, then the drive's reaction to the value."""
        with self._lock:
            super().set_data(index, subindex, data, check_writable)
            self._after_write(index, subindex)


class Cia402Slave:
    """One drive on a CANopen network (see the module docstring)."""

    def __init__(
        self,
        node_id: int,
        drive: Cia402Drive,
        *,
        clock: Callable[[], float],
        eds: str | Path | None = None,
        lock: threading.RLock | None = None,
        name: str = "",
        sync_timeout_floor_s: float = 0.0,
    ) -> None:
        self.name: str = name or f"node{node_id}"
        self.node_id: int = node_id
        """The CANopen node id."""
        self.lock: threading.RLock = lock if lock is not None else threading.RLock()
        self.clock: Callable[[], float] = clock
        self.drive: Cia402Drive = drive
        od = canopen.import_od(str(eds if eds is not None else obj.eds_path()), node_id)
        self.node: _DriveNode = _DriveNode(node_id, od, self._after_write, self.lock)
        drive.emcy = self.node.send_emcy
        self.supervision: CommSupervisor = CommSupervisor()
        self.counters: SlaveCounters = SlaveCounters()
        self.sensors: Sensors = Sensors()
        self.sync_timeout_floor_s = sync_timeout_floor_s
        self._pending: dict[int, bytes] = {}
        self._tpdo_syncs: dict[int, int] = {}
        self._subscriptions: list[tuple[int, Callable[[int, bytearray, float], None]]] = []
        self._live = _live_objects(drive, self.sensors)
        self.node.add_read_callback(self._read_live)
        self.node.add_write_callback(self._check_write)
        self.rpdo: PdoTable = PdoTable(self.node, receive=True)
        self.tpdo: PdoTable = PdoTable(self.node, receive=False, live=self._live)
        self._configure_supervision()

    @classmethod
    def from_config(
        cls,
        cfg: Config,
        node: DriveNodeConfig,
        *,
        clock: Callable[[], float],
        lock: threading.RLock | None = None,
        sync_timeout_floor_s: float = 0.0,
    ) -> Cia402Slave:
        """The slave for drive ``node`` of a configuration (motor K_t and current limit from it);
        its SYNC deadline is at least ``sync_timeout_floor_s`` (real time: a VM's stalls)."""
        drive = Cia402Drive.from_config(cfg)
        return cls(
            node.node_id,
            drive,
            clock=clock,
            lock=lock,
            name=node.name,
            sync_timeout_floor_s=sync_timeout_floor_s,
        )

    @property
    def nmt_state(self) -> str:
        """The NMT state as canopen names it ('PRE-OPERATIONAL', 'OPERATIONAL', ...)."""
        return str(self.node.nmt.state)

    # --- life cycle --------------------------------------------------------------------------

    def attach(self, network: canopen.Network) -> None:
        """Put the node on ``network`` (before ``network.connect()``); :meth:`boot` once connected."""
        network[self.node_id] = self.node
        # After LocalNode's own NMT handler, so a reset is seen once LocalNode has applied it.
        network.subscribe(obj.NMT_COB_ID, self._on_nmt)
        self._resubscribe()

    def boot(self) -> None:
        """Power-on: boot-up message, NMT PRE-OPERATIONAL (heartbeat starts), SWITCH ON DISABLED."""
        nmt = self.node.nmt
        nmt.send_command(_NMT_RESET_NODE)  # INITIALISING: LocalNode sends the boot-up frame
        nmt.send_command(0x80)  # PRE-OPERATIONAL: LocalNode starts the 0x1017 heartbeat
        with self.lock:
            self.drive.power_up()

    def close(self) -> None:
        """Stop the heartbeat and leave the network's subscriptions (the network stays up)."""
        self.node.nmt.stop_heartbeat()
        if self.node.has_network():
            for cob, cb in self._subscriptions:
                self.node.network.unsubscribe(cob, cb)
            self.node.network.unsubscribe(obj.NMT_COB_ID, self._on_nmt)
        self._subscriptions = []

    # --- the cycle ---------------------------------------------------------------------------

    def on_sync(self, now: float) -> float:
        """SYNC at ``now``: supervision, the held RPDOs, the CST latch; return the motor current."""
        with self.lock:
            operational = self.nmt_state == "OPERATIONAL"
            if operational:
                self.supervision.seen(("sync", 0), now)
            self.check(now)
            if operational:
                for number in sorted(self._pending):
                    self._apply_rpdo(self.rpdo.channels[number - 1], self._pending[number])
            self._pending.clear()
            return self.drive.on_sync()

    def check(self, now: float) -> None:
        """Between SYNCs too (a poll): finish a fault reaction, act on expired deadlines."""
        with self.lock:
            self.drive.begin_cycle()
            for kind, _number in self.supervision.expired(now):
                self.drive.communication_lost(_LOSS_EMCY[kind])

    def latch(self, *, position: int, load_position: int, current_a: float) -> None:
        """Sensor values sampled at this SYNC: own motor encoder, load encoder, motor current."""
        with self.lock:
            self.sensors.position = _int32(position)
            self.sensors.load_position = _int32(load_position)
            self.sensors.current_a = current_a

    def send_tpdos(self, edit: TpdoEdit | None = None) -> None:
        """Send the TPDOs due at this SYNC (NMT OPERATIONAL only; type n = every n-th SYNC), ``edit``-ed."""
        with self.lock:
            if self.nmt_state != "OPERATIONAL":
                return
            frames = []
            for ch in self.tpdo.channels:
                if not (ch.valid and ch.entries):
                    continue
                count = self._tpdo_syncs.get(ch.number, 0) + 1
                self._tpdo_syncs[ch.number] = 0 if count >= ch.trans_type else count
                if count >= ch.trans_type:
                    frames.append((ch.cob_id, self.tpdo.pack(ch)))
        if edit is not None:  # injected faults: (COB-ID, data) of the frames that go out instead
            frames = edit(frames)
        for cob, data in frames:  # outside the lock: a send may block on a full bus
            self.node.network.send_message(cob, data)
            self.counters.tpdos += 1

    # --- object dictionary hooks -------------------------------------------------------------

    def _read_live(self, index: int, subindex: int, od: Any) -> int | None:
        get = self._live.get((index, subindex))
        return None if get is None else get()

    def _check_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        value = od.decode_raw(data)
        if index == obj.MODES_OF_OPERATION and not self.drive.mode_accepted(value):
            raise SdoAbortedError(obj.ABORT_VALUE_RANGE)
        if index == obj.ABORT_CONNECTION_OPTION and not self.drive.abort_option_accepted(value):
            raise SdoAbortedError(obj.ABORT_VALUE_RANGE)
        for table in (self.rpdo, self.tpdo):
            if table.owns(index):
                table.check_write(index, subindex, value)

    def _after_write(self, index: int, subindex: int) -> None:
        value = _stored(self.node, index, subindex)
        if index == obj.CONTROLWORD:
            self.drive.write_controlword(value)
        elif index == obj.MODES_OF_OPERATION:
            self.drive.write_mode(value)
        elif index == obj.TARGET_TORQUE:
            self.drive.write_target_torque(value)
        elif index == obj.ABORT_CONNECTION_OPTION:
            self.drive.abort_option = value
        elif self.rpdo.owns(index) or self.tpdo.owns(index):
            self._reload_pdos()
        elif index in (obj.COMM_CYCLE_PERIOD, obj.CONSUMER_HEARTBEAT):
            self._configure_supervision()
            self._resubscribe()

    # --- PDOs, supervision, subscriptions ----------------------------------------------------

    def _reload_pdos(self) -> None:
        self.rpdo.reload()
        self.tpdo.reload()
        self._tpdo_syncs.clear()
        self._pending.clear()
        self._configure_supervision()
        self._resubscribe()

    def _apply_rpdo(self, ch: PdoChannel, data: bytes) -> None:
        for entry, chunk in self.rpdo.unpack(ch, data):
            try:
                self.node.set_data(entry.index, entry.subindex, chunk, check_writable=True)
            except SdoAbortedError:
                self.counters.rpdo_refused += 1

    def _on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self.lock:
            if self.nmt_state != "OPERATIONAL":
                return  # CiA 301: PDOs only in OPERATIONAL
            ch = next((c for c in self.rpdo.channels if c.valid and c.cob_id == can_id), None)
            if ch is None:
                return
            if len(data) < ch.length:
                self.counters.rpdo_length_errors += 1
                self.node.send_emcy(obj.EMCY_RPDO_LENGTH, obj.ERR_REG_GENERIC | obj.ERR_REG_COMMUNICATION)
                return
            self.supervision.seen(("rpdo", ch.number), self.clock())
            if ch.synchronous:
                self._pending[ch.number] = bytes(data)  # the latest one before the SYNC wins
            else:
                self._apply_rpdo(ch, bytes(data))

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self.lock:
            self.supervision.seen(("heartbeat", can_id - obj.HEARTBEAT_BASE), self.clock())

    def _configure_supervision(self) -> None:
        timeouts = _supervision_timeouts(self.node, self.rpdo.channels, self.sync_timeout_floor_s)
        for kind, by_number in timeouts.items():
            self.supervision.configure(kind, by_number)

    def _resubscribe(self) -> None:
        """Listen to exactly the valid RPDOs' COB-IDs and the consumed heartbeats."""
        if not self.node.has_network():
            return
        net = self.node.network
        for cob, cb in self._subscriptions:
            net.unsubscribe(cob, cb)
        beats = [obj.HEARTBEAT_BASE + n for n in self.supervision.numbers("heartbeat")]
        self._subscriptions = _wanted(self.rpdo.channels, self._on_rpdo, beats, self._on_heartbeat)
        for cob, cb in self._subscriptions:
            net.subscribe(cob, cb)

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) < 2 or data[1] not in (0, self.node_id):
            return
        command = data[0]
        with self.lock:
            if command in (_NMT_RESET_NODE, _NMT_RESET_COMM):
                self._reset(application=command == _NMT_RESET_NODE)
            elif self.nmt_state != "OPERATIONAL":
                # Left OPERATIONAL: no PDOs any more, so no SYNC/RPDO deadlines either.
                self.supervision.disarm("sync")
                self.supervision.disarm("rpdo")
                self._pending.clear()
        if command in (_NMT_RESET_NODE, _NMT_RESET_COMM):
            self.boot()

    def _reset(self, *, application: bool) -> None:
        store = self.node.data_store
        for index in list(store):
            if application or index < 0x2000:
                del store[index]
        if application:
            self.drive.reset()
        self.supervision.disarm()
        self.node.nmt.last_beat = None
        self._reload_pdos()


_Handler = Callable[[int, bytearray, float], None]


def _wanted(
    rpdos: list[PdoChannel], on_rpdo: _Handler, beats: list[int], on_beat: _Handler
) -> list[tuple[int, _Handler]]:
    """The (COB-ID, handler) subscriptions of the valid RPDOs and consumed heartbeats, each once
    (two RPDOs on one COB-ID: one subscription)."""
    wanted = [(c.cob_id, on_rpdo) for c in rpdos if c.valid] + [(cob, on_beat) for cob in beats]
    return list(dict.fromkeys(wanted))


def _stored(node: LocalNode, index: int, subindex: int) -> Any:
    """The value ``node`` holds for an object (decoded as its data type)."""
    entry = node.object_dictionary[index]
    var = entry if isinstance(entry, canopen.objectdictionary.ODVariable) else entry[subindex]
    return var.decode_raw(node.get_data(index, subindex))


def _supervision_timeouts(
    node: LocalNode, rpdos: list[PdoChannel], sync_floor_s: float
) -> dict[str, dict[int, float]]:
    """The deadlines the stored 0x1006, 0x1016 and RPDO event timers ask for, in seconds (a
    SYNC deadline, when there is one, at least ``sync_floor_s``)."""
    heartbeats: dict[int, float] = {}
    for sub in range(1, len(node.object_dictionary[obj.CONSUMER_HEARTBEAT])):
        v = int(_stored(node, obj.CONSUMER_HEARTBEAT, sub))
        producer, ms = (v >> 16) & 0xFF, v & 0xFFFF
        if 0 < producer < 128 and ms:
            heartbeats[producer] = ms * 1e-3
    period_us = int(_stored(node, obj.COMM_CYCLE_PERIOD, 0))
    return {
        "heartbeat": heartbeats,
        "sync": {0: max(SYNC_TIMEOUT_FACTOR * period_us * 1e-6, sync_floor_s) if period_us else 0.0},
        "rpdo": {c.number: c.event_timer_ms * 1e-3 for c in rpdos if c.valid},
    }


def _int32(v: int) -> int:
    """Wrap to INTEGER32 (an encoder count register rolls over, it does not saturate)."""
    return (int(v) + (1 << 31)) % (1 << 32) - (1 << 31)
