"""Faults injected on purpose into the emulated rig (the config's ``faults:``, ``--fault``).

:class:`FaultInjector` carries out the :class:`~dad_hil.fault_spec.FaultSpec` entries of a
config at the SYNC cycle they name, in the session's cycle index (the controller's cycle), so
in lockstep each fault happens at the same cycle on every run; a random one (``probability``
< 1) draws from its own generator seeded by its ``seed``, re-seeded at every session.

The :class:`~firmware_model.emulator.Emulator` builds an injector only when the config lists
faults; without one, each hook is a single ``is None`` test per SYNC (the no-fault path costs
nothing measurable, ``benchmarks/bench_loop.py``). What each kind does:

* frame faults on the drive's FEEDBACK (:meth:`FaultInjector.feedback`): dropped, delayed one
  cycle, duplicated, corrupted (DLC one short, or a state value the DBC does not define),
  frozen (the frame of the first faulty cycle is sent again, cycle counter and all), and the
  load-encoder glitch (the reported load counts jump by ``counts``);
* the drive's protections, which only an injected fault can provoke here (the emulated current
  loop clamps at the limit and the supply is ideal): over-current -- the measured current off
  by ``current_a``, beyond :data:`OVERCURRENT_FACTOR` x the current limit for
  :data:`OVERCURRENT_SAMPLES` SYNCs in a row trips OVERCURRENT; supply sag -- the shared supply
  (both motors' voltage limit in the physics) drops to ``voltage_v``, and every drive trips
  UNDERVOLTAGE while it is below :data:`UNDERVOLTAGE_FRACTION` of the nominal supply;
* reordered FEEDBACK (two cycles swapped: the frame of a hit cycle goes out after the next
  cycle's own) and a flipped bit (one payload bit, drawn from the seeded generator, inverted:
  a corrupted sender, since CAN's CRC catches bit errors on the wire);
* SETPOINT faults, controller to drive (:meth:`FaultInjector.setpoints`): dropped (the drive
  never receives it, so it holds its pending setpoint, and its watchdog trips WATCHDOG when the
  loss lasts longer), delayed (it arrives just before the next cycle's own, late, and is
  replaced by it), duplicated, reordered (it arrives just after the next cycle's own: the drive
  ignores a setpoint older than one it took since the SYNC, so it never applies the older value);
* a reboot: the drive's firmware restarts (DISABLED, boot-up STATUS);
* a stall: the emulator sends nothing for the duration (:class:`MutableLink` mutes its
  transmit side; it still takes frames, so its drives obey a DISABLE);
* a babbling node and error-frame bursts: extra frames at every SYNC of the window (on a
  python-can virtual bus there is no arbitration: they load the controller's receive path);
* reordered drives: the drive's FEEDBACK goes out after the other drive's of the same cycle;
* bus-off: the drive's CAN controller leaves the bus -- its frames (FEEDBACK, STATUS) are lost
  (:attr:`MutableLink.muted_ids`) and it hears nothing (:meth:`FaultInjector.deaf`), and its
  firmware trips BUS_OFF at once (zero current: a drive cut off from its master must not hold a
  setpoint it can no longer be told to drop); with ``recover`` it rejoins after the duration,
  still in FAULT, and its STATUS says so; without, it stays off for the rest of the session.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Final

import can
import numpy as np

from dad_hil.config import Config, CorruptMode, Encoder, FaultKind, FaultSpec
from dad_hil.transport.link import Link
from dad_hil.wire.protocol import (
    CommandFrame,
    DriveState,
    FaultCode,
    MessageKind,
    Protocol,
    SetpointFrame,
)
from firmware_model import physics
from firmware_model.drive import DriveFirmware

if TYPE_CHECKING:
    from firmware_model.emulator import EmulatorStats

__all__ = [
    "FRAME_KINDS",
    "OVERCURRENT_FACTOR",
    "OVERCURRENT_SAMPLES",
    "UNDERVOLTAGE_FRACTION",
    "ActiveFault",
    "CycleEvents",
    "FaultInjector",
    "MutableLink",
    "apply_frame_fault",
    "copy_frame",
    "cycle_events",
    "fault_window",
    "flip_bit",
    "noise_frames",
]

OVERCURRENT_FACTOR: Final = 1.5
"""The over-current protection's level, times the drive's current limit (the current loop
never goes past the limit itself, so only a measurement or power-stage fault gets there)."""
OVERCURRENT_SAMPLES: Final = 3
"""SYNC samples in a row above the level before the drive trips (a filter against one bad sample)."""
UNDERVOLTAGE_FRACTION: Final = 0.75
"""The under-voltage threshold, times the nominal supply."""
_SETPOINT_KINDS: Final = frozenset(
    {
        FaultKind.DROP_SETPOINT,
        FaultKind.DELAY_SETPOINT,
        FaultKind.DUPLICATE_SETPOINT,
        FaultKind.REORDER_SETPOINT,
    }
)
FRAME_KINDS: Final = frozenset(
    {
        FaultKind.DROP_FEEDBACK,
        FaultKind.DELAY_FEEDBACK,
        FaultKind.DUPLICATE_FEEDBACK,
        FaultKind.CORRUPT_FEEDBACK,
        FaultKind.FROZEN_FEEDBACK,
        FaultKind.REORDER_FEEDBACK,
        FaultKind.FLIP_BIT,
    }
)


class MutableLink(Link):
    """The emulator's :class:`Link` when faults are configured: :attr:`muted` swallows every send
    (a stalled transmit side), :attr:`muted_ids` the frames of those ids (a drive off the bus),
    counted in :attr:`muted_frames`."""

    muted: bool = False
    muted_ids: frozenset[int] = frozenset()
    muted_frames: int = 0

    def send(self, msg: can.Message, deadline: float | None = None) -> bool:
        """As :meth:`Link.send`, unless muted (then the frame is lost, and said to be sent)."""
        if self.muted or msg.arbitration_id in self.muted_ids:
            self.muted_frames += 1
            return True
        return super().send(msg, deadline)


@dataclass
class ActiveFault:
    """One configured fault and its state in the current session (also the ODrive rig's,
    :mod:`firmware_model.odrive.faults`)."""

    spec: FaultSpec
    drive: int
    """Index of the drive it hits (0 or 1)."""
    first: int
    end: int
    rng: np.random.Generator = field(init=False)
    fired: bool = False
    held: can.Message | None = None
    """Delayed: the frame to send next cycle; frozen: the frame sent again and again."""
    held_setpoint: SetpointFrame | None = None
    """Delayed or reordered SETPOINT: the one the drive receives with the next."""

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.spec.seed)

    def on(self, k: int) -> bool:
        return self.first <= k < self.end

    def hits(self, k: int) -> bool:
        """In the window and, for a random fault, drawn this time."""
        if not self.on(k):
            return False
        p = self.spec.probability
        return p >= 1.0 or float(self.rng.random()) < p


class FaultSet:
    """What the fault injectors of every drive profile share (native :class:`FaultInjector`,
    :mod:`firmware_model.cia402.faults`, :mod:`firmware_model.odrive.faults`): the configured
    faults, armed again for each session, the supply they sag, and each drive's over-current
    protection, which counts its samples beyond the trip level."""

    def __init__(
        self, cfg: Config, n_drives: int, params: np.ndarray, link: MutableLink | None = None
    ) -> None:
        self._cfg, self._params, self._link = cfg, params, link
        self._n_drives = n_drives
        self._supply_v = cfg.rig.drive.supply_voltage_v
        self._oc_level = OVERCURRENT_FACTOR * cfg.rig.drive.current_limit_a
        names = [d.name for d in cfg.drives]
        self._specs = [(s, names.index(s.drive) if s.drive else 0) for s in cfg.faults]
        self._faults: list[ActiveFault] = []
        self._oc_run = [0] * n_drives

    def reset(self) -> None:
        """A new session: every fault armed again, every generator re-seeded, the supply whole,
        the link unmuted."""
        period = self._cfg.control.period_s
        self._faults = [ActiveFault(s, i, *fault_window(s, period)) for s, i in self._specs]
        self._oc_run = [0] * self._n_drives
        self._params[physics.P_VS] = self._supply_v
        if self._link is not None:
            self._link.muted = False

    def _over_current(self, j: int, measured_a: float) -> bool:
        """Drive ``j``'s protection sees this sample's measured current: whether it has been
        beyond the trip level for :data:`OVERCURRENT_SAMPLES` samples in a row now."""
        self._oc_run[j] = self._oc_run[j] + 1 if abs(measured_a) > self._oc_level else 0
        return self._oc_run[j] >= OVERCURRENT_SAMPLES

    def _overcurrent_offset(self, k: int, j: int) -> float:
        """The error ``overcurrent`` faults add to drive ``j``'s measured current at ``k`` (A)."""
        offset = 0.0
        for f in self._faults:
            if f.drive == j and f.spec.kind == FaultKind.OVERCURRENT and f.on(k):
                offset += f.spec.current_a or 2.0 * self._cfg.rig.drive.current_limit_a
                self.injected += 1
        return offset

    injected: int
    """Faulty events carried out (frames damaged, dropped or added; trips; reboots)."""


