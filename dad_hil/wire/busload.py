"""Worst-case CAN bus load of the dad-hil schedule, so a run can refuse a rate the bus cannot carry.

Every control cycle puts 1 SYNC + n SETPOINT + n FEEDBACK frames on the bus, and each drive
sends one STATUS heartbeat per heartbeat period (DRIVE_COMMAND frames are rare events and
are not part of the schedule). The CiA 402 profile's schedule is :func:`cia402_schedule_load`, ODrive's :func:`odrive_schedule_load`. The frame lengths (DLCs) are those of the shipped CAN database, as
the layout engine (:mod:`dad_hil.wire.layout`) reads it.
:func:`schedule_load` turns that into bits per second and a load fraction, worst case (maximum
bit stuffing) and nominal (no stuffing); :meth:`ScheduleLoad.check` raises
:class:`BusLoadError` when the worst case exceeds the design ceiling (70 % by default in the
config, ``bus.max_load``).

Classical CAN frame lengths (ISO 11898-1), including the 3-bit intermission (IFS):

* base format (11-bit id), n data bytes: 44 fixed bits (SOF 1, id 11, RTR 1, IDE 1, r0 1,
  DLC 4, CRC 15, CRC delimiter 1, ACK 2, EOF 7) + 8n + 3 IFS = ``8n + 47`` nominal. Bit
  stuffing covers the 34 + 8n bits from SOF to the end of the CRC; at worst the first stuff
  bit comes after 5 bits and then one every 4, giving ``floor((34 + 8n - 1) / 4)`` more:
  ``8n + 44 + floor((34 + 8n - 1)/4) + 3`` = 135 bits for n = 8, 55 for n = 0.
* extended format (29-bit id): 64 fixed bits (adds SRR, IDE, 18 id bits, r1), stuffed
  region 54 + 8n: ``8n + 64 + floor((54 + 8n - 1)/4) + 3`` = 160 bits for n = 8.

(These are the usual worst-case formulas of Tindell/Davis et al., "Controller Area Network
(CAN) schedulability analysis: refuted, revisited and revised", Real-Time Systems 35, 2007.)

CAN FD model (ISO 11898-1:2015 frame format; assumptions stated because FD timing depends on
where the bit rate switches):

* arbitration phase at the nominal bit rate: SOF, id (11 or 29 + SRR, IDE), RRS, IDE, FDF,
  res, BRS = 17 bits (base) / 36 (extended); plus after the data phase the CRC delimiter,
  ACK slot, ACK delimiter, EOF 7 and IFS 3 = 13 bits. The switch points inside BRS and the CRC
  delimiter are counted wholly at the slow rate (conservative).
* data phase at the data bit rate: ESI 1, DLC 4, the payload (rounded up to a valid FD length),
  the 4-bit stuff count (3-bit Gray count + parity), the CRC (17 bits up to 16 data bytes, else
  21) and the fixed stuff bits of the CRC field (one before the stuff count, then one every 4
  bits: 6 with CRC17, 7 with CRC21).
* dynamic stuffing from SOF to the end of the data: at worst ``floor((L - 1)/4)`` for that
  region of L bits; the stuff bits that fall in the arbitration phase (``floor((17-1)/4)`` = 4
  for base format) are charged at the nominal rate, the rest at the data rate (the worst case,
  since the slow bits are the expensive ones).

With 1 Mbit/s / 5 Mbit/s this gives ~57 µs for an 8-byte base frame (worst case) against
135 µs classical. Without bit-rate switching pass ``data_bitrate = bitrate``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Final

from dad_hil.config import DriveProfile
from dad_hil.errors import DadHilError
from dad_hil.wire.protocol import MessageKind, Protocol, shipped_message_layouts

if TYPE_CHECKING:
    from dad_hil.config import Config

__all__ = [
    "DEFAULT_HEARTBEAT_S",
    "BusLoadError",
    "ScheduleLoad",
    "cia402_schedule_load",
    "classical_frame_bits",
    "fd_frame_bits",
    "fd_payload_length",
    "frame_time_s",
    "max_rate_hz",
    "odrive_schedule_load",
    "schedule_load",
    "schedule_load_from_config",
]

DEFAULT_HEARTBEAT_S: Final = 0.1
"""Default STATUS heartbeat period (``firmware.heartbeat_s``)."""

IFS_BITS: Final = 3
"""Intermission between frames, counted with every frame."""
_BASE_FIXED_BITS: Final = 44
_EXT_FIXED_BITS: Final = 64
_BASE_STUFFED_FIXED: Final = 34
"""Bits from SOF to the end of the CRC of a classical base frame, payload excluded."""
_EXT_STUFFED_FIXED: Final = 54
_STUFF_RUN: Final = 4
"""After the first stuff bit (after 5 equal bits) one stuff bit every 4 bits, worst case."""
CLASSICAL_MAX_PAYLOAD: Final = 8
FD_PAYLOADS: Final = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
"""Payload lengths a CAN FD DLC can code."""
_FD_ARB_BITS_BASE: Final = 17  # SOF, id 11, RRS, IDE, FDF, res, BRS
_FD_ARB_BITS_EXT: Final = 36  # SOF, id 11, SRR, IDE, id 18, RRS, FDF, res, BRS
_FD_TAIL_BITS: Final = 13  # CRC delimiter, ACK slot, ACK delimiter, EOF 7, IFS 3
_FD_CTRL_DATA_BITS: Final = 5  # ESI, DLC 4
_FD_STUFF_COUNT_BITS: Final = 4
_FD_CRC17_MAX_PAYLOAD: Final = 16


class BusLoadError(DadHilError, ValueError):
    """The schedule does not fit the bus; ``str(err)`` gives the numbers and what to change."""


def _stuff_bits(region_bits: int) -> int:
    return (region_bits - 1) // _STUFF_RUN if region_bits > 0 else 0


def classical_frame_bits(n_data: int, *, extended: bool = False, worst_case: bool = True) -> int:
    """Bits on the wire of one classical CAN data frame with ``n_data`` bytes, IFS included.

    ``worst_case`` adds the maximum number of stuff bits; otherwise the unstuffed length.
    """
    if not 0 <= n_data <= CLASSICAL_MAX_PAYLOAD:
        raise ValueError(f"classical CAN carries 0..{CLASSICAL_MAX_PAYLOAD} data bytes, got {n_data}")
    fixed, stuffed = (
        (_EXT_FIXED_BITS, _EXT_STUFFED_FIXED) if extended else (_BASE_FIXED_BITS, _BASE_STUFFED_FIXED)
    )
    bits = 8 * n_data + fixed + IFS_BITS
    if worst_case:
        bits += _stuff_bits(stuffed + 8 * n_data)
    return bits


def fd_payload_length(n_data: int) -> int:
    """The payload a CAN FD frame actually carries for ``n_data`` bytes (next valid DLC length)."""
    for n in FD_PAYLOADS:
        if n >= n_data:
            return n
    raise ValueError(f"CAN FD carries at most {FD_PAYLOADS[-1]} data bytes, got {n_data}")


def fd_frame_bits(n_data: int, *, extended: bool = False, worst_case: bool = True) -> tuple[int, int]:
    """``(nominal_rate_bits, data_rate_bits)`` of one CAN FD frame with bit-rate switch, IFS included.

    See the module docstring for the model and its assumptions.
    """
    if n_data < 0:
        raise ValueError(f"data length must be >= 0, got {n_data}")
    payload = fd_payload_length(n_data)
    arb = _FD_ARB_BITS_EXT if extended else _FD_ARB_BITS_BASE
    crc = 17 if payload <= _FD_CRC17_MAX_PAYLOAD else 21
    crc_field = _FD_STUFF_COUNT_BITS + crc
    fixed_stuff = math.ceil(crc_field / _STUFF_RUN)
    slow = arb + _FD_TAIL_BITS
    fast = _FD_CTRL_DATA_BITS + 8 * payload + crc_field + fixed_stuff
    if worst_case:
        dynamic = _stuff_bits(arb + _FD_CTRL_DATA_BITS + 8 * payload)
        in_arb = _stuff_bits(arb)
        slow += in_arb
        fast += dynamic - in_arb
    return slow, fast


def frame_time_s(
    n_data: int,
    bitrate: float,
    *,
    fd: bool = False,
    data_bitrate: float | None = None,
    extended: bool = False,
    worst_case: bool = True,
) -> float:
    """Bus time of one frame in seconds (classical, or CAN FD with the data phase at ``data_bitrate``)."""
    if bitrate <= 0:
        raise ValueError(f"bitrate must be > 0, got {bitrate}")
    if not fd:
        return classical_frame_bits(n_data, extended=extended, worst_case=worst_case) / bitrate
    dbr = bitrate if data_bitrate is None else data_bitrate
    if dbr <= 0:
        raise ValueError(f"data bitrate must be > 0, got {dbr}")
    slow, fast = fd_frame_bits(n_data, extended=extended, worst_case=worst_case)
    return slow / bitrate + fast / dbr


def _shipped_dlcs() -> dict[MessageKind, int]:
    # Node ids do not change frame lengths, so the kinds' layouts (read once) are enough.
    return {kind: layout.dlc for kind, layout in shipped_message_layouts().items()}


@dataclass(frozen=True)
class ScheduleLoad:
    """The bus load of the dad-hil schedule at one rate and bitrate.

    ``*_bits_per_s`` are bits at the nominal bit rate per second; for CAN FD, where data bits
    are shorter, they are the equivalent (bus time x nominal bitrate), so ``load = bits_per_s /
    bitrate`` holds in both cases.
    """

    period_s: float
    bitrate: float
    n_drives: int
    heartbeat_s: float
    fd: bool
    data_bitrate: float
    frames_per_cycle: int
    """1 SYNC + n SETPOINT + n FEEDBACK."""
    frames_per_s: float
    """Cycle frames plus heartbeats."""
    cycle_time_worst_s: float
    """Bus time of one cycle's frames, worst case."""
    worst_bits_per_s: float
    nominal_bits_per_s: float
    worst_load: float
    """Fraction of bus time used, worst-case stuffing."""
    nominal_load: float
    """Fraction of bus time used, no stuffing."""
    heartbeat_load: float
    """The part of ``worst_load`` due to STATUS heartbeats."""
    heartbeats: int = -1
    """Heartbeat frames per ``heartbeat_s``: one per drive, plus the master's for CiA 402 (-1: n_drives)."""

    @property
    def rate_hz(self) -> float:
        """Control / SYNC rate."""
        return 1.0 / self.period_s

    def max_rate_hz(self, max_load: float) -> float:
        """Highest cycle rate whose worst-case load stays within ``max_load`` (0 if none)."""
        # Bus seconds per cycle is the load each 1 Hz of rate adds; heartbeats are rate-independent.
        return max(0.0, (max_load - self.heartbeat_load) / self.cycle_time_worst_s)

    def describe(self) -> str:
        """One line for the user, e.g. for the run report."""
        beats = self.n_drives if self.heartbeats < 0 else self.heartbeats
        return (
            f"{self.rate_hz:g} Hz schedule ({self.frames_per_cycle} frames/cycle, {self.n_drives} drives,"
            f" {beats} heartbeats per {self.heartbeat_s * 1e3:g} ms)"
            f" needs {_bits_text(self)} worst case = {100 * self.worst_load:.1f} %"
            f" of {_rate_text(self)} ({100 * self.nominal_load:.1f} % unstuffed)"
        )

    def check(self, max_load: float) -> None:
        """Raise :class:`BusLoadError` if the worst-case load exceeds ``max_load`` (a fraction)."""
        if not 0 < max_load <= 1:
            raise ValueError(f"max_load must be in (0, 1], got {max_load}")
        if self.worst_load <= max_load:
            return
        f_max = math.floor(self.max_rate_hz(max_load))
        advice = f"lower the rate to ≤ {f_max} Hz or raise the bitrate" if f_max >= 1 else "raise the bitrate"
        raise BusLoadError(
            f"{self.rate_hz:g} Hz schedule needs {_bits_text(self)} worst case"
            f" = {100 * self.worst_load:.1f} % of {_rate_text(self)}; the limit is {100 * max_load:g} %;"
            f" {advice}"
        )


