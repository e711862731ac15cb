"""Vectorized decoding of dad-hil frames and the per-cycle reconstruction of a recorded run.

Two stages turn the `FrameChunk` arrays of :mod:`dad_hil.logs.chunk` (as :mod:`dad_hil.logs.frames`
reads them) into what the metrics need.

**Decode** (:class:`VectorDecoder`): one numpy pass per chunk. Every row gets a *code* (foreign,
error frame, malformed, or one of our messages) from a lookup table indexed by arbitration id;
rows of each message are grouped with one stable sort by code; each signal is then
``(word >> start) & mask`` (sign-extended, scaled) over the message's 64-bit payload words. The
start bits, lengths, signedness, scales, offsets, ranges and enum tables are read from the CAN
database through :class:`~dad_hil.protocol.Protocol` (its ``database`` and id table), so the DBC
stays the one source of truth; the tests prove the result equal to cantools' ``decode_message``
and the accept/reject decision equal to :meth:`Protocol.parse` on the same frames. Receiver rules
(as :meth:`Protocol.parse`): an error frame is never data; a frame of one of our ids that is
extended, remote, of the wrong length or carries an undefined enum / out-of-range value is
*malformed* (counted, not used); every other id is *foreign* (counted). The CAN FD flag is not
checked, because some log formats (CSV) do not store it.

**Reconstruct** (:class:`CycleBuilder`): a jitted state machine over the decoded frames in log
order rebuilds the controller's view of every cycle (DESIGN.md §3, :mod:`dad_hil.realtime`):

* SYNC opens cycle k. The run numbers its cycles from 0 and SYNC carries k mod 256, so the
  first SYNC's counter is its k (cycles the run skipped before it included); from there k
  follows the SYNC counter with its wrap (Δk = Δcounter mod 256, plus whole wraps when the SYNC
  timestamps say that many periods passed), so cycles the run skipped after an overrun keep
  their true time t = k·period. A SYNC repeating the previous counter with no time gap is a
  duplicate and ignored.
* FEEDBACK of drive j is used for cycle k when it arrives after SYNC k and before the first
  SETPOINT answering k, carries cycle = k mod 16, and not both drives have answered yet (the
  loop stops collecting then); any other feedback is stale (counted).
* the first SETPOINT per drive with cycle = k mod 16 is what the controller sent for cycle k.
  The controller zeroes both setpoints before disabling the drives, so when DRIVE_COMMAND
  DISABLE follows, the last zero setpoint before it belongs to the shutdown, not to the cycle.
* a cycle is recorded when it was answered by a setpoint; the last cycle of a log (or the one
  interrupted by the shutdown) without a setpoint for every drive is one the run never
  completed (a safety stop, or the damage in a truncated file) and is dropped, as the run
  drops it.
* on each recorded cycle the positions of the drives that answered are unwrapped with the
  :class:`~dad_hil.protocol.Unwrapper` rule; when both answered, the law ran: θ and r(t) are
  those of this cycle, otherwise they, the setpoints and the measured currents hold their last
  values -- exactly what the real-time loop records.

So for a log of our own the rebuilt series equal the run's recorded ones value for value, and
``compute_metrics`` gives the run's numbers.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
from cantools.database.can.signal import Signal
from numpy.typing import NDArray

from dad_hil.control.reference import reference
from dad_hil.errors import LogError
from dad_hil.jit import njit
from dad_hil.logs.chunk import FrameChunk
from dad_hil.logs.spill import ColumnFile, SpillDir
from dad_hil.protocol import SYNC_NODE, Command, MessageKind, Protocol

__all__ = [
    "BOTH_DRIVES",
    "CODE_ERROR_FRAME",
    "CODE_FOREIGN",
    "CODE_MALFORMED",
    "CycleBuilder",
    "CycleRows",
    "DecodeStats",
    "DecodedChunk",
    "DecodedMessage",
    "MessageLayout",
    "SignalLayout",
    "VectorDecoder",
]

# --- row codes ---------------------------------------------------------------------------------

CODE_FOREIGN: Final = 0
"""A frame whose id is not one of ours (counted, never decoded)."""
CODE_ERROR_FRAME: Final = 1
"""A CAN error frame: a bus event, never data."""
CODE_MALFORMED: Final = 2
"""A frame of one of our ids that the receiver rejects (wrong length, remote, extended, bad value)."""
_FIRST_MESSAGE_CODE: Final = 3

_STD_ID_SPACE: Final = 1 << 11
"""Size of the 11-bit id space; larger ids index the table's last slot (foreign)."""
_WORD_BYTES: Final = 8
"""Our payloads fit one little-endian 64-bit word (the protocol refuses longer messages)."""
_RANGE_SLACK_LSB: Final = 1e-6
"""Float slack (in LSB) on a DBC [min|max], the same as the protocol's receiver applies."""

# Why a frame of one of our ids is malformed (columns of DecodeStats.malformed).
MALFORMED_REASONS: Final = ("extended", "remote", "length", "value")
_R_EXTENDED, _R_REMOTE, _R_LENGTH, _R_VALUE = range(4)

_FOREIGN_IDS_KEPT: Final = 4096
"""Distinct foreign ids counted one by one; more are lumped together (bounded memory)."""


# --- layouts read from the DBC -----------------------------------------------------------------