class FaultInjector(FaultSet):
    """The configured faults of one emulator (see the module docstring)."""

    def __init__(
        self,
        cfg: Config,
        protocol: Protocol,
        drives: tuple[DriveFirmware, ...],
        params: np.ndarray,
        link: MutableLink,
        stats: EmulatorStats,
    ) -> None:
        super().__init__(cfg, len(drives), params, link)
        self._protocol, self._drives, self._stats = protocol, drives, stats
        self._link: MutableLink = link
        self.reset()

    @classmethod
    def build(
        cls,
        cfg: Config,
        protocol: Protocol,
        drives: tuple[DriveFirmware, ...],
        params: np.ndarray,
        link: Link,
        stats: EmulatorStats,
    ) -> FaultInjector | None:
        """The injector of an emulator: None without ``cfg.faults`` (then nothing is hooked),
        else one on ``link`` (a :class:`MutableLink`), counting into ``stats.faults_injected``."""
        if not cfg.faults:
            return None
        if not isinstance(link, MutableLink):
            raise TypeError("faults need the emulator's MutableLink (a stall mutes it)")
        return cls(cfg, protocol, drives, params, link, stats)

    @property
    def injected(self) -> int:
        """Faulty events carried out (frames damaged, dropped or added; trips; reboots)."""
        return self._stats.faults_injected

    @injected.setter
    def injected(self, n: int) -> None:
        self._stats.faults_injected = n

    def cycle(
        self, k: int, load: int, motors: tuple[int, int], currents: Sequence[float], cycle: int
    ) -> None:
        """Session cycle ``k``'s faults and FEEDBACK frames, after the sensor latch (``load``
        counts, each drive's motor counts and current), for the FEEDBACK cycle field ``cycle``."""
        link, stats = self._link, self._stats
        for extra in self._begin(k):
            link.send(extra)
        frames = [
            self.feedback(k, i, d, (load, motor, current), cycle)
            for i, (d, motor, current) in enumerate(zip(self._drives, motors, currents, strict=True))
        ]
        for i in self._send_order(k):
            for msg in frames[i]:
                if link.send(msg):
                    stats.feedback_frames += 1

    def _send_order(self, k: int) -> list[int]:
        """The drives' FEEDBACK order this cycle: a ``reorder-drives`` drive goes last."""
        order = list(range(len(self._drives)))
        for f in self._faults:
            if f.spec.kind == FaultKind.REORDER_DRIVES and f.hits(k):
                order.remove(f.drive)
                order.append(f.drive)
                self.injected += 1
        return order

    def _begin(self, k: int) -> list[can.Message]:
        """Session cycle ``k`` starts: reboots, sags, stalls, bus-off; the extra frames (babble,
        error frames) to send first."""
        ev = cycle_events(self._faults, k, self._supply_v, self._reboot)
        off: set[int] = set()
        for f in ev.bus_off:
            off |= self._bus_off(f)
        self._params[physics.P_VS] = ev.supply_v
        if ev.supply_v < UNDERVOLTAGE_FRACTION * self._supply_v:
            for d in self._drives:
                if d.state == DriveState.ENABLED:
                    d.trip(FaultCode.UNDERVOLTAGE)
                    self.injected += 1
        self._link.muted = ev.muted
        self._link.muted_ids = frozenset(off)
        self.injected += len(ev.extra)
        return ev.extra

    def _reboot(self, i: int) -> None:
        self._drives[i].reboot()
        self.injected += 1

    def _bus_off(self, f: ActiveFault) -> set[int]:
        """A bus-off cycle of ``f``'s drive: the trip on its first, and the ids it cannot send."""
        drive = self._drives[f.drive]
        if not f.fired:
            f.fired = True
            drive.trip(FaultCode.BUS_OFF)
            self.injected += 1
        node = drive.node_id
        return {self._protocol.frame_id(kind, node) for kind in (MessageKind.FEEDBACK, MessageKind.STATUS)}

    def deaf(self, k: int, node: int) -> bool:
        """Whether drive ``node`` is off the bus in session cycle ``k`` (it hears nothing)."""
        return any(
            f.spec.kind == FaultKind.BUS_OFF and f.on(k) and self._drives[f.drive].node_id == node
            for f in self._faults
        )

    def feedback(
        self, k: int, i: int, drive: DriveFirmware, sample: tuple[int, int, float], cycle: int
    ) -> list[can.Message]:
        """The FEEDBACK frames drive ``i`` sends at session cycle ``k`` for its latched
        ``sample`` (load counts, motor counts, current): none, one or more."""
        load, motor, current = sample
        for f in self._faults:
            if f.drive != i or not f.on(k):
                continue
            if f.spec.kind == FaultKind.ENCODER_GLITCH:
                if f.spec.encoder == Encoder.MOTOR:
                    motor += f.spec.counts
                else:
                    load += f.spec.counts
                self.injected += 1
            elif f.spec.kind == FaultKind.OVERCURRENT:
                current += f.spec.current_a or 2.0 * drive.current_limit_a
                self.injected += 1
        self._protect(i, drive, current)
        frames = [self._protocol.feedback(drive.node_id, load, motor, current, cycle, drive.state)]
        for f in self._faults:
            if f.drive == i and f.spec.kind in FRAME_KINDS:
                frames = self._frame_fault(f, k, frames)
        return frames

    def loses(self, k: int, frame: object) -> bool:
        """Whether a COMMAND ``frame`` arriving in session cycle ``k`` never reaches its drive
        (the drive is off the bus)."""
        return isinstance(frame, CommandFrame) and self.deaf(k, frame.node)

    def setpoints(self, k: int, frame: SetpointFrame) -> list[SetpointFrame]:
        """The SETPOINTs drive ``frame.node`` receives now, in order, as ``frame`` arrives in
        session cycle ``k``: none (lost, or held for later), ``frame``, or with a held one."""
        if self.deaf(k, frame.node):
            return []
        i = next(j for j, d in enumerate(self._drives) if d.node_id == frame.node)
        frames = [frame]
        for f in self._faults:
            if f.drive != i or f.spec.kind not in _SETPOINT_KINDS:
                continue
            kind, late = f.spec.kind, f.held_setpoint
            f.held_setpoint = None
            if f.hits(k):
                self.injected += 1
                if kind == FaultKind.DROP_SETPOINT:
                    return []
                if kind == FaultKind.DUPLICATE_SETPOINT:
                    frames = [*frames, frame]
                    continue
                f.held_setpoint, frames = frame, []  # delayed or reordered: it comes with the next
            if late is not None:
                # Delayed: before the next cycle's own (late, then replaced); reordered: after it.
                frames = [late, *frames] if kind == FaultKind.DELAY_SETPOINT else [*frames, late]
        return frames

    def _protect(self, i: int, drive: DriveFirmware, measured: float) -> None:
        """The over-current protection on the measured current of this SYNC's sample."""
        if self._over_current(i, measured) and drive.state == DriveState.ENABLED:
            drive.trip(FaultCode.OVERCURRENT)
            self.injected += 1

    def _frame_fault(self, f: ActiveFault, k: int, frames: list[can.Message]) -> list[can.Message]:
        """Apply one frame fault to this cycle's frames."""
        frames, injected = apply_frame_fault(f, k, frames)
        self.injected += injected
        return frames


