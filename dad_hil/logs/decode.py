"""Vectorized decoding of dad-hil frames: `FrameChunk` arrays -> the signals of our messages.

The `FrameChunk` arrays of :mod:`dad_hil.logs.chunk` (as :mod:`dad_hil.logs.frames` reads them) are
decoded here; :mod:`dad_hil.logs.cycles` rebuilds the control cycles from the decoded frames.

**Decode** (:class:`VectorDecoder`): one numpy pass per chunk. Every row gets a *code* (foreign,
error frame, malformed, or one of our messages) from a lookup table indexed by arbitration id;
rows of each message are grouped with one stable sort by code; each signal is then
``(word >> shift) & mask`` (sign-extended, scaled) over the message's 64-bit payload words. The
layouts are the protocol's own (:meth:`Protocol.message_layout`, i.e. :mod:`dad_hil.wire.layout`
read from the CAN database), so the DBC stays the one source of truth and the real-time parser
and this decoder cannot read a signal differently; the tests prove the result equal to
cantools' ``decode_message`` and the accept/reject decision equal to :meth:`Protocol.parse` on
the same frames. Receiver rules
(as :meth:`Protocol.parse`): an error frame is never data; a frame of one of our ids that is
extended, remote, of the wrong length or carries an undefined enum / out-of-range value is
*malformed* (counted, not used); every other id is *foreign* (counted). The CAN FD flag is not
checked, because some log formats (CSV) do not store it.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final, TypeVar
from typing import Protocol as TypingProtocol

import numpy as np
from numpy.typing import NDArray

from dad_hil.errors import LogError
from dad_hil.logs.chunk import FrameChunk
from dad_hil.wire.layout import WORD_BYTES, SignalLayout
from dad_hil.wire.layout import MessageLayout as WireMessageLayout
from dad_hil.wire.protocol import SYNC_NODE, MessageKind, Protocol

__all__ = [
    "CODE_ERROR_FRAME",
    "CODE_FOREIGN",
    "CODE_MALFORMED",
    "RESERVED_CODE_NAMES",
    "DecodeStats",
    "DecodedChunk",
    "DecodedMessage",
    "FrameDecoder",
    "MessageLayout",
    "SignalLayout",
    "VectorDecoder",
    "mark_rejected",
    "payload_head",
]

# --- row codes ---------------------------------------------------------------------------------

CODE_FOREIGN: Final = 0
"""A frame whose id is not one of ours (counted, never decoded)."""
CODE_ERROR_FRAME: Final = 1
"""A CAN error frame: a bus event, never data."""
CODE_MALFORMED: Final = 2
"""A frame of one of our ids that the receiver rejects (wrong length, remote, extended, bad value)."""
_FIRST_MESSAGE_CODE: Final = 3
RESERVED_CODE_NAMES: Final[tuple[str, ...]] = tuple(
    {CODE_FOREIGN: "foreign", CODE_ERROR_FRAME: "error frame", CODE_MALFORMED: "malformed"}[c]
    for c in range(_FIRST_MESSAGE_CODE)
)
"""The names of the row codes below the first message's, indexed by code (the start of every
decoder's code-name table; these codes are never counted as messages)."""

_STD_ID_SPACE: Final = 1 << 11
"""Size of the 11-bit id space; larger ids index the table's last slot (foreign)."""

# Why a frame of one of our ids is malformed (columns of DecodeStats.malformed).
MALFORMED_REASONS: Final = ("extended", "remote", "length", "value")
_R_EXTENDED, _R_REMOTE, _R_LENGTH, _R_VALUE = range(4)

_FOREIGN_IDS_KEPT: Final = 4096
"""Distinct foreign ids counted one by one; more are lumped together (bounded memory)."""


# --- layouts read from the DBC -----------------------------------------------------------------