@dataclass(frozen=True)
class SignalLayout:
    """One signal's bit placement, scaling and receiver checks, read from the CAN database."""

    name: str
    start: int
    length: int
    signed: bool
    scale: float
    offset: float
    raw_lo: int
    """Smallest raw value the receiver accepts."""
    raw_hi: int
    choices: frozenset[int] | None
    """Raw values with a VAL_ entry when the signal is an enum (others are rejected)."""

    @property
    def checked(self) -> bool:
        """Whether some raw value of the signal's type is rejected (so decoding must check)."""
        type_lo = -(1 << (self.length - 1)) if self.signed else 0
        type_hi = (1 << (self.length - 1)) - 1 if self.signed else (1 << self.length) - 1
        return self.choices is not None or (self.raw_lo, self.raw_hi) != (type_lo, type_hi)

    @classmethod
    def from_signal(cls, sig: Signal) -> SignalLayout:
        """Read a cantools signal; the protocol has already refused what the fast path cannot do."""
        if sig.byte_order != "little_endian" or sig.start + sig.length > 8 * _WORD_BYTES:
            raise LogError(f"signal {sig.name}: only little-endian signals within 8 bytes are supported")
        type_lo = -(1 << (sig.length - 1)) if sig.is_signed else 0
        type_hi = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
        scale, offset = float(sig.scale), float(sig.offset)
        lo_phys = -math.inf if sig.minimum is None else (float(sig.minimum) - offset) / scale
        hi_phys = math.inf if sig.maximum is None else (float(sig.maximum) - offset) / scale
        lo_raw, hi_raw = min(lo_phys, hi_phys), max(lo_phys, hi_phys)
        raw_lo = type_lo if math.isinf(lo_raw) else max(type_lo, math.ceil(lo_raw - _RANGE_SLACK_LSB))
        raw_hi = type_hi if math.isinf(hi_raw) else min(type_hi, math.floor(hi_raw + _RANGE_SLACK_LSB))
        choices = frozenset(int(v) for v in sig.choices) if sig.choices else None
        return cls(sig.name, sig.start, sig.length, sig.is_signed, scale, offset, raw_lo, raw_hi, choices)

    def raw(self, words: NDArray[np.uint64]) -> NDArray[np.int64]:
        """The raw (integer) values of this signal in each 64-bit little-endian payload word."""
        mask = np.uint64((1 << self.length) - 1)
        raw = ((words >> np.uint64(self.start)) & mask).astype(np.int64)
        if self.signed:
            sign = np.int64(1 << (self.length - 1))
            # two's complement: subtract 2^length where the sign bit is set, without a branch
            raw -= (raw & sign) << np.int64(1)
        return raw

    def physical(self, raw: NDArray[np.signedinteger[Any]]) -> NDArray[np.float64]:
        """``raw·scale + offset``, the same float arithmetic as cantools' decode."""
        return np.asarray(raw * self.scale + self.offset, dtype=np.float64)

    def valid(self, raw: NDArray[np.int64]) -> NDArray[np.bool_]:
        """Which raw values the receiver accepts (DBC range and enum table)."""
        ok = (raw >= self.raw_lo) & (raw <= self.raw_hi)
        if self.choices is not None:
            ok &= np.isin(raw, np.fromiter(self.choices, np.int64))
        return ok


@dataclass(frozen=True)
class MessageLayout:
    """One of our messages: DBC name, id, kind, drive node, length, signals, and its row code."""

    name: str
    frame_id: int
    kind: MessageKind
    node: int
    dlc: int
    code: int
    signals: tuple[SignalLayout, ...]

    def signal(self, name: str) -> SignalLayout:
        """The signal called ``name``."""
        for s in self.signals:
            if s.name == name:
                return s
        raise KeyError(f"{self.name} has no signal {name}")


# --- decoded chunks ------------------------------------------------------------------------------


@dataclass(frozen=True)
class DecodedMessage:
    """The valid frames of one message in a chunk: their rows, timestamps and raw signal values."""

    layout: MessageLayout
    rows: NDArray[np.int64]
    """Row numbers in the chunk, ascending (log order)."""
    timestamp: NDArray[np.float64]
    raw: Mapping[str, NDArray[np.int64]]

    def __len__(self) -> int:
        return len(self.rows)

    def physical(self, name: str) -> NDArray[np.float64]:
        """Physical values of signal ``name`` (what cantools ``decode_message`` returns, unscaled enums)."""
        return self.layout.signal(name).physical(self.raw[name])

    def named_signals(self) -> dict[str, NDArray[np.float64]]:
        """Every signal by name in physical units, plus ``timestamp``."""
        out = {"timestamp": self.timestamp}
        out.update({s.name: s.physical(self.raw[s.name]) for s in self.layout.signals})
        return out


@dataclass(frozen=True)
class DecodedChunk:
    """One chunk after decoding: the final code of every row and the valid frames per message."""

    codes: NDArray[np.int8]
    timestamp: NDArray[np.float64]
    messages: Mapping[str, DecodedMessage]

    def __len__(self) -> int:
        return len(self.codes)


@dataclass
class DecodeStats:
    """Counters over every chunk decoded so far (bounded memory whatever the log size)."""

    frames: int = 0
    messages: dict[str, int] = field(default_factory=dict)
    foreign_frames: int = 0
    foreign_ids: dict[int, int] = field(default_factory=dict)
    foreign_other: int = 0
    """Foreign frames whose id was not counted one by one (beyond the first distinct ids)."""
    error_frames: int = 0
    malformed_frames: int = 0
    malformed: dict[str, dict[str, int]] = field(default_factory=dict)
    """Per message name: how many frames were rejected for each of MALFORMED_REASONS."""
    lengths_seen: dict[str, dict[int, int]] = field(default_factory=dict)
    """Per message name: the data lengths of its frames rejected for length (to say what the log has)."""
    first_timestamp: float | None = None
    last_timestamp: float | None = None

    def as_dict(self, top_foreign: int = 20) -> dict[str, Any]:
        """JSON-able summary (the ``top_foreign`` most frequent foreign ids by hex id)."""
        ids = sorted(self.foreign_ids.items(), key=lambda kv: (-kv[1], kv[0]))[:top_foreign]
        return {
            "frames": self.frames,
            "messages": dict(sorted(self.messages.items())),
            "foreign_frames": self.foreign_frames,
            "foreign_ids": {f"0x{i:03X}": n for i, n in ids},
            "foreign_ids_not_listed": self.foreign_other,
            "error_frames": self.error_frames,
            "malformed_frames": self.malformed_frames,
            "malformed": self.malformed,
            "first_timestamp": self.first_timestamp,
            "last_timestamp": self.last_timestamp,
        }