@dataclass
class CycleEvents:
    """What a cycle's start brings (:func:`cycle_events`)."""

    supply_v: float
    """The supply now (the lowest sag on; the nominal one else)."""
    muted: bool = False
    """A stall: the emulator sends nothing."""
    extra: list[can.Message] = field(default_factory=list)
    """Babble and error frames to send first."""
    bus_off: list[ActiveFault] = field(default_factory=list)
    """The bus-off faults on."""


def cycle_events(
    faults: Sequence[ActiveFault], k: int, supply_v: float, reboot: Callable[[int], None]
) -> CycleEvents:
    """The start of cycle ``k`` under ``faults`` (native drives and ODrive axes alike): each
    ``reboot`` fault's drive index handed to ``reboot`` once, at its first cycle; the supply under
    the sags on (nominal ``supply_v``), the stall, the extra frames and the bus-off faults on."""
    ev = CycleEvents(supply_v)
    for f in faults:
        kind = f.spec.kind
        if kind == FaultKind.REBOOT and not f.fired and k >= f.first:
            f.fired = True
            reboot(f.drive)
        elif not f.on(k):
            continue
        elif kind == FaultKind.BUS_OFF:
            ev.bus_off.append(f)
        elif kind == FaultKind.SUPPLY_SAG:
            ev.supply_v = min(ev.supply_v, f.spec.voltage_v or 0.5 * supply_v)
        elif kind == FaultKind.STALL:
            ev.muted = True
        elif kind in (FaultKind.BABBLE, FaultKind.ERROR_FRAMES):
            ev.extra += noise_frames(f.spec)
    return ev


