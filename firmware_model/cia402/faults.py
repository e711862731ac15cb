"""Faults injected on purpose into the emulated CiA 402 drives (``profile: cia402``, ``faults:``).

:class:`Cia402Faults` carries out the :class:`~dad_hil.fault_spec.FaultSpec` entries whose kind
is in :data:`~dad_hil.fault_spec.CIA402_FAULT_KINDS`, keyed by the session's SYNC count (in
lockstep the controller's cycle index, so each fault happens at the same cycle on every run; a
random one draws from its own generator seeded by ``seed``, re-seeded at every session). It
reuses the native injector's per-fault state (:class:`firmware_model.faults.ActiveFault`), its
cycle events (:func:`~firmware_model.faults.cycle_events`) and its frame faults
(:func:`~firmware_model.faults.apply_frame_fault`). What each kind does to a CiA 402 drive:

* the drive's **TPDO1** (statusword, position actual, torque actual: its feedback): dropped,
  delayed to the next SYNC (sent before that SYNC's own), duplicated, frozen (the first faulty
  frame again and again), corrupted (``mode: dlc`` one byte short; ``mode: value`` a statusword
  of no CiA 402 state, low byte 0x6F), one bit flipped (``bit`` 0-15 the statusword, 16-47 the
  position, 48-63 the torque; or drawn from ``seed``); TPDO2 (the load angle) goes on;
* ``encoder-glitch``: ``encoder: motor`` moves the drive's 0x6064 by ``counts``; ``encoder:
  load`` the load encoder both drives latch (0x60E4:1), or a CiA 406 encoder's position value;
* RPDOs **to** the drive: ``drop-setpoint`` -- the drive never receives them (it holds its
  last target torque; its RPDO1 deadline, the event timer the master sets, trips it with EMCY
  0x8250 and the 0x6007 reaction when the loss lasts longer); ``duplicate-setpoint`` -- each
  arrives twice;
* the drive's protections, which only an injected fault provokes here: ``overcurrent`` -- the
  measured current (0x6077 and the protection's sample) off by ``current_a``; beyond
  :data:`~firmware_model.faults.OVERCURRENT_FACTOR` x the current limit for
  :data:`~firmware_model.faults.OVERCURRENT_SAMPLES` SYNCs in a row the drive trips with EMCY
  0x2310 (continuous over-current) and goes to FAULT; ``supply-sag`` -- the shared supply (both
  motors' voltage limit in the physics) drops to ``voltage_v``, and below
  :data:`~firmware_model.faults.UNDERVOLTAGE_FRACTION` of nominal each drive in OPERATION
  ENABLED trips with EMCY 0x3220 (DC link under-voltage);
* ``reboot``: the drive restarts as on NMT reset node -- boot-up message, NMT PRE-OPERATIONAL,
  SWITCH ON DISABLED, every object at its EDS value; ``heartbeat-silent``: its 0x1017 producer
  is mute for the window, everything else goes on; ``stall``: the drives send nothing (their
  transmit side hangs; they still listen); ``babble`` / ``error-frames``: extra frames at every
  SYNC of the window.

Reordered frames, delayed or reordered RPDOs and bus-off are refused by the config check (see
:data:`~dad_hil.fault_spec.CIA402_FAULT_KINDS`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Final

import can
import numpy as np

from dad_hil.config import Config, CorruptMode, Encoder, FaultKind
from dad_hil.wire.cia402 import RPDO1_BASE, TPDO1_BASE
from firmware_model import physics
from firmware_model.cia402 import objects as obj
from firmware_model.cia402.slave import Cia402Slave
from firmware_model.faults import (
    FRAME_KINDS,
    UNDERVOLTAGE_FRACTION,
    FaultSet,
    apply_frame_fault,
    cycle_events,
)

__all__ = ["EMCY_OVERCURRENT", "EMCY_UNDERVOLTAGE", "UNDEFINED_STATE", "Cia402Faults"]

EMCY_OVERCURRENT: Final = 0x2310
"""CiA 402 EMCY: continuous over-current (device output side)."""
EMCY_UNDERVOLTAGE: Final = 0x3220
"""CiA 402 EMCY: DC link under-voltage."""
UNDEFINED_STATE: Final = 0x6F
"""A statusword low byte no CiA 402 state has (``corrupt-feedback`` with ``mode: value``)."""
_FRAME_KINDS: Final = FRAME_KINDS - {FaultKind.REORDER_FEEDBACK}  # refused by the config check
NMT_COB_ID: Final = 0x000
NMT_RESET_NODE: Final = 0x81
_ERR_REG_CURRENT: Final = 0x02
_ERR_REG_VOLTAGE: Final = 0x04


class Cia402Faults(FaultSet):
    """The configured faults of one emulated CiA 402 rig (see the module docstring)."""

    def __init__(self, cfg: Config, slaves: Sequence[Cia402Slave], params: np.ndarray) -> None:
        super().__init__(cfg, len(slaves), params)
        self._slaves = slaves
        self._load_cpr = cfg.rig.sensors.load_encoder_cpr
        self.injected = 0
        self.reset()

    def begin(self, k: int) -> bool:
        """SYNC ``k`` arrives: reboots, the supply (an under-voltage trip), the silent heartbeats,
        the extra frames (babble, error frames: another node's, sent at once, a stall does not
        mute them); whether the drives are stalled (send nothing) now."""
        ev = cycle_events(self._faults, k, self._supply_v, self._reboot)
        self._params[physics.P_VS] = ev.supply_v
        if ev.supply_v < UNDERVOLTAGE_FRACTION * self._supply_v:
            for s in self._slaves:
                self._trip(s, EMCY_UNDERVOLTAGE, _ERR_REG_VOLTAGE)
        for j, s in enumerate(self._slaves):
            s.node.nmt.silent = any(
                f.spec.kind == FaultKind.HEARTBEAT_SILENT and f.drive == j and f.on(k) for f in self._faults
            )
        self.injected += len(ev.extra)
        bus = self._slaves[0].node.network.bus
        for msg in ev.extra:
            if bus is not None:
                bus.send(msg)
        return ev.muted

    def _reboot(self, j: int) -> None:
        """Drive ``j`` restarts as on NMT reset node (the rig's network dispatches one to it)."""
        node = self._slaves[j].node
        node.network.notify(NMT_COB_ID, bytearray((NMT_RESET_NODE, node.node_id)), 0.0)
        self.injected += 1

    def _trip(self, s: Cia402Slave, code: int, register: int) -> None:
        """A protection of drive ``s`` trips (only while it makes torque: a drive already off has
        nothing to protect)."""
        if s.drive.machine.operation_enabled:
            s.drive.trip(code, obj.ERR_REG_GENERIC | register)
            self.injected += 1

    def sensors(self, k: int, j: int, position: int, load: int, current_a: float) -> tuple[int, int, float]:
        """Drive ``j``'s latch at SYNC ``k`` as it measures it (motor, load counts, current):
        glitched encoders, an over-current offset; its over-current protection acts on it."""
        for f in self._faults:
            if f.drive != j or not f.on(k):
                continue
            if f.spec.kind == FaultKind.ENCODER_GLITCH and f.spec.encoder == Encoder.MOTOR:
                position += f.spec.counts
                self.injected += 1
        current_a += self._overcurrent_offset(k, j)
        load += self.load_counts(k)
        if self._over_current(j, current_a):
            self._trip(self._slaves[j], EMCY_OVERCURRENT, _ERR_REG_CURRENT)
        return position, load, current_a

    def load_counts(self, k: int) -> int:
        """The load encoder's error in counts at SYNC ``k`` (``encoder-glitch``, ``encoder: load``;
        whichever drive the entry names: both latch the one encoder)."""
        return sum(
            f.spec.counts
            for f in self._faults
            if f.spec.kind == FaultKind.ENCODER_GLITCH and f.spec.encoder == Encoder.LOAD and f.on(k)
        )

    def load_rad(self, k: int) -> float:
        """The CiA 406 load encoder's error in rad at SYNC ``k`` (a load glitch)."""
        counts = self.load_counts(k)
        self.injected += counts != 0
        return counts * 2.0 * np.pi / self._load_cpr

    def tpdos(self, k: int, j: int, frames: list[tuple[int, bytes]]) -> list[tuple[int, bytes]]:
        """Drive ``j``'s TPDOs (COB-ID, data) at SYNC ``k`` as the faults leave them: TPDO1 (its
        feedback) damaged, dropped, held or added (a stall mutes the rig's network, not these)."""
        tpdo1 = TPDO1_BASE + self._slaves[j].node_id
        hit = [can.Message(arbitration_id=c, data=d, is_extended_id=False) for c, d in frames if c == tpdo1]
        for f in self._faults:
            if f.drive == j and f.spec.kind in _FRAME_KINDS:
                hit, injected = apply_frame_fault(f, k, hit, _corrupt)
                self.injected += injected
        return [(c, d) for c, d in frames if c != tpdo1] + [(m.arbitration_id, bytes(m.data)) for m in hit]

    def latch(
        self, k: int, counts: tuple[int, int, int], currents: tuple[float, float]
    ) -> tuple[float, float]:
        """SYNC ``k``'s sensors (load, motor 1, motor 2 counts; motor currents) latched into the
        drives as they measure them (:meth:`sensors`); the currents they apply after it (a
        protection that tripped on this latch applies none)."""
        load, *motors = counts
        for j, (s, m, cur) in enumerate(zip(self._slaves, motors, currents, strict=True)):
            position, load_position, current = self.sensors(k, j, m, load, cur)
            s.latch(position=position, load_position=load_position, current_a=current)
        return self._slaves[0].drive.current_a, self._slaves[1].drive.current_a

    def rpdo_deliveries(self, k: int, can_id: int) -> int:
        """How often a frame ``can_id`` arriving after SYNC ``k`` reaches the drives: an RPDO1
        under :meth:`deliveries`, once for anything else."""
        for j, s in enumerate(self._slaves):
            if can_id == RPDO1_BASE + s.node_id:
                return self.deliveries(k, j)
        return 1

    def deliveries(self, k: int, j: int) -> int:
        """How often an RPDO to drive ``j`` arriving after SYNC ``k`` reaches it: 0 (lost), 1, 2."""
        times = 1
        for f in self._faults:
            if f.drive != j:
                continue
            if f.spec.kind == FaultKind.DROP_SETPOINT and f.hits(k):
                self.injected += 1
                return 0
            if f.spec.kind == FaultKind.DUPLICATE_SETPOINT and f.hits(k):
                self.injected += 1
                times = 2
        return times


def _corrupt(msg: can.Message, mode: CorruptMode) -> can.Message:
    """A damaged TPDO1: one byte short, or a statusword of no CiA 402 state."""
    data = bytearray(msg.data)
    if mode == CorruptMode.DLC:
        del data[-1]
    else:
        data[0] = UNDEFINED_STATE
    return can.Message(arbitration_id=msg.arbitration_id, data=bytes(data), is_extended_id=False)