@dataclass(frozen=True)
class MessageLayout(WireMessageLayout):
    """One of our messages as the decoder sees it: the wire layout plus its kind, drive node and
    row code. Its signals are :class:`~dad_hil.wire.layout.SignalLayout` (the protocol's own)."""

    kind: MessageKind
    node: int
    code: int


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

    def count(self, chunk: FrameChunk, codes: NDArray[np.signedinteger[Any]], names: Sequence[str]) -> None:
        """Add one chunk's frames by their final row codes ``codes`` (code ``c`` of message
        ``names[c]``; what :meth:`count_malformed` counts is not counted again here)."""
        n = len(codes)
        if n == 0:
            return
        self.frames += n
        per = np.bincount(codes, minlength=len(names))
        for code in np.flatnonzero(per[_FIRST_MESSAGE_CODE:]) + _FIRST_MESSAGE_CODE:
            name = names[int(code)]
            self.messages[name] = self.messages.get(name, 0) + int(per[code])
        self.error_frames += int(np.count_nonzero(chunk.is_error))
        foreign = codes == CODE_FOREIGN
        n_foreign = int(np.count_nonzero(foreign))
        if n_foreign:
            self.foreign_frames += n_foreign
            ids, cnt = np.unique(chunk.arbitration_id[foreign], return_counts=True)
            for i, c in zip(ids.tolist(), cnt.tolist(), strict=True):
                if i in self.foreign_ids or len(self.foreign_ids) < _FOREIGN_IDS_KEPT:
                    self.foreign_ids[i] = self.foreign_ids.get(i, 0) + c
                else:
                    self.foreign_other += c
        lo, hi = float(chunk.timestamp.min()), float(chunk.timestamp.max())
        self.first_timestamp = lo if self.first_timestamp is None else min(self.first_timestamp, lo)
        self.last_timestamp = hi if self.last_timestamp is None else max(self.last_timestamp, hi)

    def count_malformed(
        self,
        codes: NDArray[np.signedinteger[Any]],
        reasons: Sequence[NDArray[np.bool_]],
        length: NDArray[np.uint8],
        names: Sequence[str],
    ) -> None:
        """Add the frames a receiver rejects: ``reasons[r]`` marks the rows rejected for
        ``MALFORMED_REASONS[r]``, each named by its code as looked up by id (``names[codes[row]]``);
        for the length reason the lengths seen are kept too."""
        # First reason wins, so each frame is counted once.
        taken = np.zeros(len(codes), np.bool_)
        for r, mask in enumerate(reasons):
            mask = mask & ~taken
            taken |= mask
            if not mask.any():
                continue
            per_code = np.bincount(codes[mask], minlength=len(names))
            for code in np.flatnonzero(per_code):
                name = names[int(code)]
                self.add_malformed(name, r, int(per_code[code]))
                if r == _R_LENGTH:
                    lens, cnt = np.unique(length[mask & (codes == code)], return_counts=True)
                    seen = self.lengths_seen.setdefault(name, {})
                    for ln, c in zip(lens.tolist(), cnt.tolist(), strict=True):
                        seen[int(ln)] = seen.get(int(ln), 0) + int(c)

    def add_malformed(self, name: str, reason: int, n: int) -> None:
        """Add ``n`` frames of message ``name`` rejected for ``MALFORMED_REASONS[reason]``."""
        per = self.malformed.setdefault(name, dict.fromkeys(MALFORMED_REASONS, 0))
        per[MALFORMED_REASONS[reason]] += n
        self.malformed_frames += n


_Code = TypeVar("_Code", np.int8, np.int16)


def mark_rejected(
    codes: NDArray[_Code], bad: NDArray[np.bool_], is_error: NDArray[np.bool_]
) -> NDArray[_Code]:
    """``codes`` with the ``bad`` rows malformed and every error frame an error frame (an error
    frame is only ever that), as the receivers rule."""
    kind = codes.dtype.type
    if bad.any():
        codes = np.where(bad, kind(CODE_MALFORMED), codes)
    if is_error.any():
        codes = np.where(is_error, kind(CODE_ERROR_FRAME), codes)
    return codes