def _bits_text(s: ScheduleLoad) -> str:
    # For FD the figure is bus time x nominal bitrate, so say so.
    return f"{s.worst_bits_per_s / 1e3:.0f} kbit/s{' (nominal-rate equivalent)' if s.fd else ''}"


def _rate_text(s: ScheduleLoad) -> str:
    nominal = f"{s.bitrate / 1e3:g} kbit/s"
    return f"{nominal} / {s.data_bitrate / 1e3:g} kbit/s FD" if s.fd else nominal


def schedule_load(
    period_s: float,
    bitrate: float,
    n_drives: int = 2,
    heartbeat_s: float = DEFAULT_HEARTBEAT_S,
    fd: bool = False,
    data_bitrate: float | None = None,
    dlcs: Mapping[MessageKind, int] | None = None,
    load_encoder: bool = False,
) -> ScheduleLoad:
    """Bus load of 1 SYNC + ``n_drives`` SETPOINT + FEEDBACK per ``period_s`` plus the heartbeats.

    ``dlcs`` overrides the frame lengths (default: the shipped DBC's). ``data_bitrate`` is the
    CAN FD data-phase rate (default: ``bitrate``, i.e. no bit-rate switch); ignored for classical.
    With ``load_encoder`` (a CiA 406 encoder) its TPDO1 (0x6004, 4 bytes) comes on every SYNC and
    its 1-byte NMT heartbeat every ``heartbeat_s``, beside the drives' STATUS frames.
    """
    d = dict(_shipped_dlcs()) if dlcs is None else dict(dlcs)
    frames = [d[MessageKind.SYNC]] + n_drives * [d[MessageKind.SETPOINT], d[MessageKind.FEEDBACK]]
    beats = n_drives * [d[MessageKind.STATUS]]
    if load_encoder:
        frames, beats = [*frames, 4], [*beats, 1]
    return _frames_load(period_s, bitrate, n_drives, heartbeat_s, fd, data_bitrate, frames, beats)