def apply_frame_fault(
    f: ActiveFault,
    k: int,
    frames: list[can.Message],
    corrupt: Callable[[can.Message, CorruptMode], can.Message] | None = None,
) -> tuple[list[can.Message], int]:
    """One frame fault (:data:`FRAME_KINDS`) applied to a cycle's frames of its drive: (the frames
    that go out, faulty events carried out). ``corrupt`` damages a frame (default: the native
    FEEDBACK's :func:`corrupt_frame`; the ODrive rig has its own)."""
    kind = f.spec.kind
    if kind == FaultKind.DELAY_FEEDBACK:
        late, f.held = f.held, None
        hit = f.hits(k) and bool(frames)
        if hit:
            f.held, frames = frames[-1], frames[:-1]
        return (frames if late is None else [late, *frames]), int(hit)
    if kind == FaultKind.REORDER_FEEDBACK:
        return _reorder(f, k, frames)
    if kind == FaultKind.FROZEN_FEEDBACK:
        if not f.on(k) or not frames:
            return frames, 0
        if f.held is None:
            f.held = frames[-1]
        return [*frames[:-1], copy_frame(f.held)], 1
    if not frames or not f.hits(k):
        return frames, 0
    if kind == FaultKind.DROP_FEEDBACK:
        return frames[:-1], 1
    if kind == FaultKind.DUPLICATE_FEEDBACK:
        return [*frames, copy_frame(frames[-1])], 1
    if kind == FaultKind.FLIP_BIT:
        return [*frames[:-1], flip_bit(frames[-1], f.spec.bit, f.rng)], 1
    return [*frames[:-1], (corrupt or corrupt_frame)(frames[-1], f.spec.mode)], 1