def payload_head(data: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """The first 8 payload bytes of every row, contiguous (bytes past a frame's length are 0)."""
    return data if data.shape[1] == WORD_BYTES else np.ascontiguousarray(data[:, :WORD_BYTES])


# --- the decoder ---------------------------------------------------------------------------------


def _layouts(proto: Protocol) -> tuple[MessageLayout, ...]:
    """Every message of the protocol's configured nodes, with the protocol's own signal layouts."""
    out: list[MessageLayout] = []
    code = _FIRST_MESSAGE_CODE
    for kind in MessageKind:
        nodes = (SYNC_NODE,) if kind == MessageKind.SYNC else proto.node_ids
        for node in nodes:
            m = proto.message_layout(kind, node)
            out.append(MessageLayout(m.name, m.frame_id, m.dlc, m.signals, kind=kind, node=node, code=code))
            code += 1
    if code > np.iinfo(np.int8).max:
        raise LogError(f"too many configured drives ({len(proto.node_ids)}) for the decoder's row codes")
    return tuple(out)


class FrameDecoder(TypingProtocol):
    """What cycle reconstruction and analysis need of a decoder: :class:`VectorDecoder` (native)
    or :class:`dad_hil.logs.cia402.Cia402Decoder` (a CiA 402 recording)."""

    @property
    def proto(self) -> Any:
        """``node_ids``, ``load_position_bits``, ``motor_position_bits``, ``dbc_path``, ``current_lsb_a``."""
        ...

    @property
    def stats(self) -> DecodeStats:
        """Frame counts of everything decoded so far."""
        ...

    @property
    def by_name(self) -> Mapping[str, MessageLayout]:
        """Every message by name (its frame id and length for the report)."""
        ...

    def layout(self, kind: MessageKind, node: int = SYNC_NODE) -> MessageLayout:
        """The layout of ``kind`` for drive ``node``."""
        ...

    def decode(self, chunk: FrameChunk, *, count: bool = True) -> DecodedChunk:
        """One chunk's frames as cycle messages."""
        ...

    def flush(self) -> DecodedChunk | None:
        """What is still held back at the end of the log (None: nothing)."""
        ...


class VectorDecoder:
    """Decodes whole chunks of frames with numpy, per arbitration id, from the protocol's DBC."""

    def __init__(self, proto: Protocol) -> None:
        self.proto = proto
        self.layouts: tuple[MessageLayout, ...] = _layouts(proto)
        self.by_name: dict[str, MessageLayout] = {m.name: m for m in self.layouts}
        self.by_code: dict[int, MessageLayout] = {m.code: m for m in self.layouts}
        self.n_codes = _FIRST_MESSAGE_CODE + len(self.layouts)
        self._code_names = [*RESERVED_CODE_NAMES, *(m.name for m in self.layouts)]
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
        if count and bad.any():
            self.stats.count_malformed(codes, reasons, chunk.length, self._code_names)
        codes = mark_rejected(codes, bad, chunk.is_error)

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
                    self.stats.add_malformed(m.name, _R_VALUE, int(np.count_nonzero(~ok)))
                rows = rows[ok]
                raw = {k: v[ok] for k, v in raw.items()}
            if len(rows):
                messages[m.name] = DecodedMessage(m, rows, chunk.timestamp[rows], raw)
        if value_bad:
            codes[np.concatenate(value_bad)] = CODE_MALFORMED
        if count:
            self.stats.count(chunk, codes, self._code_names)
        return DecodedChunk(codes, chunk.timestamp, messages)

    def flush(self) -> DecodedChunk | None:
        """Nothing is held back between chunks: None."""
        return None

    @staticmethod
    def _words(data: NDArray[np.uint8]) -> NDArray[np.uint64]:
        """The first 8 payload bytes of every row as one little-endian uint64 (bytes past length are 0)."""
        head = payload_head(data)
        return head.view("<u8").reshape(len(head))


def decode_signals(decoder: VectorDecoder, chunks: Iterable[FrameChunk]) -> dict[str, dict[str, Any]]:
    """Every valid frame of every message, as named physical signal arrays per message name.

    Convenience for small logs and tests (it concatenates everything in memory).
    """
    parts: dict[str, list[dict[str, NDArray[np.float64]]]] = {}
    for chunk in chunks:
        for name, dm in decoder.decode(chunk).messages.items():
            parts.setdefault(name, []).append(dm.named_signals())
    return {name: {key: np.concatenate([p[key] for p in ps]) for key in ps[0]} for name, ps in parts.items()}