# --- the decoder ---------------------------------------------------------------------------------


def _layouts(proto: Protocol) -> tuple[MessageLayout, ...]:
    """Every message of the protocol's configured nodes, with signals read from its CAN database."""
    out: list[MessageLayout] = []
    code = _FIRST_MESSAGE_CODE
    for kind in MessageKind:
        nodes = (SYNC_NODE,) if kind == MessageKind.SYNC else proto.node_ids
        for node in nodes:
            fid = proto.frame_id(kind, node)
            msg = proto.database.get_message_by_frame_id(fid)
            signals = tuple(SignalLayout.from_signal(s) for s in msg.signals)
            out.append(MessageLayout(msg.name, fid, kind, node, proto.dlc(kind), code, signals))
            code += 1
    if code > np.iinfo(np.int8).max:
        raise LogError(f"too many configured drives ({len(proto.node_ids)}) for the decoder's row codes")
    return tuple(out)


class VectorDecoder:
    """Decodes whole chunks of frames with numpy, per arbitration id, from the protocol's DBC."""

    def __init__(self, proto: Protocol) -> None:
        self.proto = proto
        self.layouts: tuple[MessageLayout, ...] = _layouts(proto)
        self.by_name: dict[str, MessageLayout] = {m.name: m for m in self.layouts}
        self.by_code: dict[int, MessageLayout] = {m.code: m for m in self.layouts}
        self.n_codes = _FIRST_MESSAGE_CODE + len(self.layouts)
        # id -> code for 11-bit ids; one extra slot for every larger id (foreign)
        self._lut = np.full(_STD_ID_SPACE + 1, CODE_FOREIGN, np.int8)
        self._dlc = np.zeros(self.n_codes, np.int16)
        for m in self.layouts:
            self._lut[m.frame_id] = m.code
            self._dlc[m.code] = m.dlc
        self.stats = DecodeStats()

    def layout(self, kind: MessageKind, node: int = SYNC_NODE) -> MessageLayout:
        """The layout of ``kind`` for drive ``node`` (SYNC: no node)."""
        fid = self.proto.frame_id(kind, node)
        return next(m for m in self.layouts if m.frame_id == fid)

    def decode(self, chunk: FrameChunk, *, count: bool = True) -> DecodedChunk:
        """Classify every row, group rows per message and decode their signals (raw integers).

        With ``count`` the frames are added to :attr:`stats`.
        """
        aid = chunk.arbitration_id
        codes = self._lut[np.minimum(aid, _STD_ID_SPACE)]
        ours = (codes >= _FIRST_MESSAGE_CODE) & ~chunk.is_error  # an error frame is only ever that
        reasons: list[NDArray[np.bool_]] = [
            ours & chunk.is_extended,
            ours & chunk.is_remote,
            ours & (chunk.length != self._dlc[codes]),
        ]
        bad = reasons[0] | reasons[1] | reasons[2]
        any_bad = bool(bad.any())
        if any_bad and count:
            self._count_malformed(codes, reasons, chunk.length)
        codes = np.where(bad, np.int8(CODE_MALFORMED), codes) if any_bad else codes
        if chunk.is_error.any():
            codes = np.where(chunk.is_error, np.int8(CODE_ERROR_FRAME), codes)

        words = self._words(chunk.data)
        # One stable sort groups the rows of every code, each group in log order.
        order = np.argsort(codes, kind="stable")
        bounds = np.concatenate(([0], np.cumsum(np.bincount(codes, minlength=self.n_codes))))
        messages: dict[str, DecodedMessage] = {}
        value_bad: list[NDArray[np.int64]] = []
        for m in self.layouts:
            lo, hi = bounds[m.code], bounds[m.code + 1]
            if lo == hi:
                continue
            rows = order[lo:hi]
            w = words[rows]
            raw = {s.name: s.raw(w) for s in m.signals}
            ok: NDArray[np.bool_] | None = None
            for s in m.signals:
                if s.checked:
                    v = s.valid(raw[s.name])
                    ok = v if ok is None else ok & v
            if ok is not None and not ok.all():
                value_bad.append(rows[~ok])
                if count:
                    self._reason(m.name, _R_VALUE, int(np.count_nonzero(~ok)))
                rows = rows[ok]
                raw = {k: v[ok] for k, v in raw.items()}
            if len(rows):
                messages[m.name] = DecodedMessage(m, rows, chunk.timestamp[rows], raw)
        if value_bad:
            codes[np.concatenate(value_bad)] = CODE_MALFORMED
        if count:
            self._count(chunk, codes, messages)
        return DecodedChunk(codes, chunk.timestamp, messages)

    @staticmethod
    def _words(data: NDArray[np.uint8]) -> NDArray[np.uint64]:
        """The first 8 payload bytes of every row as one little-endian uint64 (bytes past length are 0)."""
        head = data if data.shape[1] == _WORD_BYTES else np.ascontiguousarray(data[:, :_WORD_BYTES])
        return head.view("<u8").reshape(len(head))

    def _reason(self, name: str, reason: int, n: int) -> None:
        per = self.stats.malformed.setdefault(name, dict.fromkeys(MALFORMED_REASONS, 0))
        per[MALFORMED_REASONS[reason]] += n
        self.stats.malformed_frames += n

    def _count_malformed(
        self, codes: NDArray[np.int8], reasons: list[NDArray[np.bool_]], length: NDArray[np.uint8]
    ) -> None:
        # First reason wins, so each frame is counted once.
        taken = np.zeros(len(codes), np.bool_)
        for r, mask in enumerate(reasons):
            mask = mask & ~taken
            taken |= mask
            if not mask.any():
                continue
            per_code = np.bincount(codes[mask], minlength=self.n_codes)
            for code in np.flatnonzero(per_code):
                self._reason(self.by_code[int(code)].name, r, int(per_code[code]))
            if r == _R_LENGTH:
                for code in np.flatnonzero(per_code):
                    name = self.by_code[int(code)].name
                    lens, cnt = np.unique(length[mask & (codes == code)], return_counts=True)
                    seen = self.stats.lengths_seen.setdefault(name, {})
                    for ln, c in zip(lens.tolist(), cnt.tolist(), strict=True):
                        seen[int(ln)] = seen.get(int(ln), 0) + int(c)

    def _count(
        self, chunk: FrameChunk, codes: NDArray[np.int8], messages: Mapping[str, DecodedMessage]
    ) -> None:
        st = self.stats
        n = len(codes)
        if n == 0:
            return
        st.frames += n
        for name, dm in messages.items():
            st.messages[name] = st.messages.get(name, 0) + len(dm)
        st.error_frames += int(np.count_nonzero(chunk.is_error))
        foreign = codes == CODE_FOREIGN
        n_foreign = int(np.count_nonzero(foreign))
        if n_foreign:
            st.foreign_frames += n_foreign
            ids, cnt = np.unique(chunk.arbitration_id[foreign], return_counts=True)
            for i, c in zip(ids.tolist(), cnt.tolist(), strict=True):
                if i in st.foreign_ids or len(st.foreign_ids) < _FOREIGN_IDS_KEPT:
                    st.foreign_ids[i] = st.foreign_ids.get(i, 0) + c
                else:
                    st.foreign_other += c
        lo, hi = float(chunk.timestamp.min()), float(chunk.timestamp.max())
        st.first_timestamp = lo if st.first_timestamp is None else min(st.first_timestamp, lo)
        st.last_timestamp = hi if st.last_timestamp is None else max(st.last_timestamp, hi)