def _frames_load(
    period_s: float,
    bitrate: float,
    n_drives: int,
    heartbeat_s: float,
    fd: bool,
    data_bitrate: float | None,
    cycle_dlcs: list[int],
    beat_dlcs: list[int],
    polled_dlcs: tuple[list[int], int] = ([], 1),
) -> ScheduleLoad:
    """The load of one cycle of frames of ``cycle_dlcs`` bytes per ``period_s``, one heartbeat
    of each of ``beat_dlcs`` bytes per ``heartbeat_s``, and ``polled_dlcs`` = (frames, every n
    cycles), counted at their average rate (every schedule's load is this one sum)."""
    if period_s <= 0:
        raise ValueError(f"period must be > 0, got {period_s}")
    if bitrate <= 0:
        raise ValueError(f"bitrate must be > 0, got {bitrate}")
    if n_drives < 0:
        raise ValueError(f"n_drives must be >= 0, got {n_drives}")
    if heartbeat_s <= 0:
        raise ValueError(f"heartbeat period must be > 0, got {heartbeat_s}")
    dbr = bitrate if data_bitrate is None or not fd else data_bitrate
    polled, every = polled_dlcs

    def t(dlcs: list[int], worst: bool) -> float:
        return sum(frame_time_s(n, bitrate, fd=fd, data_bitrate=dbr, worst_case=worst) for n in dlcs)

    def cycle(worst: bool) -> float:  # bus seconds per cycle, the polling averaged over its period
        return t(cycle_dlcs, worst) + t(polled, worst) / every

    rate = 1.0 / period_s
    worst_load = rate * cycle(True) + t(beat_dlcs, True) / heartbeat_s
    nominal_load = rate * cycle(False) + t(beat_dlcs, False) / heartbeat_s
    return ScheduleLoad(
        period_s=period_s,
        bitrate=bitrate,
        n_drives=n_drives,
        heartbeat_s=heartbeat_s,
        fd=fd,
        data_bitrate=dbr,
        frames_per_cycle=len(cycle_dlcs),
        frames_per_s=rate * (len(cycle_dlcs) + len(polled) / every) + len(beat_dlcs) / heartbeat_s,
        cycle_time_worst_s=cycle(True),
        worst_bits_per_s=worst_load * bitrate,
        nominal_bits_per_s=nominal_load * bitrate,
        worst_load=worst_load,
        nominal_load=nominal_load,
        heartbeat_load=t(beat_dlcs, True) / heartbeat_s,
        heartbeats=len(beat_dlcs),
    )


