"""The frame container every log reader fills: `FrameChunk`, the chunk in progress, `LogFormatError`, `Damage`.

A reader of any format (:mod:`dad_hil.logs.candump`, :mod:`dad_hil.logs.blf`, :mod:`dad_hil.logs.text`,
python-can's readers through :mod:`dad_hil.logs.frames`) writes its frames row by row into a
`ChunkArrays` -- preallocated parallel numpy arrays -- and turns each full one into an immutable
`FrameChunk`. The jitted parsers take the arrays as **one** argument, `ChunkRows` (a named tuple,
which numba passes whole), and write each frame through two inlined kernels, `store_frame` and
`store_payload`, so the row layout is defined once for every format.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple, cast

import can
import numpy as np
from numpy.typing import NDArray

from dad_hil.errors import LogError
from dad_hil.jit import njit

__all__ = [
    "DEFAULT_CHUNK_FRAMES",
    "MAX_MESSAGE_CHARS",
    "MAX_TIMESTAMP_S",
    "ChannelValue",
    "ChunkArrays",
    "ChunkRows",
    "Damage",
    "FrameChunk",
    "LogFormatError",
    "PositionUnit",
    "frames_from_messages",
    "quote",
    "shorten",
]

#: What a channel code stands for: exactly the value python-can puts in `can.Message.channel`.
ChannelValue = int | str | None
PositionUnit = Literal["line", "byte", "frame"]

DEFAULT_CHUNK_FRAMES = 1_000_000

# Rows of the (7, n) bool block the parsers fill; FrameChunk exposes each row as its own array.
# `store_frame` takes the seven flags as one bit mask with these bit numbers.
EXT, REMOTE, ERROR, FD, RX, BRS, ESI = range(7)

# Parser status codes every kernel returns; each format adds its own from 3 up.
NEED_MORE = 0  # consumed every complete unit in the buffer; give more bytes (or this was EOF)
FULL = 1  # the chunk is full
WIDE_FULL = 2  # the side table of >8-byte payloads is full; grow it and call again

# Slots of ChunkRows.fill
FILLED, WIDE_FILLED = range(2)


class LogFormatError(LogError):
    """A log file is truncated or corrupt.

    Attributes:
        path: the file.
        position: where the damage is: a 1-based line number for ``.log`` (``unit == "line"``); a byte
            offset into the file for BLF (``unit == "byte"``: the offset of the top-level object, e.g. the
            log container, in which the damage was found, or of the header); for the python-can
            fallback formats the number of frames read before python-can failed (``unit == "frame"``),
            because python-can's readers do not expose a position.
        unit: ``"line"``, ``"byte"`` or ``"frame"`` — what `position` counts.
        message: one line saying what is wrong.

    Raised by `iter_chunks` only after every complete frame before the damage has been yielded.
    """

    def __init__(self, path: str | os.PathLike[str], position: int, message: str, unit: PositionUnit) -> None:
        self.path = os.fspath(path)
        self.position = int(position)
        self.unit: PositionUnit = unit
        # One line of readable length, whatever python-can said: its messages quote the whole
        # offending token or line (400 kB for a line of NULs).
        self.message = shorten(" ".join(str(message).split()), MAX_MESSAGE_CHARS)
        super().__init__(f"{self.path}: {unit} {self.position}: {self.message}")

    def __reduce__(self) -> tuple[Any, ...]:
        # Exceptions with a custom __init__ need this to survive pickling (multiprocessing workers).
        return (type(self), (self.path, self.position, self.message, self.unit))


MAX_TIMESTAMP_S = 1e11
"""A frame stamped at or beyond this many seconds (the year 5138 as Unix time), or not a finite
number at all, is damage: loggers write Unix time (~1.8e9 s) or the time since they started."""

MAX_MESSAGE_CHARS = 200
"""The longest message a `LogFormatError` carries; quoted file content is cut to fit."""


def shorten(text: str, width: int) -> str:
    """``text`` cut to at most ``width`` characters, with an ellipsis where it was cut."""
    return text if len(text) <= width else text[: width - 1] + "…"


def quote(content: str | bytes, width: int = 60) -> str:
    """File content quoted for a message: its ``repr`` (so control bytes show as escapes), cut to
    ``width`` characters (a line of NULs is four characters a byte in its repr)."""
    text = content.decode("ascii", "replace") if isinstance(content, bytes) else content
    shown = repr(text.strip())
    return shown if len(shown) <= width else shown[: width - 2] + "…" + shown[-1]


class Damage:
    """What a tolerant read skipped: every damaged line or object, counted, the first few kept.

    A reader given ``damage=None`` is strict: it raises the first `LogFormatError`, after every
    frame before it was yielded. Given a `Damage`, it records the error here and reads on where
    the format lets it find the next good unit (the next line of a text log, the next object of a
    BLF); where it cannot (python-can's own readers, a file cut short) the error is recorded and
    the read ends. Either way nothing before the damage is lost.
    """

    KEEP = 10
    """How many errors are kept verbatim (all are counted)."""

    def __init__(self) -> None:
        self.count = 0
        self.first: list[LogFormatError] = []
        self.ended_early = False
        """Whether a damage ended the read (the rest of the file was not read)."""

    def add(self, error: LogFormatError, *, ends_read: bool = False) -> None:
        """Record one damaged unit; ``ends_read`` when nothing after it could be read."""
        self.count += 1
        if len(self.first) < self.KEEP:
            self.first.append(error)
        self.ended_early = self.ended_early or ends_read

    def __bool__(self) -> bool:
        return self.count > 0

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary: the count, whether the read ended early, the first errors."""
        return {
            "damaged_units": self.count,
            "read_ended_early": self.ended_early,
            "first": [str(e) for e in self.first],
        }


@dataclass(frozen=True, eq=False)
class FrameChunk:
    """A batch of CAN frames as parallel numpy arrays of equal length ``n`` (one row per frame).

    The fields mirror `can.Message` so that row ``i`` carries what python-can's reader yields:

    * ``timestamp`` float64 — seconds, bit-identical to python-can's: ``.log`` timestamps whose digits
      form an integer below 2**53 (candump's microseconds) are converted exactly as float() does, others
      by float() itself; BLF timestamps follow python-can's arithmetic.
    * ``arbitration_id`` uint32 — the 11/29-bit identifier (0 for candump error frames, as python-can).
    * ``is_extended``, ``is_remote``, ``is_error``, ``is_fd``, ``is_rx``, ``bitrate_switch``,
      ``error_state_indicator`` — bool, python-can's flags of the same meaning.
    * ``channel`` int16 — a *code*: ``channels[code]`` is python-can's ``Message.channel`` (a str such
      as ``"vcan0"``, an int such as BLF's 0-based channel, or None for candump error frames). Codes are
      small dense integers (fast to group by), given in order of first appearance, and stable over all
      chunks of one `iter_chunks` call: a later chunk's ``channels`` only extends an earlier one's.
    * ``dlc`` uint8 — python-can's ``Message.dlc``: the data length in bytes for data frames (so 12..64
      for CAN FD, not the 4-bit code) and the requested length for remote frames.
    * ``length`` uint8 — the number of valid bytes in the ``data`` row, i.e. ``len(Message.data)``. It
      differs from ``dlc`` for remote frames (no data) and for BLF classic frames with DLC 9..15 (8 bytes).
    * ``data`` uint8, C-contiguous, shape ``(n, 8)`` when every frame of the chunk carries at most 8
      bytes and ``(n, 64)`` otherwise; bytes past ``length`` are zero. Why this FD-aware width: classic
      CAN (our rig) then costs 8 bytes a frame instead of 64 — 8× less memory and bandwidth for the
      decode stage, and ``data.view("<u8")`` gives each classic payload as one 64-bit word — while a
      chunk containing CAN FD frames still holds them whole. Consumers should index ``data[:, k]`` for
      ``k < data.shape[1]`` or pad with `FrameChunk.concat`, never assume one width.
    """

    timestamp: NDArray[np.float64]
    arbitration_id: NDArray[np.uint32]
    is_extended: NDArray[np.bool_]
    is_remote: NDArray[np.bool_]
    is_error: NDArray[np.bool_]
    is_fd: NDArray[np.bool_]
    is_rx: NDArray[np.bool_]
    bitrate_switch: NDArray[np.bool_]
    error_state_indicator: NDArray[np.bool_]
    channel: NDArray[np.int16]
    dlc: NDArray[np.uint8]
    length: NDArray[np.uint8]
    data: NDArray[np.uint8]
    channels: tuple[ChannelValue, ...] = ()

    def __post_init__(self) -> None:
        n = len(self.timestamp)
        for name in _ARRAY_FIELDS:
            if len(getattr(self, name)) != n:
                raise ValueError(f"FrameChunk.{name} has {len(getattr(self, name))} rows, expected {n}")
        if self.data.ndim != 2 or self.data.shape[1] not in (8, 64):
            raise ValueError(f"FrameChunk.data must have shape (n, 8) or (n, 64), not {self.data.shape}")

    def __len__(self) -> int:
        return len(self.timestamp)

    @classmethod
    def empty(cls, width: int = 8) -> FrameChunk:
        """A chunk with no frames (``data`` of shape ``(0, width)``)."""
        return assemble(ChunkArrays(0, 0), 0, (), width=width)

    def channel_values(self) -> NDArray[np.object_]:
        """python-can's channel value of every row (object array; for display, not for speed)."""
        table = np.empty(len(self.channels), dtype=object)
        table[:] = list(self.channels)
        return table[self.channel] if len(self) else np.empty(0, dtype=object)

    def without(self, rows: Sequence[int]) -> FrameChunk:
        """This chunk without the given rows (a tolerant reader's frames it found damaged late)."""
        if not rows:
            return self
        keep = np.ones(len(self), bool)
        keep[np.asarray(rows, np.int64)] = False
        fields = {name: getattr(self, name)[keep] for name in _ARRAY_FIELDS}
        fields["data"] = np.ascontiguousarray(fields["data"])
        return FrameChunk(**fields, channels=self.channels)

    @staticmethod
    def concat(chunks: Sequence[FrameChunk]) -> FrameChunk:
        """Join chunks into one, padding ``data`` to the widest; channel codes are re-mapped if needed."""
        if not chunks:
            return FrameChunk.empty()
        width = max(c.data.shape[1] for c in chunks)
        longest = max((c.channels for c in chunks), key=len)
        if all(c.channels == longest[: len(c.channels)] for c in chunks):
            table = list(longest)  # chunks of one file: codes already agree
            codes = [c.channel for c in chunks]
        else:
            index: dict[ChannelValue, int] = {}
            table, codes = [], []
            for c in chunks:
                lut = np.array([code_for(index, table, v) for v in c.channels] or [0], dtype=np.int16)
                codes.append(lut[c.channel])
        data = [c.data if c.data.shape[1] == width else _widen(c.data, width) for c in chunks]
        fields = {
            name: np.concatenate([getattr(c, name) for c in chunks])
            for name in _ARRAY_FIELDS
            if name not in ("channel", "data")
        }
        fields["channel"] = np.concatenate(codes).astype(np.int16, copy=False)
        fields["data"] = np.ascontiguousarray(np.concatenate(data))
        return FrameChunk(**fields, channels=tuple(table))

    def to_messages(self) -> Iterator[can.Message]:
        """The rows as `can.Message` objects (slow: for interoperability and tests, not for analysis)."""
        for i in range(len(self)):
            yield can.Message(
                timestamp=float(self.timestamp[i]),
                arbitration_id=int(self.arbitration_id[i]),
                is_extended_id=bool(self.is_extended[i]),
                is_remote_frame=bool(self.is_remote[i]),
                is_error_frame=bool(self.is_error[i]),
                channel=self.channels[self.channel[i]],
                dlc=int(self.dlc[i]),
                data=bytes(self.data[i, : self.length[i]]),
                is_fd=bool(self.is_fd[i]),
                is_rx=bool(self.is_rx[i]),
                bitrate_switch=bool(self.bitrate_switch[i]),
                error_state_indicator=bool(self.error_state_indicator[i]),
            )


_ARRAY_FIELDS = (
    "timestamp",
    "arbitration_id",
    "is_extended",
    "is_remote",
    "is_error",
    "is_fd",
    "is_rx",
    "bitrate_switch",
    "error_state_indicator",
    "channel",
    "dlc",
    "length",
    "data",
)


def _widen(data: NDArray[np.uint8], width: int) -> NDArray[np.uint8]:
    out = np.zeros((len(data), width), dtype=np.uint8)
    out[:, : data.shape[1]] = data
    return out


def channel_of(msg: can.Message) -> ChannelValue:
    """A message's channel as a hashable table value (python-can allows sequences; keep them as tuples)."""
    ch = msg.channel
    if ch is None or isinstance(ch, int | str):
        return ch
    return cast(ChannelValue, tuple(ch))


def code_for(index: dict[ChannelValue, int], table: list[ChannelValue], value: ChannelValue) -> int:
    """The code of a channel value, appending it to the table the first time it is seen."""
    code = index.get(value)
    if code is None:
        code = len(table)
        if code > np.iinfo(np.int16).max:
            raise ValueError("more than 32767 distinct channels")
        index[value] = code
        table.append(value)
    return code


# ----------------------------------------------------------------------------------------------------------
# The chunk in progress, shared by all readers


class ChunkRows(NamedTuple):
    """The output arrays of one chunk in progress: the one argument through which the kernels write rows.

    A named tuple because numba takes it as one value (and a plain-Python run, ``DAD_HIL_NO_JIT``, the
    same way); a kernel unpacks it once on entry (see `store_frame` for why).
    ``fill`` holds the counters the kernels advance: ``fill[FILLED]`` rows written, ``fill[WIDE_FILLED]``
    rows of ``wide`` used.
    """

    ts: NDArray[np.float64]
    aid: NDArray[np.uint32]
    bools: NDArray[np.bool_]  # (7, cap): rows EXT .. ESI
    dlc: NDArray[np.uint8]
    length: NDArray[np.uint8]
    chan: NDArray[np.int16]
    data8: NDArray[np.uint8]  # (cap, 8): first 8 bytes of every row, zero padded
    # Whole payloads of the rows with more than 8 bytes (CAN FD), in row order, with their row
    # numbers. Kept aside so that classic-only chunks never pay for 64 bytes a frame.
    wide: NDArray[np.uint8]  # (wide_cap, 64)
    wide_rows: NDArray[np.int64]
    fill: NDArray[np.int64]  # (2,): FILLED, WIDE_FILLED


class ChunkArrays:
    """Preallocated output arrays of one chunk in progress, filled in place by the kernels (`rows`)."""

    def __init__(self, cap: int, wide_cap: int) -> None:
        self.cap = cap
        self.rows = ChunkRows(
            ts=np.empty(cap, np.float64),
            aid=np.empty(cap, np.uint32),
            bools=np.empty((7, cap), np.bool_),
            dlc=np.empty(cap, np.uint8),
            length=np.empty(cap, np.uint8),
            chan=np.empty(cap, np.int16),
            data8=np.empty((cap, 8), np.uint8),
            wide=np.empty((wide_cap, 64), np.uint8),
            wide_rows=np.empty(wide_cap, np.int64),
            fill=np.zeros(2, np.int64),
        )

    @classmethod
    def for_chunk(cls, chunk_frames: int) -> ChunkArrays:
        """Arrays for a chunk of ``chunk_frames`` rows (the wide side table starts small and grows)."""
        return cls(chunk_frames, min(chunk_frames, 4096))

    @property
    def out(self) -> int:
        """Rows filled so far."""
        return int(self.rows.fill[FILLED])

    @property
    def full(self) -> bool:
        """Whether every row is filled."""
        return self.out >= self.cap

    def grow_wide(self) -> None:
        """Double the side table of >8-byte payloads (keeping what it holds)."""
        r = self.rows
        nwide = int(r.fill[WIDE_FILLED])
        cap = max(16, min(self.cap, 2 * len(r.wide)))
        wide, rows = np.empty((cap, 64), np.uint8), np.empty(cap, np.int64)
        wide[:nwide] = r.wide[:nwide]
        rows[:nwide] = r.wide_rows[:nwide]
        self.rows = r._replace(wide=wide, wide_rows=rows)

    def put_message(self, msg: can.Message, code: int) -> None:
        """Write one python-can message into the next row (the slow paths).

        Raises:
            ValueError: more than 64 data bytes, or a DLC outside 0..255.
        """
        payload = bytes(msg.data)
        if len(payload) > 64:
            raise ValueError(f"{len(payload)} data bytes (at most 64 are supported)")
        if not 0 <= msg.dlc <= 255:
            raise ValueError(f"DLC {msg.dlc} out of range 0..255")
        if len(payload) > 8 and self.rows.fill[WIDE_FILLED] >= len(self.rows.wide):
            self.grow_wide()
        r = self.rows
        row = int(r.fill[FILLED])
        r.ts[row] = msg.timestamp
        r.aid[row] = msg.arbitration_id & 0xFFFFFFFF
        b = r.bools[:, row]
        b[EXT], b[REMOTE], b[ERROR] = msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame
        b[FD], b[RX], b[BRS], b[ESI] = msg.is_fd, msg.is_rx, msg.bitrate_switch, msg.error_state_indicator
        r.dlc[row] = msg.dlc
        r.length[row] = len(payload)
        r.chan[row] = code
        # numpy slices, not `store_frame`: from Python a kernel call per message costs more than this
        padded = np.frombuffer(payload.ljust(64, b"\0"), np.uint8)
        r.data8[row] = padded[:8]
        if len(payload) > 8:
            nwide = int(r.fill[WIDE_FILLED])
            r.wide[nwide] = padded
            r.wide_rows[nwide] = row
            r.fill[WIDE_FILLED] = nwide + 1
        r.fill[FILLED] = row + 1


# The row writers take the arrays of `ChunkRows` one by one, not the tuple: a kernel unpacks its
# ChunkRows once, on entry. Reading a field of a tuple inside the per-frame loop costs numba a
# reference count increment and decrement each time (measured: 30x slower on a store loop).


@njit(cache=True, inline=True)
def store_frame(ts, aid, bools, dlc, length, chan, out, t, can_id, flags, frame_dlc, nbytes, code):
    """Write the fields of one frame into row ``out``; ``flags`` has bit EXT .. ESI set for each true flag."""
    ts[out] = t
    aid[out] = can_id
    bools[EXT, out] = (flags & (1 << EXT)) != 0
    bools[REMOTE, out] = (flags & (1 << REMOTE)) != 0
    bools[ERROR, out] = (flags & (1 << ERROR)) != 0
    bools[FD, out] = (flags & (1 << FD)) != 0
    bools[RX, out] = (flags & (1 << RX)) != 0
    bools[BRS, out] = (flags & (1 << BRS)) != 0
    bools[ESI, out] = (flags & (1 << ESI)) != 0
    dlc[out] = frame_dlc
    length[out] = nbytes
    chan[out] = code


@njit(cache=True, inline=True)
def store_payload(data8, wide, wide_rows, out, nwide, nbytes, src, start, avail):
    """Write the payload of row ``out``: ``src[start:start+avail]`` zero padded; returns the wide rows used.

    A payload of more than ``nbytes`` > 8 bytes also goes whole into the next row of ``wide`` (the
    caller makes room). ``avail`` may be below ``nbytes``: a BLF object may claim more than it stores.
    """
    for j in range(8):
        data8[out, j] = src[start + j] if j < avail else 0
    if nbytes > 8:
        for j in range(64):
            wide[nwide, j] = src[start + j] if j < avail else 0
        wide_rows[nwide] = out
        nwide += 1
    return nwide


def assemble(
    a: ChunkArrays, n: int, channels: tuple[ChannelValue, ...], width: int | None = None
) -> FrameChunk:
    """Turn the first ``n`` rows of a chunk in progress into a FrameChunk (views of its arrays)."""
    r = a.rows
    nwide = int(r.fill[WIDE_FILLED])
    rows = r.wide_rows[:nwide]
    keep = rows < n  # rows past n exist only when an error cut the chunk short
    if width is None:
        width = 64 if keep.any() else 8
    if width == 8:
        data = r.data8[:n]
    else:
        data = np.zeros((n, 64), np.uint8)
        data[:, :8] = r.data8[:n]
        data[rows[keep]] = r.wide[:nwide][keep]
    b = r.bools
    return FrameChunk(
        timestamp=r.ts[:n],
        arbitration_id=r.aid[:n],
        is_extended=b[EXT, :n],
        is_remote=b[REMOTE, :n],
        is_error=b[ERROR, :n],
        is_fd=b[FD, :n],
        is_rx=b[RX, :n],
        bitrate_switch=b[BRS, :n],
        error_state_indicator=b[ESI, :n],
        channel=r.chan[:n],
        dlc=r.dlc[:n],
        length=r.length[:n],
        data=data,
        channels=channels,
    )


def flush(
    arrays: ChunkArrays, table: Sequence[ChannelValue], upto: int | None = None
) -> Iterator[FrameChunk]:
    """Yield the rows of a chunk in progress (the first ``upto``), if there are any."""
    n = arrays.out if upto is None else upto
    if n:
        yield assemble(arrays, n, tuple(table))


def messages_until_failure(reader: Iterable[can.Message], failed: list[Exception]) -> Iterator[can.Message]:
    """A python-can reader's messages, ending at the first exception it raises (appended to ``failed``).

    python-can's readers raise many types on a damaged file (ValueError, IndexError, struct.error,
    ...); the caller turns the one kept into a `LogFormatError` with its own position.
    """
    it = iter(reader)
    while True:
        try:
            msg = next(it)
        except StopIteration:
            return
        except Exception as exc:
            failed.append(exc)
            return
        yield msg


def frames_from_messages(messages: Iterable[can.Message]) -> FrameChunk:
    """Pack python-can messages into one FrameChunk (channel codes in order of first appearance).

    Raises:
        ValueError: a message has more than 64 data bytes or a DLC outside 0..255.
    """
    msgs = list(messages)
    arrays = ChunkArrays(len(msgs), min(max(1, len(msgs)), 4096))
    index: dict[ChannelValue, int] = {}
    table: list[ChannelValue] = []
    for msg in msgs:
        arrays.put_message(msg, code_for(index, table, channel_of(msg)))
    return assemble(arrays, arrays.out, tuple(table))
