"""Reading a CiA 402 recording: CANopen frames -> the cycle events of :mod:`dad_hil.logs.cycles`.

:class:`Cia402Decoder` stands where :class:`~dad_hil.logs.decode.VectorDecoder` stands for the
native protocol (same interface: ``decode``, ``layout``, ``stats``, ``proto``), so
:func:`dad_hil.logs.analysis.reconstruct`, ``analyze`` and ``replay --controller`` work on a
recording of ``profile: cia402`` unchanged. Its frame layouts are those of the exported DBC
(:func:`dad_hil.wire.dbc_export.cia402_database`, itself built from the master's PDO layouts),
read through the protocol's own :class:`~dad_hil.wire.layout.SignalLayout`, so a PDO signal is
spelled once.

Per chunk: one numpy pass gives every row a code (from a table indexed by CAN id: SYNC, NMT,
the master's heartbeat, per drive its TPDO1 / TPDO2 / RPDO1 / EMCY / heartbeat / SDO) and its
signal values; a jitted kernel (:func:`_translate`) then walks the rows in log order and turns
them into the events of the native cycle kernel, following the master's own rules
(:mod:`dad_hil.loop.cia402`):

* SYNC opens a cycle. A CiA 402 SYNC carries no counter, so the cycle index comes from the SYNC
  timestamps: the next cycle, or, once the recording shows a real-time run (32 or more SYNC
  intervals so far, at least half of them within a quarter period of the period, and 90 % of
  the SYNCs within a quarter period of the grid first SYNC + n·T), as many
  periods as passed (the real-time loop's skipped slots: it sends each SYNC on the grid
  start + k·T). A lockstep recording's intervals are spread (about 10 % on period here), so it
  never skips, as the lockstep loop never does. The virtual SYNC carries k mod 256, as the
  native SYNC does. (A recording cannot tell more: a run skipping cycles within its first 16
  intervals, or a lockstep run that kept to the grid, is read with the wrong k.)
* a drive's feedback is complete when its TPDO1 (and, for the first drive, TPDO2: the load
  angle; with a CiA 406 load encoder, the encoder's TPDO1, 0x6004 UNSIGNED32, instead) of the
  cycle are there -- one FEEDBACK event at the later frame; its statusword gives
  the drive state as the master reads it; the torque actual (per mille) is the current's raw
  value.
* RPDO1 with controlword 0x000F (enable operation) is the cycle's SETPOINT (target torque, per
  mille). The shutdown is: target torque 0 (a second RPDO in the last cycle), SYNC, disable
  voltage, SYNC. So a SYNC whose first following RPDO is not "enable operation" is the
  shutdown's: it becomes the native DRIVE_COMMAND DISABLE (the zero setpoints before it belong to
  the shutdown, as for native) and every frame after it is ignored. To know that, the rows from
  a chunk's last SYNC wait for the next chunk while no RPDO has followed it yet (a few frames;
  at most :data:`_MAX_CARRY`).

Currents: raw per mille times the drive's :func:`~dad_hil.wire.cia402.amps_per_permille` of its
rated torque 0x6076 -- the value the recording's own SDO upload answer holds (the master reads it
at start-up), or else the emulated drive's (:func:`~dad_hil.wire.cia402.current_lsb_a`): the same
expression the master uses, so the rebuilt series equal the run's value for value.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from dad_hil.config import Config, DriveProfile
from dad_hil.errors import LogError
from dad_hil.jit import njit
from dad_hil.logs.chunk import FrameChunk
from dad_hil.logs.cycles import EV_CMD0, EV_FB0, EV_NONE, EV_SP0, EV_SYNC
from dad_hil.logs.decode import (
    CODE_FOREIGN,
    RESERVED_CODE_NAMES,
    DecodedChunk,
    DecodedMessage,
    DecodeStats,
    MessageLayout,
    mark_rejected,
    payload_head,
)
from dad_hil.wire import cia402 as w
from dad_hil.wire.dbc_export import ENCODER_NODE_NAME, cia402_database, signal_name
from dad_hil.wire.layout import MessageLayout as WireMessageLayout
from dad_hil.wire.layout import SignalLayout
from dad_hil.wire.protocol import SYNC_NODE, Command, DriveState, MessageKind

__all__ = ["Cia402Decoder", "Cia402Wire", "as_cia402", "cycle_index", "sniff_profile"]

_STD_ID_SPACE: Final = 1 << 11
# Row codes beyond the decoder's three shared ones (foreign, error frame, malformed).
C_SYNC, C_NMT, C_MASTER_HB = 3, 4, 5
_PER_DRIVE: Final = 6
T1, T2, RP, EMCY, HB, SDO = range(_PER_DRIVE)
_FIRST_DRIVE_CODE: Final = 6
# The CiA 406 load encoder's frames besides its TPDO1 (which takes the first drive's TPDO2 code).
C_ENC_EMCY, C_ENC_HB, C_ENC_SDO = 18, 19, 20
_N_CODES: Final = 21
_ENCODER_OBJECTS: Final = ((w.ENCODER_POSITION_VALUE, 0),)
_SDO_UPLOAD_EXPEDITED_MASK: Final = 0xE3
_SDO_UPLOAD_EXPEDITED: Final = 0x43
"""Byte 0 of an expedited SDO upload answer (ccs 2, e and s set; n in bits 2-3)."""
_VIRTUAL_DLC: Final = 8
_MAX_CARRY: Final = 1 << 16
"""Rows held back after an undecided SYNC at most (then it is taken for a cycle's)."""
_MAX_EMCY: Final = 200
"""EMCY errors listed per drive in a report (the rest are only counted)."""
_NMT_NAMES: Final = {0x00: "boot-up", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}


@dataclass
class Cia402Wire:
    """What the log layer asks of a protocol (``decoder.proto``), for a CiA 402 recording."""

    node_ids: tuple[int, ...]
    amps_per_permille: list[float]
    """Per drive: one per mille of its rated torque in A of motor current."""
    load_position_bits: int = 32
    motor_position_bits: int = 32
    dbc_path: Path = Path("CiA 402 PDO mapping (dad-hil export-dbc)")

    @property
    def current_lsb_a(self) -> float:
        """The law's setpoint resolution: drive 1's per mille (as the master's)."""
        return self.amps_per_permille[0]


def as_cia402(cfg: Config) -> Config:
    """``cfg`` with every drive on the cia402 profile (shipped EDS): a recording recognised as CiA 402."""
    drives = tuple(dataclasses.replace(d, profile=DriveProfile.CIA402) for d in cfg.drives)
    return dataclasses.replace(cfg, drives=drives)


def sniff_profile(chunk: FrameChunk) -> DriveProfile | None:
    """The profile a chunk's SYNC frames (id 0x080) show: 0 bytes = cia402, 1 byte (a counter) =
    native; None when the chunk has no SYNC."""
    sync = (chunk.arbitration_id == w.SYNC_COB_ID) & ~chunk.is_error & ~chunk.is_remote & ~chunk.is_extended
    if not sync.any():
        return None
    lengths = chunk.length[sync]
    return (
        DriveProfile.CIA402
        if int(np.count_nonzero(lengths == 0)) > len(lengths) // 2
        else DriveProfile.NATIVE
    )


def _virtual(
    name: str, kind: MessageKind, node: int, code: int, signals: Iterable[tuple[str, float]]
) -> MessageLayout:
    """A message of the native cycle kernel's vocabulary (never on the wire): raw int64 values."""
    sigs = tuple(
        SignalLayout(
            name=s, start=0, length=32, byte_order="little_endian", signed=True, scale=scale, offset=0,
            raw_lo=-(1 << 31), raw_hi=(1 << 31) - 1, phys_lo=-np.inf, phys_hi=np.inf, choices=None,
            pieces=((0, (1 << 32) - 1, 0),),
        )
        for s, scale in signals
    )  # fmt: skip
    return MessageLayout(name, -1, _VIRTUAL_DLC, sigs, kind=kind, node=node, code=code)


_Rows = tuple[NDArray[np.int16], NDArray[np.float64], NDArray[np.int64]]
"""A reader's rows: codes, timestamps, values."""


def _after_carry(
    carry: _Rows | None, codes: NDArray[np.int16], values: NDArray[np.int64], ts: NDArray[np.float64]
) -> _Rows:
    """The rows held back from the chunks before (``carry``), then this chunk's (the ODrive
    reader's too)."""
    if carry is None:
        return codes, ts, values
    c0, t0, v0 = carry
    return np.concatenate((c0, codes)), np.concatenate((t0, ts)), np.concatenate((v0, values))


def _kernel_messages(
    layouts: list[MessageLayout], ev: NDArray[np.int8], out: NDArray[np.int64], ts: NDArray[np.float64]
) -> dict[str, DecodedMessage]:
    """The native cycle kernel's messages of a translation: the rows of each event in ``ev`` with
    their signals from ``out`` (``layouts``: SYNC, then per drive feedback, setpoint, command,
    status, as ``_virtual_layouts`` builds them; the ODrive reader's too)."""
    messages: dict[str, DecodedMessage] = {}
    plan = [(layouts[0], EV_SYNC, 1)]
    for j in range(2):
        fb, sp, cmd, _status = layouts[1 + 4 * j : 5 + 4 * j]
        plan += [(fb, EV_FB0 + j, 5), (sp, EV_SP0 + j, 2), (cmd, EV_CMD0 + j, 1)]
    for layout, event, width in plan:
        rows = np.flatnonzero(ev == event)
        if len(rows):
            raw = {s.name: out[rows, i] for i, s in enumerate(layout.signals[:width])}
            messages[layout.name] = DecodedMessage(layout, rows, ts[rows], raw)
    return messages


class _ServiceFrames:
    """What a CiA 402 recording shows besides the cycles: each drive's rated torque 0x6076 (from
    the SDO answers), EMCY errors, the last heartbeat state (a part of :class:`Cia402Decoder`)."""

    cfg: Config
    proto: Cia402Wire
    _rated_seen: list[int | None]
    _emcy: list[list[dict[str, Any]]]
    _emcy_total: list[int]
    _nmt_last: list[int | None]
    _service_codes: list[tuple[int, int]]

    def _virtual_layouts(self) -> None:
        raise NotImplementedError

    def _services(self, codes: NDArray[np.int16], ts: NDArray[np.float64], values: NDArray[np.int64]) -> None:
        """EMCY frames (code not 0: an error) and the last heartbeat state, per drive."""
        for j, (c_emcy, c_hb) in enumerate(self._service_codes):
            rows = np.flatnonzero((codes == c_emcy) & (values[:, 0] != 0))
            self._emcy_total[j] += len(rows)
            for r in rows[: max(0, _MAX_EMCY - len(self._emcy[j]))].tolist():
                code = int(values[r, 0])
                self._emcy[j].append(
                    {
                        "timestamp": float(ts[r]),
                        "code": f"0x{code:04X}",
                        "meaning": w.emcy_text(code),
                        "error_register": f"0x{int(values[r, 1]):02X}",
                    }
                )
            beats = np.flatnonzero(codes == c_hb)
            if len(beats):
                self._nmt_last[j] = int(values[beats[-1], 0])

    def report(self) -> dict[str, Any]:
        """What only a CiA 402 recording shows, per drive: the rated torque the currents are scaled
        with (and where it came from), EMCY errors, the last heartbeat's NMT state."""
        out: dict[str, Any] = {}
        for j, d in enumerate(self.cfg.drives):
            rated = self._rated_seen[j]
            motor = self.cfg.rig.motor
            emulated = w.emulated_rated_torque_mnm(
                motor.torque_constant_nm_per_a, self.cfg.rig.drive.current_limit_a
            )
            nmt = self._nmt_last[j]
            out[d.name] = {
                "rated_torque_mnm": rated if rated is not None else emulated,
                "rated_torque_from": "the recording's SDO answer (0x6076)"
                if rated is not None
                else "the emulated drive's (no SDO answer in the log)",
                "amps_per_permille": self.proto.amps_per_permille[j],
                "emcy": self._emcy[j],
                "emcy_total": self._emcy_total[j],
                "last_nmt_state": None if nmt is None else _NMT_NAMES.get(nmt, f"0x{nmt:02X}"),
            }
        if self.cfg.load_encoder.present:
            nmt = self._nmt_last[2]
            out["load_encoder"] = {
                "profile": "cia406",
                "node_id": self.cfg.load_encoder.node_id,
                "emcy": self._emcy[2],
                "emcy_total": self._emcy_total[2],
                "last_nmt_state": None if nmt is None else _NMT_NAMES.get(nmt, f"0x{nmt:02X}"),
            }
        return out

    def _rated_torque(self, codes: NDArray[np.int16], data: NDArray[np.uint8]) -> None:
        """The SDO upload answers of 0x6076 in the log: each drive's rated torque, as the master read it."""
        for j, _n in enumerate(self.proto.node_ids):
            rows = np.flatnonzero(codes == _FIRST_DRIVE_CODE + _PER_DRIVE * j + SDO)
            if not len(rows):
                continue
            d = data[rows]
            hit = (
                ((d[:, 0] & _SDO_UPLOAD_EXPEDITED_MASK) == _SDO_UPLOAD_EXPEDITED)
                & (d[:, 1] == (w.MOTOR_RATED_TORQUE & 0xFF))
                & (d[:, 2] == (w.MOTOR_RATED_TORQUE >> 8))
                & (d[:, 3] == 0)
            )
            if hit.any() and self._rated_seen[j] is None:
                b = d[np.flatnonzero(hit)[0]]
                unused = (int(b[0]) >> 2) & 3
                rated = int.from_bytes(bytes(b[4 : 8 - unused]), "little")
                if rated > 0:
                    self._rated_seen[j] = rated
                    kt = self.cfg.rig.motor.torque_constant_nm_per_a
                    self.proto.amps_per_permille[j] = w.amps_per_permille(rated, kt)
                    self._virtual_layouts()


class Cia402Decoder(_ServiceFrames):
    """Decodes the chunks of a CiA 402 recording into the native cycle events (module docstring)."""

    def __init__(self, cfg: Config) -> None:
        if len(cfg.drives) != 2:
            raise LogError(f"log reconstruction needs exactly 2 drives, the config has {len(cfg.drives)}")
        try:
            db = cia402_database(cfg)
        except (KeyError, ValueError) as exc:
            raise LogError(f"{cfg.source}: drives: cannot build the CiA 402 PDO mapping: {exc}") from exc
        self.cfg = cfg
        self.period = float(cfg.control.period_s)
        nodes = tuple(d.node_id for d in cfg.drives)
        lsb = w.current_lsb_a(cfg)
        self.proto = Cia402Wire(nodes, [lsb, lsb])
        self._rated_seen: list[int | None] = [None, None]
        self.stats = DecodeStats()
        # The wire messages (stats, length checks) from the exported DBC.
        self.wire: dict[int, MessageLayout] = {}
        self._lut = np.full(_STD_ID_SPACE + 1, CODE_FOREIGN, np.int16)
        self._dlc = np.full(_N_CODES, -1, np.int16)  # -1: any length
        self._names = [*RESERVED_CODE_NAMES, "SYNC", "NMT", "MASTER_HEARTBEAT"]
        self._names += [""] * (_N_CODES - len(self._names))
        encoder = cfg.load_encoder.node_id if cfg.load_encoder.present else None
        self._sig: dict[int, tuple[SignalLayout, ...]] = {}
        self._service_codes: list[tuple[int, int]] = []  # (EMCY, heartbeat) per drive, then the encoder's
        self._add(db, "SYNC", C_SYNC)
        self._add(db, "NMT", C_NMT)
        self._add(db, "MASTER_HEARTBEAT", C_MASTER_HB)
        for j, d in enumerate(cfg.drives):
            base = _FIRST_DRIVE_CODE + _PER_DRIVE * j
            for suffix, off in (("TPDO1", T1), ("RPDO1", RP)):
                self._add(db, f"{d.name}_{suffix}", base + off)
            self._sig[base + T1] = self._signals(base + T1, d.name, w.TPDO1_OBJECTS)
            self._sig[base + RP] = self._signals(base + RP, d.name, w.RPDO1_OBJECTS)
            if j == 0:  # the load angle: drive 1's TPDO2, or the CiA 406 encoder's TPDO1
                name, objects = (
                    (f"{d.name}_TPDO2", w.TPDO2_OBJECTS)
                    if encoder is None
                    else (f"{ENCODER_NODE_NAME}_TPDO1", _ENCODER_OBJECTS)
                )
                self._add(db, name, base + T2)
                self._sig[base + T2] = self._signals(base + T2, name.rsplit("_", 1)[0], objects)
            self._service(db, d.name, d.node_id, base + EMCY, base + HB, base + SDO)
        if encoder is not None:
            self._service(db, ENCODER_NODE_NAME, encoder, C_ENC_EMCY, C_ENC_HB, C_ENC_SDO)
        self._emcy: list[list[dict[str, Any]]] = [[] for _ in self._service_codes]
        self._emcy_total = [0 for _ in self._service_codes]
        self._nmt_last: list[int | None] = [None for _ in self._service_codes]
        self._virtual_layouts()
        self._ist = np.zeros(_N_ISTATE, np.int64)
        self._fst = np.full(_N_FSTATE, np.nan)
        self._carry: _Rows | None = None

    def _add(self, db: Any, name: str, code: int) -> None:
        """Row code ``code`` for the DBC's message ``name`` (its id, length and signals)."""
        m = db.get_message_by_name(name)
        layout = WireMessageLayout.from_message(m)
        self.wire[code] = MessageLayout(
            layout.name, layout.frame_id, layout.dlc, layout.signals, kind=MessageKind.SYNC, node=0, code=code
        )
        self._lut[m.frame_id] = code
        self._dlc[code] = m.length
        self._names[code] = name

    def _service(self, db: Any, prefix: str, node: int, c_emcy: int, c_hb: int, c_sdo: int) -> None:
        """A node's EMCY, heartbeat and SDO frames (a drive's, or the CiA 406 encoder's)."""
        self._add(db, f"{prefix}_EMCY", c_emcy)
        self._add(db, f"{prefix}_HEARTBEAT", c_hb)
        emcy = self.wire[c_emcy]
        self._sig[c_emcy] = (
            emcy.signal(f"{prefix}_emcy_error_code"),
            emcy.signal(f"{prefix}_emcy_error_register"),
        )
        self._sig[c_hb] = (self.wire[c_hb].signal(f"{prefix}_nmt_state"),)
        self._names[c_sdo] = f"{prefix}_SDO"
        self._lut[w.SDO_TX_BASE + node] = self._lut[w.SDO_RX_BASE + node] = c_sdo
        self._service_codes.append((c_emcy, c_hb))

    def _signals(
        self, code: int, drive: str, objects: tuple[tuple[int, int], ...]
    ) -> tuple[SignalLayout, ...]:
        m = self.wire[code]
        return tuple(m.signal(signal_name(drive, i, s)) for i, s in objects)

    def _virtual_layouts(self) -> None:
        """The native kernel's messages, with each drive's current scale (A per per mille)."""
        code = 100
        self.layouts: list[MessageLayout] = [
            _virtual("SYNC", MessageKind.SYNC, SYNC_NODE, code, [("counter", 1)])
        ]
        for j, d in enumerate(self.cfg.drives):
            lsb = self.proto.amps_per_permille[j]
            n = d.node_id
            fb = [
                ("load_position", 1),
                ("motor_position", 1),
                ("current_measured", lsb),
                ("cycle", 1),
                ("state", 1),
            ]
            self.layouts += [
                _virtual(f"{d.name}_feedback", MessageKind.FEEDBACK, n, code + 1 + 4 * j, fb),
                _virtual(f"{d.name}_setpoint", MessageKind.SETPOINT, n, code + 2 + 4 * j,
                         [("current_setpoint", lsb), ("cycle", 1)]),
                _virtual(f"{d.name}_command", MessageKind.COMMAND, n, code + 3 + 4 * j, [("command", 1)]),
                _virtual(f"{d.name}_status", MessageKind.STATUS, n, code + 4 + 4 * j, []),
            ]  # fmt: skip
        self.by_name: dict[str, MessageLayout] = {m.name: m for m in self.layouts}
        self.by_name.update({m.name: m for m in self.wire.values()})

    def layout(self, kind: MessageKind, node: int = SYNC_NODE) -> MessageLayout:
        """The (virtual) message of ``kind`` for drive ``node``; SYNC's frame id is the wire's."""
        if kind is MessageKind.SYNC:
            return dataclasses.replace(self.layouts[0], frame_id=w.SYNC_COB_ID)
        return next(m for m in self.layouts if m.kind is kind and m.node == node)

    # --- decoding ---------------------------------------------------------------------------------

    def decode(self, chunk: FrameChunk, *, count: bool = True) -> DecodedChunk:
        """Classify and count ``chunk``'s frames, then translate the rows up to its last SYNC (the
        rest waits for the next chunk, or :meth:`flush`)."""
        codes, ts, values = _after_carry(self._carry, *self._rows(chunk, count), chunk.timestamp)
        # Only a SYNC whose first RPDO has not come yet is undecided (shutdown or not): hold the
        # rows from it back; the rest can be translated (the kernel's state carries over).
        syncs = np.flatnonzero(codes == C_SYNC)
        cut = len(codes)
        if len(syncs):
            last = int(syncs[-1])
            tail = codes[last:]
            drives = (tail >= _FIRST_DRIVE_CODE) & (tail < _FIRST_DRIVE_CODE + 2 * _PER_DRIVE)
            rpdo = drives & ((tail - _FIRST_DRIVE_CODE) % _PER_DRIVE == RP)
            if not rpdo.any() and len(tail) < _MAX_CARRY:  # bounded: a SYNC never answered is no shutdown
                cut = last
        self._carry = (codes[cut:], ts[cut:], values[cut:]) if cut < len(codes) else None
        return self._translate(codes[:cut], ts[:cut], values[:cut])

    def flush(self) -> DecodedChunk | None:
        """The rows still waiting at the end of the log."""
        if self._carry is None:
            return None
        codes, ts, values = self._carry
        self._carry = None
        return self._translate(codes, ts, values)

    def _rows(self, chunk: FrameChunk, count: bool) -> tuple[NDArray[np.int16], NDArray[np.int64]]:
        """Row codes and up to three signal values per row (the PDO's objects in mapping order)."""
        aid = chunk.arbitration_id
        codes = self._lut[np.minimum(aid, _STD_ID_SPACE)]
        ours = (codes != CODE_FOREIGN) & ~chunk.is_error
        want = self._dlc[codes]
        reasons = [
            ours & chunk.is_extended,
            ours & chunk.is_remote,
            ours & (want >= 0) & (chunk.length != want),
        ]
        if count:
            self.stats.count_malformed(codes, reasons, chunk.length, self._names)
        codes = mark_rejected(codes, reasons[0] | reasons[1] | reasons[2], chunk.is_error)
        head = payload_head(chunk.data)
        words = head.view("<u8").reshape(len(head))
        values = np.zeros((len(codes), 3), np.int64)
        for code, sigs in self._sig.items():
            rows = np.flatnonzero(codes == code)
            for i, s in enumerate(sigs):
                values[rows, i] = s.raw(words[rows])
        self._rated_torque(codes, head)
        self._services(codes, chunk.timestamp, values)
        if count:
            self.stats.count(chunk, codes, self._names)
        return codes, values

    def _translate(
        self, codes: NDArray[np.int16], ts: NDArray[np.float64], values: NDArray[np.int64]
    ) -> DecodedChunk:
        """The native cycle kernel's messages of these rows (see the module docstring)."""
        n = len(codes)
        ev = np.full(n, EV_NONE, np.int8)
        out = np.zeros((n, 5), np.int64)
        _translate_kernel(
            codes, ts, values, self.period, int(Command.DISABLE), _FIRST_DRIVE_CODE, _PER_DRIVE,
            self._ist, self._fst, ev, out,
        )  # fmt: skip
        return DecodedChunk(codes.astype(np.int8), ts, _kernel_messages(self.layouts, ev, out, ts))


# Kernel state (carried from chunk to chunk).
(
    S_STARTED,
    S_SHUT,
    S_K,
    S_HAVE1_0,
    S_HAVE1_1,
    S_HAVE2_0,
    S_SW0,
    S_SW1,
    S_MOT0,
    S_MOT1,
    S_TQ0,
    S_TQ1,
    S_LOAD0,
    S_INTERVALS,
    S_ON_PERIOD,
    S_ON_GRID,
    _N_ISTATE,
) = range(17)
F_LAST_SYNC, F_FIRST_SYNC, _N_FSTATE = range(3)
_MIN_INTERVALS: Final = 32
"""SYNC intervals seen before skipped cycles are counted from the timestamps at all."""
_ON_GRID_SHARE: Final = 0.9
"""The share of SYNCs on the grid first SYNC + n·T (within a quarter period) that makes a
recording real time: the real-time loop sends each SYNC at its slot of that grid, so its phase
error stays bounded; a lockstep run's intervals, however close to T, random-walk off the grid
(uniform phases put only half within a quarter period)."""
_ON_PERIOD_FRACTION: Final = 0.25
"""An interval within this fraction of the period of it is 'on period' (a real-time run's are,
mostly; a lockstep run's are spread: ~10 % on this machine)."""
# The wire constants the kernels read (module globals: numba freezes them at compile time).
_SW_FAULT: Final = w.SW_FAULT
_SW_WARNING: Final = w.SW_WARNING
_SW_STATE_MASK: Final = w.SW_STATE_MASK
_SW_OPERATION_ENABLED: Final = w.SW_OPERATION_ENABLED
_CW_ENABLE_OPERATION: Final = w.CW_ENABLE_OPERATION
_FAULT, _ENABLED, _DISABLED = int(DriveState.FAULT), int(DriveState.ENABLED), int(DriveState.DISABLED)


@njit(cache=True)
def _drive_state(sw: int) -> int:
    """The FEEDBACK state of a statusword, as the master reads it (loop/cia402.py ``_tpdo``)."""
    state = _FAULT if sw & _SW_FAULT else _ENABLED
    if (sw & _SW_STATE_MASK) != _SW_OPERATION_ENABLED or sw & _SW_WARNING:
        state = _FAULT if sw & _SW_FAULT else _DISABLED
    return state


@njit(cache=True)
def _shutdown_syncs(
    codes: NDArray[np.int16], values: NDArray[np.int64], first: int, per: int
) -> NDArray[np.bool_]:
    """Which SYNC rows are the shutdown's: the first RPDO after them is not "enable operation"."""
    n = len(codes)
    shutdown = np.zeros(n, np.bool_)
    next_cw = -1
    for row in range(n - 1, -1, -1):
        c = codes[row]
        if first <= c < first + 2 * per and (c - first) % per == RP:
            next_cw = values[row, 0]
        elif c == C_SYNC:
            shutdown[row] = next_cw != -1 and next_cw != _CW_ENABLE_OPERATION
            next_cw = -1
    return shutdown


@njit(cache=True)
def cycle_index(
    t: float,
    period: float,
    ist: NDArray[np.int64],
    fst: NDArray[np.float64],
    s_started: int,
    s_k: int,
    s_intervals: int,
    f_last: int,
    f_first: int,
) -> int:
    """The index of a cycle beginning at ``t`` (see the module docstring: skips only in real
    time), on a reader's kernel state: ``ist[s_started]``, ``ist[s_k]``, the three counters
    ``ist[s_intervals : s_intervals + 3]`` (intervals, on period, on grid), and the last and
    first cycle start ``fst[f_last]``, ``fst[f_first]``. The ODrive reader uses it too."""
    if ist[s_started] == 0:
        ist[s_started] = 1
        ist[s_k] = 0
        fst[f_first] = t
    else:
        dt = t - fst[f_last]
        dk = 1
        n_int, n_on, n_grid = ist[s_intervals], ist[s_intervals + 1], ist[s_intervals + 2]
        if n_int >= _MIN_INTERVALS and 2 * n_on >= n_int and n_grid >= _ON_GRID_SHARE * n_int:
            dk = max(1, int(np.floor(dt / period + 0.5)))  # a real-time run: count skips
        ist[s_intervals] += 1
        if abs(dt - period) < _ON_PERIOD_FRACTION * period:
            ist[s_intervals + 1] += 1
        phase = (t - fst[f_first]) / period
        if abs(phase - np.floor(phase + 0.5)) < _ON_PERIOD_FRACTION:
            ist[s_intervals + 2] += 1
        ist[s_k] += dk
    fst[f_last] = t
    return int(ist[s_k])


@njit(cache=True)
def _next_k(t: float, period: float, ist: NDArray[np.int64], fst: NDArray[np.float64]) -> int:
    """The cycle index of a SYNC at ``t``; no TPDO of the new cycle is in yet."""
    k = cycle_index(t, period, ist, fst, S_STARTED, S_K, S_INTERVALS, F_LAST_SYNC, F_FIRST_SYNC)
    ist[S_HAVE1_0] = 0
    ist[S_HAVE1_1] = 0
    ist[S_HAVE2_0] = 0
    return k


@njit(cache=True)
def _translate_kernel(
    codes: NDArray[np.int16],
    ts: NDArray[np.float64],
    values: NDArray[np.int64],
    period: float,
    cmd_disable: int,
    first: int,
    per: int,
    ist: NDArray[np.int64],
    fst: NDArray[np.float64],
    ev: NDArray[np.int8],
    out: NDArray[np.int64],
) -> None:
    """Rows in log order -> native cycle events in ``ev`` / ``out`` (a, b, c, cyc, st)."""
    shutdown = _shutdown_syncs(codes, values, first, per)
    for row in range(len(codes)):
        c = codes[row]
        if ist[S_SHUT] != 0:
            return  # after the shutdown's SYNC: nothing belongs to a cycle
        if c == C_SYNC:
            if shutdown[row]:
                ist[S_SHUT] = 1
                ev[row] = EV_CMD0
                out[row, 0] = cmd_disable
            else:
                ev[row] = EV_SYNC
                out[row, 0] = _next_k(ts[row], period, ist, fst) & 255
            continue
        j = (c - first) // per
        kind = (c - first) % per
        if c < first or j > 1:
            continue
        cyc = ist[S_K] & 15
        if kind == T1:
            ist[S_HAVE1_0 + j] = 1
            ist[S_SW0 + j] = values[row, 0]
            ist[S_MOT0 + j] = values[row, 1]
            ist[S_TQ0 + j] = values[row, 2]
        elif kind == T2 and j == 0:
            ist[S_HAVE2_0] = 1
            ist[S_LOAD0] = values[row, 0]
        elif kind == RP:
            if values[row, 0] == _CW_ENABLE_OPERATION:
                ev[row] = EV_SP0 + j
                out[row, 0] = values[row, 1]
                out[row, 1] = cyc  # the setpoint message's second signal
            else:
                ev[row] = EV_CMD0 + j
                out[row, 0] = cmd_disable
            continue
        else:
            continue
        if ist[S_HAVE1_0 + j] != 0 and (j == 1 or ist[S_HAVE2_0] != 0):
            ev[row] = EV_FB0 + j
            out[row, 0] = (
                ist[S_LOAD0] if j == 0 else 0
            )  # a drive without TPDO2: load 0 (the law reads drive 1's)
            out[row, 1] = ist[S_MOT0 + j]
            out[row, 2] = ist[S_TQ0 + j]
            out[row, 3] = cyc
            out[row, 4] = _drive_state(ist[S_SW0 + j])
            ist[S_HAVE1_0 + j] = 0
            if j == 0:
                ist[S_HAVE2_0] = 0