def decode_signals(decoder: VectorDecoder, chunks: Iterable[FrameChunk]) -> dict[str, dict[str, Any]]:
    """Every valid frame of every message, as named physical signal arrays per message name.

    Convenience for small logs and tests (it concatenates everything in memory).
    """
    parts: dict[str, list[dict[str, NDArray[np.float64]]]] = {}
    for chunk in chunks:
        for name, dm in decoder.decode(chunk).messages.items():
            parts.setdefault(name, []).append(dm.named_signals())
    return {name: {key: np.concatenate([p[key] for p in ps]) for key in ps[0]} for name, ps in parts.items()}


# --- cycle reconstruction -------------------------------------------------------------------------

# Event types fed to the kernel (index 0/1 = the first/second configured drive).
EV_NONE, EV_SYNC, EV_FB0, EV_FB1, EV_SP0, EV_SP1, EV_CMD0, EV_CMD1 = -1, 0, 1, 2, 3, 4, 5, 6

BOTH_DRIVES: Final = 3
"""``fb_mask`` / ``sp_mask`` value when both drives' frames are there (bits 0 and 1)."""
_SYNC_COUNTER_MOD: Final = 256
_RAW_CURRENT_BITS: Final = 32
"""Raw currents are kept as int32 per cycle (the DBC's are 16 bits)."""
_CYCLE_MOD: Final = 16

# Integer state of the kernel (carried from chunk to chunk).
(
    I_STARTED,
    I_K,
    I_COUNTER,
    I_CYC,
    I_WINDOW,
    I_DISABLE,
    I_FB_HAVE0,
    I_FB_HAVE1,
    I_FB_LOAD0,
    I_FB_LOAD1,
    I_FB_MOTOR0,
    I_FB_MOTOR1,
    I_FB_CUR0,
    I_FB_CUR1,
    I_FB_STATE0,
    I_FB_STATE1,
    I_SP_N0,
    I_SP_N1,
    I_SP_VAL0,
    I_SP_VAL1,
    I_SP_LAST_OK0,
    I_SP_LAST_OK1,
    I_SP_LAST_VAL0,
    I_SP_LAST_VAL1,
    I_U0,
    I_U1,
    I_IM0,
    I_IM1,
    I_ST0,
    I_ST1,
    I_UNW_LOAD_INIT0,
    I_UNW_LOAD_INIT1,
    I_UNW_LOAD_LAST0,
    I_UNW_LOAD_LAST1,
    I_UNW_LOAD0,
    I_UNW_LOAD1,
    I_UNW_MOT_INIT0,
    I_UNW_MOT_INIT1,
    I_UNW_MOT_LAST0,
    I_UNW_MOT_LAST1,
    I_UNW_MOT0,
    I_UNW_MOT1,
    I_LAW_K,
    I_THETA,
    # counters reported to the user
    I_STALE,
    I_DUP_FB,
    I_DUP_SYNC,
    I_SKIPPED,
    I_MISSED0,
    I_MISSED1,
    I_NO_SP,
    I_SP_MISMATCH,
    I_BEFORE,
    I_DROPPED,
    I_SYNCS,
    N_ISTATE,
) = range(56)
F_SYNC_TS, F_FB_TS0, F_FB_TS1, N_FSTATE = range(4)

