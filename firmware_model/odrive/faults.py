"""Faults injected on purpose into the emulated ODrive axes (``profile: odrive``, ``faults:``).

:class:`OdriveFaults` carries out the :class:`~dad_hil.fault_spec.FaultSpec` entries whose kind
is in :data:`~dad_hil.fault_spec.ODRIVE_FAULT_KINDS`, keyed by the rig's latch index (in lockstep
the controller's cycle index, so each fault happens at the same cycle on every run; a random one
draws from its own generator seeded by ``seed``, re-seeded at every session). It reuses the
native injector's per-fault state (:class:`firmware_model.faults.ActiveFault`) and its frame
helpers. What each kind does to an axis that speaks CAN Simple:

* the axis's **Get_Encoder_Estimates** (its feedback): dropped, delayed to the next latch (sent
  before that latch's own), duplicated, corrupted (``mode: dlc`` one byte short, ``mode: value``
  a NaN position), frozen (the first faulty frame sent again and again, bytes and all), one bit
  flipped (``bit``, or drawn from ``seed``); ``encoder-glitch`` with ``encoder: motor`` moves the
  axis's position by ``counts``, with ``encoder: load`` the CiA 406 encoder's position value;
* frames **to** the axis (``drop-setpoint``): the axis hears nothing of the controller while it
  is hit (torques and RTRs alike: in 0.5.x any frame feeds the watchdog), so a burst longer than
  ``firmware.watchdog_s`` trips WATCHDOG_TIMER_EXPIRED; ``duplicate-setpoint``: each
  Set_Input_Torque arrives twice;
* the axis's protections, which only an injected fault provokes here: ``overcurrent`` -- the
  measured current (Get_Iq's Iq_Measured and the protection's sample) off by ``current_a``; beyond
  :data:`~firmware_model.faults.OVERCURRENT_FACTOR` x the current limit for
  :data:`~firmware_model.faults.OVERCURRENT_SAMPLES` latches in a row the axis sets motor error
  CURRENT_LIMIT_VIOLATION, axis error MOTOR_FAILED and goes IDLE; ``supply-sag`` -- the shared DC
  bus (both motors' voltage limit in the physics) drops to ``voltage_v``, and below
  :data:`~firmware_model.faults.UNDERVOLTAGE_FRACTION` of nominal every axis in closed loop
  disarms as firmware 0.5.x does on DC bus under-voltage (the board's error; the motor's
  SYSTEM_LEVEL, the axis's MOTOR_FAILED), IDLE;
* ``reboot``: the axis's board restarts -- IDLE, no errors, the controller mode back to its
  default, torque 0 (its next Heartbeat says IDLE); ``heartbeat-silent``: the axis's Heartbeat
  stops for the window, everything else goes on; ``stall``: the axes send nothing (the board's
  transmit side hangs; they still listen); ``babble`` / ``error-frames``: extra frames at every
  latch of the window.

The CAN Simple kinds not listed (reordering, bus-off) are refused by the config check.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from typing import Final

import can

from dad_hil.config import Config, CorruptMode, Encoder, FaultKind
from dad_hil.transport.link import Link
from dad_hil.wire import odrive as w
from firmware_model import physics
from firmware_model.faults import (
    FRAME_KINDS,
    UNDERVOLTAGE_FRACTION,
    FaultSet,
    MutableLink,
    apply_frame_fault,
    cycle_events,
)
from firmware_model.odrive.axis import OdriveAxis
from firmware_model.plant import Plant

__all__ = ["CURRENT_LIMIT_VIOLATION", "MOTOR_FAILED", "SYSTEM_LEVEL", "OdriveFaults"]

MOTOR_FAILED: Final = 0x40
"""Axis error: the motor reported an error (read it with Get_Motor_Error)."""
CURRENT_LIMIT_VIOLATION: Final = 0x1000
"""Motor error: the measured current beyond the limit and its margin."""
SYSTEM_LEVEL: Final = 0x1000000
"""Motor error: disarmed by a board-level error (0.5.x: DC bus under-voltage is the board's)."""
SYNC_ID: Final = 0x080
"""The CiA 406 encoder latches its position value on the SYNC."""

_FRAME_KINDS: Final = FRAME_KINDS - {FaultKind.REORDER_FEEDBACK}  # reordering: refused by the config check


class OdriveFaults(FaultSet):
    """The configured faults of one emulated ODrive rig (see the module docstring)."""

    def __init__(self, cfg: Config, axes: Sequence[OdriveAxis], plant: Plant, link: Link) -> None:
        if not isinstance(link, MutableLink):
            raise TypeError("faults need the rig's MutableLink (a stall mutes it)")
        super().__init__(cfg, len(axes), plant.params, link)
        self._axes = axes
        self._link: MutableLink = link
        self._index = {a.node: j for j, a in enumerate(axes)}
        self.offset_a = [0.0] * len(axes)
        """Each axis's error of the measured current now (``overcurrent``)."""
        self.injected = 0
        self.reset()

    def reset(self) -> None:
        """A new session (:meth:`FaultSet.reset`), no current error."""
        super().reset()
        self.offset_a = [0.0] * len(self._axes)

    def latch(self, k: int, i1: float, i2: float, m1: int, m2: int) -> tuple[float, float, int, int]:
        """The sensors latched at ``k`` (currents, motor counts) as the axes measure them, after
        this latch's reboots, supply and stalls (:meth:`begin`, whose extra frames go out first)."""
        for extra in self.begin(k):
            self._link.send(extra)
        i1, i2 = self.measured(k, 0, i1), self.measured(k, 1, i2)
        return i1, i2, self.motor_counts(k, 0, m1), self.motor_counts(k, 1, m2)

    def send(self, k: int, msg: can.Message) -> None:
        """Send an axis's frame at latch ``k`` as the faults leave it: its estimates damaged,
        dropped or added, its Heartbeat muted (``heartbeat-silent``); a stall mutes all."""
        node, cmd = w.split_id(msg.arbitration_id)
        j = self._index.get(node)
        frames = [msg]
        if j is not None and cmd == w.HEARTBEAT and self.silent(k, j):
            frames = []
        elif j is not None and cmd == w.ENCODER_ESTIMATES:
            frames = self.estimates(k, j, msg)
        for frame in frames:
            self._link.send(frame)

    def begin(self, k: int) -> list[can.Message]:
        """Latch ``k`` starts: reboots, the supply, stalls; the extra frames to send first."""
        ev = cycle_events(self._faults, k, self._supply_v, self._reboot)
        self._params[physics.P_VS] = ev.supply_v
        if ev.supply_v < UNDERVOLTAGE_FRACTION * self._supply_v:
            for axis in self._axes:
                if axis.closed_loop:
                    self._trip(axis, SYSTEM_LEVEL)
        self._link.muted = ev.muted
        self.injected += len(ev.extra)
        return ev.extra

    def _reboot(self, j: int) -> None:
        self._axes[j].reboot()
        self.injected += 1

    def _trip(self, axis: OdriveAxis, motor_error: int) -> None:
        axis.motor_error |= motor_error
        axis.axis_error |= MOTOR_FAILED
        axis.fail()
        self.injected += 1

    def silent(self, k: int, j: int) -> bool:
        """Whether axis ``j``'s Heartbeat is muted at latch ``k`` (``heartbeat-silent``)."""
        return any(
            f.spec.kind == FaultKind.HEARTBEAT_SILENT and f.drive == j and f.on(k) for f in self._faults
        )

    def motor_counts(self, k: int, j: int, counts: int) -> int:
        """Axis ``j``'s encoder counts as it reports them at latch ``k`` (a motor glitch)."""
        for f in self._faults:
            glitch = f.spec.kind == FaultKind.ENCODER_GLITCH and f.spec.encoder == Encoder.MOTOR
            if glitch and f.drive == j and f.on(k):
                counts += f.spec.counts
                self.injected += 1
        return counts

    def load_rad(self, k: int, msg: can.Message) -> float:
        """The CiA 406 encoder's error in rad as it latches on ``msg``, the SYNC of cycle ``k``
        (a load glitch; 0 for any other frame)."""
        if msg.arbitration_id != SYNC_ID:
            return 0.0
        offset = 0
        for f in self._faults:
            if f.spec.kind == FaultKind.ENCODER_GLITCH and f.spec.encoder == Encoder.LOAD and f.on(k):
                offset += f.spec.counts
                self.injected += 1
        return offset * 2.0 * math.pi / self._cfg.rig.sensors.load_encoder_cpr

    def measured(self, k: int, j: int, current_a: float) -> float:
        """Axis ``j``'s measured current at latch ``k`` (over-current: off); its protection acts."""
        offset = self._overcurrent_offset(k, j)
        self.offset_a[j] = offset
        measured = current_a + offset
        axis = self._axes[j]
        if self._over_current(j, measured) and axis.closed_loop:
            self._trip(axis, CURRENT_LIMIT_VIOLATION)
        return measured

    def deliveries(self, k: int, j: int, msg: can.Message) -> int:
        """How often ``msg``, a frame to axis ``j`` arriving at latch ``k``, reaches it: 0 (lost),
        1, or 2 (a duplicated Set_Input_Torque)."""
        torque = not msg.is_remote_frame and w.split_id(msg.arbitration_id)[1] == w.SET_INPUT_TORQUE
        times = 1
        for f in self._faults:
            if f.drive != j:
                continue
            if f.spec.kind == FaultKind.DROP_SETPOINT and f.hits(k):
                self.injected += 1
                return 0
            if torque and f.spec.kind == FaultKind.DUPLICATE_SETPOINT and f.hits(k):
                self.injected += 1
                times = 2
        return times

    def estimates(self, k: int, j: int, msg: can.Message) -> list[can.Message]:
        """The Get_Encoder_Estimates frames axis ``j`` sends at latch ``k`` for ``msg``."""
        frames = [msg]
        for f in self._faults:
            if f.drive == j and f.spec.kind in _FRAME_KINDS:
                frames, injected = apply_frame_fault(f, k, frames, _corrupt)
                self.injected += injected
        return frames


def _corrupt(msg: can.Message, mode: CorruptMode) -> can.Message:
    """A damaged estimate: one byte short, or a NaN position (a float32 no encoder gives)."""
    data = bytearray(msg.data)
    if mode == CorruptMode.DLC:
        del data[-1]
    else:
        data[0:4] = struct.pack("<f", float("nan"))
    return can.Message(arbitration_id=msg.arbitration_id, data=bytes(data), is_extended_id=False)