def cia402_schedule_load(
    period_s: float,
    bitrate: float,
    n_drives: int = 2,
    heartbeat_s: float = DEFAULT_HEARTBEAT_S,
    fd: bool = False,
    data_bitrate: float | None = None,
    master_heartbeat: bool = True,
    load_encoder: bool = False,
) -> ScheduleLoad:
    """Bus load of the CiA 402 schedule (:mod:`dad_hil.loop.cia402`) per ``period_s``.

    Per cycle: one SYNC (0 bytes), per drive one RPDO1 (controlword + target torque, 4 bytes)
    and one TPDO1 (statusword + position actual + torque actual, 8 bytes), and the first drive's
    TPDO2 (the load encoder, 4 bytes) -- the sizes of :func:`dad_hil.wire.cia402.planned_pdos`
    with the shipped EDS (a test holds them equal); each drive's NMT heartbeat (1 byte) every
    ``heartbeat_s`` and, with ``master_heartbeat``, the master's own (0x77F, 1 byte: the drives'
    heartbeat consumer watches it; the master sends it every ``heartbeat_s`` rounded to whole
    cycles). At 1 kHz and 1 Mbit/s that is 610 bits per cycle worst case, 61.2 % of the bus with
    the three 1-byte heartbeats per 100 ms (``dad-hil check-config config/cia402.yaml`` prints it).

    With ``load_encoder`` (a CiA 406 encoder) the encoder's TPDO1 (0x6004, 4 bytes) replaces the
    first drive's TPDO2, and its 1-byte NMT heartbeat comes every ``heartbeat_s`` too.
    """
    frames = [0] + n_drives * [4, 8] + ([4] if n_drives or load_encoder else [])
    beats = [1] * (n_drives + (1 if master_heartbeat else 0) + (1 if load_encoder else 0))
    return _frames_load(period_s, bitrate, n_drives, heartbeat_s, fd, data_bitrate, frames, beats)