# Columns of the kernel's per-cycle output.
(
    C_K,
    C_FB_MASK,
    C_SP_MASK,
    C_LOAD0,
    C_MOTOR0,
    C_MOTOR1,
    C_LAW_K,
    C_THETA,
    C_U0,
    C_U1,
    C_IM0,
    C_IM1,
    C_ST0,
    C_ST1,
    N_COLS_I,
) = range(15)
C_SYNC_TS, C_LATENCY, N_COLS_F = range(3)


@njit(cache=True)
def _unwrap(ist: NDArray[np.int64], i_init: int, i_last: int, i_val: int, raw: int, bits: int) -> int:
    """Unwrapper.update with reference 0 (the wire value is the first count), on kernel state."""
    mod = np.int64(1) << bits
    half = mod >> 1
    mask = mod - 1
    if ist[i_init] == 0:
        val = ((raw + half) & mask) - half
        ist[i_init] = 1
    else:
        val = ist[i_val] + (((raw - ist[i_last] + half) & mask) - half)
    ist[i_last] = raw
    ist[i_val] = val
    return int(val)


@njit(cache=True)
def _close_cycle(
    ist: NDArray[np.int64],
    fst: NDArray[np.float64],
    out_i: NDArray[np.int64],
    out_f: NDArray[np.float64],
    n_out: int,
    at_end: bool,
    load_bits: int,
    motor_bits: int,
) -> int:
    """Finish the open cycle: record it as the real-time loop did, or drop it if never answered.

    The last cycle of a log (or the one the shutdown interrupted) counts only with a setpoint for
    every drive: a truncated file may stop between them, and that cycle was never completed.
    """
    final = at_end or ist[I_DISABLE] != 0
    # int(): numba adds booleans as integers, numpy (DAD_HIL_NO_JIT) as a logical or (True + True is True)
    n_answered = int(ist[I_SP_N0] > 0) + int(ist[I_SP_N1] > 0)
    answered = n_answered == 2 if final else n_answered > 0
    if not answered and final:
        ist[I_DROPPED] += 1
        return n_out
    if not answered:
        ist[I_NO_SP] += 1
    fb_mask = 0
    for j in range(2):
        if ist[I_FB_HAVE0 + j] != 0:
            fb_mask |= 1 << j
            _unwrap(
                ist,
                I_UNW_LOAD_INIT0 + j,
                I_UNW_LOAD_LAST0 + j,
                I_UNW_LOAD0 + j,
                ist[I_FB_LOAD0 + j],
                load_bits,
            )
            _unwrap(
                ist,
                I_UNW_MOT_INIT0 + j,
                I_UNW_MOT_LAST0 + j,
                I_UNW_MOT0 + j,
                ist[I_FB_MOTOR0 + j],
                motor_bits,
            )
            ist[I_IM0 + j] = ist[I_FB_CUR0 + j]
            ist[I_ST0 + j] = ist[I_FB_STATE0 + j]
        else:
            ist[I_MISSED0 + j] += 1
    latency = np.nan
    if fb_mask == BOTH_DRIVES:  # the law ran on drive 1's load counts at t = k·T
        ist[I_LAW_K] = ist[I_K]
        ist[I_THETA] = ist[I_UNW_LOAD0]
        latency = max(fst[F_FB_TS0], fst[F_FB_TS1]) - fst[F_SYNC_TS]
    sp_mask = 0
    for j in range(2):
        if ist[I_SP_N0 + j] > 0:
            sp_mask |= 1 << j
            ist[I_U0 + j] = ist[I_SP_VAL0 + j]
    row = out_i[n_out]
    row[C_K] = ist[I_K]
    row[C_FB_MASK] = fb_mask
    row[C_SP_MASK] = sp_mask
    row[C_LOAD0] = ist[I_UNW_LOAD0]
    row[C_MOTOR0] = ist[I_UNW_MOT0]
    row[C_MOTOR1] = ist[I_UNW_MOT1]
    row[C_LAW_K] = ist[I_LAW_K]
    row[C_THETA] = ist[I_THETA]
    row[C_U0] = ist[I_U0]
    row[C_U1] = ist[I_U1]
    row[C_IM0] = ist[I_IM0]
    row[C_IM1] = ist[I_IM1]
    row[C_ST0] = ist[I_ST0]
    row[C_ST1] = ist[I_ST1]
    out_f[n_out, C_SYNC_TS] = fst[F_SYNC_TS]
    out_f[n_out, C_LATENCY] = latency
    return n_out + 1