def _reorder(f: ActiveFault, k: int, frames: list[can.Message]) -> tuple[list[can.Message], int]:
    """Swap two cycles: a hit cycle's frame is held and sent after the next cycle's own."""
    late, f.held = f.held, None
    if late is not None:
        return [*frames, late], 0
    if f.hits(k) and frames:
        f.held = frames[-1]
        return frames[:-1], 1
    return frames, 0


def fault_window(spec: FaultSpec, period_s: float) -> tuple[int, int]:
    """The fault's cycles; a bus-off without recovery lasts to the end of the session."""
    first, end = spec.window(period_s)
    if spec.kind == FaultKind.BUS_OFF and not spec.recover:
        end = 1 << 62
    return first, end


def flip_bit(msg: can.Message, bit: int, rng: np.random.Generator) -> can.Message:
    """A copy with payload ``bit`` (-1: one drawn from ``rng``) flipped (a corrupted sender)."""
    data = bytearray(msg.data)
    bit = bit if 0 <= bit < 8 * len(data) else int(rng.integers(0, 8 * len(data)))
    data[bit // 8] ^= 1 << (bit % 8)
    return can.Message(arbitration_id=msg.arbitration_id, data=bytes(data), is_extended_id=False)


def corrupt_frame(msg: can.Message, mode: CorruptMode) -> can.Message:
    """A damaged copy: one byte short, or the state nibble (bits 60..63) at 15, undefined."""
    data = bytearray(msg.data)
    if mode == CorruptMode.DLC:
        del data[-1]
    else:
        data[7] |= 0xF0
    return can.Message(arbitration_id=msg.arbitration_id, data=bytes(data), is_extended_id=False)


def noise_frames(spec: FaultSpec) -> list[can.Message]:
    """One cycle of a babbling node or of an error-frame burst."""
    if spec.kind == FaultKind.BABBLE:
        frame = can.Message(arbitration_id=spec.arbitration_id, data=bytes(8), is_extended_id=False)
    else:
        frame = can.Message(is_error_frame=True, arbitration_id=0x20000004, is_extended_id=True, dlc=8)
    return [frame] + [copy_frame(frame) for _ in range(spec.frames - 1)]


def copy_frame(msg: can.Message) -> can.Message:
    """A fresh copy (a python-can message is mutable: a frame sent twice must be two objects)."""
    return can.Message(
        arbitration_id=msg.arbitration_id,
        data=bytes(msg.data),
        is_extended_id=msg.is_extended_id,
        is_error_frame=msg.is_error_frame,
        dlc=msg.dlc,
    )