def odrive_schedule_load(
    period_s: float,
    bitrate: float,
    n_drives: int = 2,
    heartbeat_s: float = DEFAULT_HEARTBEAT_S,
    fd: bool = False,
    data_bitrate: float | None = None,
    iq_poll_cycles: int = 10,
    load_encoder: bool = False,
) -> ScheduleLoad:
    """Bus load of the ODrive CAN Simple schedule (:mod:`dad_hil.loop.odrive`) per ``period_s``.

    Per cycle and axis: one Set_Input_Torque and one Get_Encoder_Estimates, 8 bytes each (the
    lengths of ODrive's published database, ``config/odrive.dbc``; no SYNC); every
    ``iq_poll_cycles`` cycles per axis one Get_Iq RTR (a remote frame carries no data bytes on
    the wire) and its 8-byte answer, counted at their average rate; each axis's 8-byte
    Heartbeat every ``heartbeat_s``. At 1 kHz and 1 Mbit/s: 540 bits per cycle worst case plus
    38 per cycle for the polling, 58.1 % with the two heartbeats per 100 ms (the worst single
    cycle, a polling one, is 920 µs of the 1000).

    With ``load_encoder`` (a CiA 406 encoder) each cycle adds a SYNC (0 bytes) and the encoder's
    TPDO1 (0x6004, 4 bytes), and every ``heartbeat_s`` its 1-byte NMT heartbeat: 73.1 % worst
    case at 1 kHz and 1 Mbit/s, over the default 70 % ceiling (``config/odrive.yaml`` sets 75 %).
    """
    frames = n_drives * [8, 8] + ([0, 4] if load_encoder else [])
    beats = n_drives * [8] + ([1] if load_encoder else [])
    polled = (n_drives * [0, 8], iq_poll_cycles)
    return _frames_load(period_s, bitrate, n_drives, heartbeat_s, fd, data_bitrate, frames, beats, polled)


def schedule_load_from_config(cfg: Config) -> ScheduleLoad:
    """The load of a configuration's schedule (control period, bus, drives, heartbeat), for its
    drive profile (the drives' heartbeat period is ``firmware.heartbeat_s`` for both)."""
    args = (cfg.control.period_s, cfg.bus.bitrate, len(cfg.drives), cfg.firmware.heartbeat_s, cfg.bus.fd)
    if cfg.profile is DriveProfile.CIA402:
        return cia402_schedule_load(
            *args, data_bitrate=cfg.bus.data_bitrate, load_encoder=cfg.load_encoder.present
        )
    if cfg.profile is DriveProfile.ODRIVE:
        from dad_hil.wire.odrive import IQ_POLL_CYCLES

        return odrive_schedule_load(
            *args,
            data_bitrate=cfg.bus.data_bitrate,
            iq_poll_cycles=IQ_POLL_CYCLES,
            load_encoder=cfg.load_encoder.present,
        )
    proto = Protocol.from_config(cfg)
    dlcs = {k: proto.dlc(k) for k in MessageKind}
    return schedule_load(
        *args, data_bitrate=cfg.bus.data_bitrate, dlcs=dlcs, load_encoder=cfg.load_encoder.present
    )


def max_rate_hz(
    bitrate: float,
    max_load: float,
    n_drives: int = 2,
    heartbeat_s: float = DEFAULT_HEARTBEAT_S,
    fd: bool = False,
    data_bitrate: float | None = None,
) -> float:
    """Highest control rate (Hz, not rounded) whose worst-case load fits ``max_load`` of the bus."""
    if not 0 < max_load <= 1:
        raise ValueError(f"max_load must be in (0, 1], got {max_load}")
    # The load is affine in the rate, so one evaluation at any rate gives the slope.
    return schedule_load(1.0, bitrate, n_drives, heartbeat_s, fd, data_bitrate).max_rate_hz(max_load)