@njit(cache=True)
def _cycle_kernel(
    ev: NDArray[np.int8],
    a: NDArray[np.int64],
    b: NDArray[np.int64],
    c: NDArray[np.int64],
    cyc: NDArray[np.int64],
    st: NDArray[np.int64],
    ts: NDArray[np.float64],
    period: float,
    load_bits: int,
    motor_bits: int,
    cmd_disable: int,
    ist: NDArray[np.int64],
    fst: NDArray[np.float64],
    out_i: NDArray[np.int64],
    out_f: NDArray[np.float64],
) -> int:
    """Walk one chunk's events in log order; append finished cycles to out_*; return how many."""
    n_out = 0
    for row in range(len(ev)):
        e = ev[row]
        if e == EV_NONE:
            continue
        if e == EV_SYNC:
            counter = a[row]
            t = ts[row]
            if ist[I_STARTED] != 0:
                dk = (counter - ist[I_COUNTER]) & (_SYNC_COUNTER_MOD - 1)
                # Whole counter wraps only when the timestamps say that many periods passed.
                # Δcounter = 1 is always the next cycle: a lockstep run never skips and may
                # run far slower than the period (a loaded machine, a VM), and the real-time
                # loop never skips a multiple of 256 slots (realtime.py), so it cannot be 257.
                elapsed = (t - fst[F_SYNC_TS]) / period
                wraps = 0
                if dk != 1 and elapsed - dk > 0.5 * _SYNC_COUNTER_MOD:
                    wraps = math.floor((elapsed - dk) / _SYNC_COUNTER_MOD + 0.5)
                if dk == 0 and wraps == 0:
                    ist[I_DUP_SYNC] += 1
                    continue
                n_out = _close_cycle(ist, fst, out_i, out_f, n_out, False, load_bits, motor_bits)
                dk += wraps * _SYNC_COUNTER_MOD
                ist[I_SKIPPED] += dk - 1
                ist[I_K] += dk
            else:
                # The run numbers its cycles from 0 and SYNC carries k mod 256, so the first
                # SYNC's counter is its cycle index (cycles skipped before it included).
                ist[I_STARTED] = 1
                ist[I_K] = counter
                ist[I_LAW_K] = -1
            ist[I_SYNCS] += 1
            ist[I_COUNTER] = counter
            ist[I_CYC] = ist[I_K] & (_CYCLE_MOD - 1)
            ist[I_WINDOW] = 1
            ist[I_DISABLE] = 0
            for j in range(2):
                ist[I_FB_HAVE0 + j] = 0
                ist[I_SP_N0 + j] = 0
                ist[I_SP_LAST_OK0 + j] = 0
            fst[F_SYNC_TS] = t
            continue
        if ist[I_STARTED] == 0:
            ist[I_BEFORE] += 1
            continue
        if e in (EV_FB0, EV_FB1):
            j = e - EV_FB0
            if cyc[row] != ist[I_CYC] or ist[I_WINDOW] == 0:
                ist[I_STALE] += 1
            elif ist[I_FB_HAVE0] != 0 and ist[I_FB_HAVE1] != 0:
                ist[I_DUP_FB] += 1  # the loop stopped collecting once both drives had answered
            else:
                ist[I_FB_HAVE0 + j] = 1
                ist[I_FB_LOAD0 + j] = a[row]
                ist[I_FB_MOTOR0 + j] = b[row]
                ist[I_FB_CUR0 + j] = c[row]
                ist[I_FB_STATE0 + j] = st[row]
                fst[F_FB_TS0 + j] = ts[row]
        elif e in (EV_SP0, EV_SP1):
            j = e - EV_SP0
            if cyc[row] != ist[I_CYC]:
                ist[I_SP_MISMATCH] += 1
                ist[I_SP_LAST_OK0 + j] = 0
            else:
                if ist[I_SP_N0 + j] == 0:
                    ist[I_SP_VAL0 + j] = a[row]
                ist[I_SP_N0 + j] += 1
                ist[I_SP_LAST_OK0 + j] = 1
                ist[I_SP_LAST_VAL0 + j] = a[row]
                ist[I_WINDOW] = 0  # the controller decided: feedback after this is not used
        elif a[row] == cmd_disable and ist[I_DISABLE] == 0:
            # Shutdown: the controller zeroed the setpoints just before DISABLE; those zero
            # setpoints belong to the shutdown, not to the cycle.
            ist[I_DISABLE] = 1
            for j in range(2):
                if ist[I_SP_LAST_OK0 + j] != 0 and ist[I_SP_LAST_VAL0 + j] == 0 and ist[I_SP_N0 + j] > 0:
                    ist[I_SP_N0 + j] -= 1
    return n_out


@njit(cache=True)
def _finish_kernel(
    ist: NDArray[np.int64],
    fst: NDArray[np.float64],
    out_i: NDArray[np.int64],
    out_f: NDArray[np.float64],
    load_bits: int,
    motor_bits: int,
) -> int:
    """Close the last open cycle at the end of the log (dropped when never answered)."""
    if ist[I_STARTED] == 0:
        return 0
    n = _close_cycle(ist, fst, out_i, out_f, 0, True, load_bits, motor_bits)
    ist[I_STARTED] = 0
    return n


@njit(cache=True)
def _references(q: NDArray[np.float64], law_k: NDArray[np.int64], period: float) -> NDArray[np.float64]:
    """r at the time of the last law step of each cycle (0 before the first), with the law's own generator."""
    r = np.zeros(len(law_k))
    for i in range(len(law_k)):
        if law_k[i] >= 0:
            r[i] = reference(q, law_k[i] * period)[0]
    return r


SERIES_BLOCK: Final = 1 << 18
"""Cycles turned into series at a time when the series go to disk."""
_METRIC_SERIES: Final = (
    "t", "r", "theta", "i1_cmd", "i2_cmd", "i1_meas", "i2_meas", "motor1_counts", "motor2_counts",
)  # fmt: skip
_FULL_SERIES: Final = (
    "error", "load_counts", "feedback_ok", "state1", "state2", "sync_time_s", "feedback_latency_s",
)  # fmt: skip


@dataclass(frozen=True)
class CycleRows:
    """The rebuilt control cycles, one row per recorded cycle (compact columns: ~92 bytes a cycle)."""

    k: NDArray[np.int64]
    """The run's cycle index (t = k·period), from the SYNC counter (see the module docstring)."""
    fb_mask: NDArray[np.int8]
    """Bit j set when drive j's feedback was used this cycle (BOTH_DRIVES: the law ran)."""
    sp_mask: NDArray[np.int8]
    """Bit j set when the log holds drive j's setpoint for this cycle (else it was held)."""
    load0: NDArray[np.int64]
    """Drive 1's unwrapped load counts (held when it did not answer)."""
    motor: NDArray[np.int64]
    """(n, 2) unwrapped motor counts per drive (held)."""
    law_k: NDArray[np.int64]
    """Cycle of the last law step (-1 before the first): θ and r(t) are those of that step."""
    theta_counts: NDArray[np.int64]
    """Load counts the last law step ran on."""
    setpoint_raw: NDArray[np.int32]
    """(n, 2) raw SETPOINT current per drive, as sent (held when no frame)."""
    measured_raw: NDArray[np.int32]
    """(n, 2) raw FEEDBACK current per drive (held)."""
    state: NDArray[np.int8]
    """(n, 2) FEEDBACK drive state per drive (held)."""
    sync_time: NDArray[np.float64]
    """SYNC timestamp of the cycle (log clock, s)."""
    feedback_latency: NDArray[np.float64]
    """Later feedback minus SYNC timestamp (s), NaN when not both drives answered."""

    def __len__(self) -> int:
        return len(self.k)

    @staticmethod
    def concat(parts: list[dict[str, NDArray[Any]]]) -> CycleRows:
        """Join blocks of columns (as :func:`_columns` makes them) in order, emptying ``parts``.

        Column by column, each block's array is dropped as soon as it is copied, so the peak is
        the result plus one column, not twice the rows.
        """
        if not parts:
            parts.append(_columns(np.zeros((0, N_COLS_I), np.int64), np.zeros((0, N_COLS_F))))
        cols = {}
        for name in CycleRows.__dataclass_fields__:
            blocks = [p.pop(name) for p in parts]
            cols[name] = blocks[0] if len(blocks) == 1 else np.concatenate(blocks)
            del blocks
        parts.clear()
        return CycleRows(**cols)


def _columns(out_i: NDArray[np.int64], out_f: NDArray[np.float64]) -> dict[str, NDArray[Any]]:
    """The kernel's output block as CycleRows columns (compact dtypes, own memory)."""
    return {
        "k": out_i[:, C_K].copy(),
        "fb_mask": out_i[:, C_FB_MASK].astype(np.int8),
        "sp_mask": out_i[:, C_SP_MASK].astype(np.int8),
        "load0": out_i[:, C_LOAD0].copy(),
        "motor": out_i[:, C_MOTOR0 : C_MOTOR1 + 1].copy(),
        "law_k": out_i[:, C_LAW_K].copy(),
        "theta_counts": out_i[:, C_THETA].copy(),
        "setpoint_raw": out_i[:, C_U0 : C_U1 + 1].astype(np.int32),
        "measured_raw": out_i[:, C_IM0 : C_IM1 + 1].astype(np.int32),
        "state": out_i[:, C_ST0 : C_ST1 + 1].astype(np.int8),
        "sync_time": out_f[:, C_SYNC_TS].copy(),
        "feedback_latency": out_f[:, C_LATENCY].copy(),
    }


class CycleBuilder:
    """Feeds decoded chunks through the reconstruction kernel; :meth:`finish` gives all cycles.

    With a ``spill`` directory the rows go to its files as they are rebuilt and :meth:`finish`
    returns them as read-only memmaps: the memory used no longer grows with the log (~92 bytes
    a cycle otherwise).
    """

    def __init__(self, decoder: VectorDecoder, period_s: float, spill: SpillDir | None = None) -> None:
        proto = decoder.proto
        if len(proto.node_ids) != 2:
            raise LogError(f"log reconstruction needs exactly 2 drives, the config has {len(proto.node_ids)}")
        self.decoder = decoder
        self.period = float(period_s)
        self.load_bits = proto.load_position_bits
        self.motor_bits = proto.motor_position_bits
        n1, n2 = proto.node_ids
        sync = decoder.layout(MessageKind.SYNC)
        fb = [decoder.layout(MessageKind.FEEDBACK, n) for n in (n1, n2)]
        sp = [decoder.layout(MessageKind.SETPOINT, n) for n in (n1, n2)]
        cmd = [decoder.layout(MessageKind.COMMAND, n) for n in (n1, n2)]
        # (message name, event type, [(signal, slot)]) — slots a, b, c, cyc, st of the kernel
        self._plan: list[tuple[str, int, list[tuple[str, str]]]] = [(sync.name, EV_SYNC, [("counter", "a")])]
        for j in range(2):
            self._plan.append(
                (
                    fb[j].name,
                    EV_FB0 + j,
                    [
                        ("load_position", "a"),
                        ("motor_position", "b"),
                        ("current_measured", "c"),
                        ("cycle", "cyc"),
                        ("state", "st"),
                    ],
                )
            )
            self._plan.append((sp[j].name, EV_SP0 + j, [("current_setpoint", "a"), ("cycle", "cyc")]))
            self._plan.append((cmd[j].name, EV_CMD0 + j, [("command", "a")]))
        self.setpoint_signal = sp[0].signal("current_setpoint")
        self.measured_signal = fb[0].signal("current_measured")
        for sig in (self.setpoint_signal, self.measured_signal):
            if sig.length > _RAW_CURRENT_BITS:
                raise LogError(f"signal {sig.name}: more than {_RAW_CURRENT_BITS} bits is not supported")
        self.sync_name = sync.name
        self._ist = np.zeros(N_ISTATE, np.int64)
        self._fst = np.full(N_FSTATE, np.nan)
        self._parts: list[dict[str, NDArray[Any]]] = []
        self._rows: CycleRows | None = None
        self._spill = spill
        self._files: dict[str, ColumnFile] = {}

    def _keep(self, cols: dict[str, NDArray[Any]]) -> None:
        if self._spill is None:
            self._parts.append(cols)
            return
        for name, block in cols.items():
            if name not in self._files:
                self._files[name] = self._spill.column(name, block.dtype, block.shape[1:])
            self._files[name].append(block)

    def feed(self, dc: DecodedChunk) -> None:
        """Run one decoded chunk through the kernel."""
        n = len(dc)
        if n == 0:
            return
        ev = np.full(n, EV_NONE, np.int8)
        slots = {s: np.zeros(n, np.int64) for s in ("a", "b", "c", "cyc", "st")}
        for name, event, mapping in self._plan:
            dm = dc.messages.get(name)
            if dm is None:
                continue
            ev[dm.rows] = event
            for signal, slot in mapping:
                slots[slot][dm.rows] = dm.raw[signal]
        sync = dc.messages.get(self.sync_name)
        cap = (len(sync) if sync is not None else 0) + 1
        out_i = np.empty((cap, N_COLS_I), np.int64)
        out_f = np.empty((cap, N_COLS_F), np.float64)
        m = _cycle_kernel(
            ev, slots["a"], slots["b"], slots["c"], slots["cyc"], slots["st"], dc.timestamp,
            self.period, self.load_bits, self.motor_bits, int(Command.DISABLE),
            self._ist, self._fst, out_i, out_f,
        )  # fmt: skip
        if m:
            self._keep(_columns(out_i[:m], out_f[:m]))

    def finish(self) -> CycleRows:
        """Close the last cycle and return every recorded cycle (call once, at the end of the log)."""
        out_i = np.empty((1, N_COLS_I), np.int64)
        out_f = np.empty((1, N_COLS_F), np.float64)
        m = _finish_kernel(self._ist, self._fst, out_i, out_f, self.load_bits, self.motor_bits)
        if m:
            self._keep(_columns(out_i[:m], out_f[:m]))
        if self._rows is None:
            if self._files:
                self._rows = CycleRows(**{name: f.array() for name, f in self._files.items()})
                self._files.clear()
            else:
                self._rows = CycleRows.concat(self._parts)
        return self._rows

    @property
    def syncs(self) -> int:
        """SYNC frames that opened a cycle so far (duplicates excluded)."""
        return int(self._ist[I_SYNCS])

    def counters(self) -> dict[str, Any]:
        """What the reconstruction counted (JSON-able)."""
        ist = self._ist
        return {
            "syncs": int(ist[I_SYNCS]),
            "skipped_cycles": int(ist[I_SKIPPED]),
            "duplicate_syncs": int(ist[I_DUP_SYNC]),
            "missed_feedback": [int(ist[I_MISSED0]), int(ist[I_MISSED1])],
            "stale_feedback": int(ist[I_STALE]),
            "duplicate_feedback": int(ist[I_DUP_FB]),
            "cycles_without_setpoint": int(ist[I_NO_SP]),
            "setpoints_for_other_cycles": int(ist[I_SP_MISMATCH]),
            "frames_before_first_sync": int(ist[I_BEFORE]),
            "unanswered_cycles_dropped": int(ist[I_DROPPED]),
        }

    def series(
        self,
        rows: CycleRows,
        rad_per_count: float,
        q: NDArray[np.float64],
        *,
        full: bool = True,
        spill: SpillDir | None = None,
        block: int = SERIES_BLOCK,
    ) -> dict[str, NDArray[np.float64]]:
        """Named float series, value for value what the real-time loop records.

        ``rad_per_count`` is radians per load count (2π / counts per rev, computed as the law
        does); ``q`` the packed reference parameters of the config. Without ``full`` only the
        series the metrics need (t, r, theta, currents, motor counts), to save memory on long logs.
        With ``spill`` every series is a memmap in that directory, filled ``block`` rows at a
        time (the same elementwise arithmetic, so the same values).
        """
        n = len(rows)
        names = list(_METRIC_SERIES) + (list(_FULL_SERIES) if full else [])
        if spill is None:
            return self._series_block(rows, 0, n, rad_per_count, q, full)
        out = {name: spill.array(name, (n,)) for name in names}
        for s in range(0, n, block):
            e = min(n, s + block)
            for name, values in self._series_block(rows, s, e, rad_per_count, q, full).items():
                out[name][s:e] = values
        return out

    def _series_block(
        self, rows: CycleRows, s: int, e: int, rad_per_count: float, q: NDArray[np.float64], full: bool
    ) -> dict[str, NDArray[np.float64]]:
        """The series of rows [s, e)."""
        sp, fb = self.setpoint_signal, self.measured_signal
        law_k = np.asarray(rows.law_k[s:e])
        ran = law_k >= 0
        theta = np.where(ran, rows.theta_counts[s:e].astype(np.float64) * rad_per_count, 0.0)
        out = {
            "t": rows.k[s:e].astype(np.float64) * self.period,
            "r": _references(q, law_k, self.period),
            "theta": theta,
            "i1_cmd": sp.physical(rows.setpoint_raw[s:e, 0]),
            "i2_cmd": sp.physical(rows.setpoint_raw[s:e, 1]),
            "i1_meas": fb.physical(rows.measured_raw[s:e, 0]),
            "i2_meas": fb.physical(rows.measured_raw[s:e, 1]),
            "motor1_counts": rows.motor[s:e, 0].astype(np.float64),
            "motor2_counts": rows.motor[s:e, 1].astype(np.float64),
        }
        if full:
            out["error"] = out["theta"] - out["r"]
            out["load_counts"] = rows.load0[s:e].astype(np.float64)
            out["feedback_ok"] = (rows.fb_mask[s:e] == BOTH_DRIVES).astype(np.float64)
            out["state1"] = rows.state[s:e, 0].astype(np.float64)
            out["state2"] = rows.state[s:e, 1].astype(np.float64)
            out["sync_time_s"] = np.asarray(rows.sync_time[s:e])
            out["feedback_latency_s"] = np.asarray(rows.feedback_latency[s:e])
        return out
