"""Chunked, vectorized reading of recorded CAN logs into numpy arrays (the input of bulk log analysis).

`iter_chunks(path)` streams a log as a sequence of `FrameChunk` objects, each holding at most
``chunk_frames`` frames as parallel numpy arrays, so that the analysis can decode signals per
arbitration id with numpy instead of one python-can `Message` at a time (DESIGN.md §8).

Which reader is used depends on the file suffix (case-insensitive):

* ``.log`` (candump ``-L`` as python-can's `CanutilsLogWriter` writes it): our own reader, a numba
  line parser over large byte blocks.
* ``.blf`` (Vector BLF as python-can's `BLFWriter` writes it): our own reader, streaming container by
  container through `zlib.decompressobj` with a numba object parser over the decompressed bytes.
* anything else ``can.LogReader`` supports (``.asc .csv .trc .mf4 .db``, ``*.gz`` ...): python-can's
  own reader, whose messages are batched into chunks. python-can stays the reference for all formats.

The two fast readers are meant to agree frame for frame with ``can.LogReader`` on every file
python-can reads (tests/test_log_frames.py checks this on files written by python-can's writers).
Lines of a ``.log`` that the fast parser does not recognise are handed to python-can's own
`CanutilsLogReader`, one line at a time, so unusual spellings are read exactly as python-can reads
them. Deliberate differences, all on damaged files: a ``.log`` whose last line has no line end is
reported as truncated (python-can would decode the cut line, e.g. ``123#DEAD`` from ``123#DEADBEEF``),
a BLF cut inside a container or an object is reported as truncated (python-can stops silently), and
frames python-can could only represent with more than 64 data bytes or a DLC above 255 are errors.

Errors: a truncated or corrupt file raises `LogFormatError` **after** every complete frame before the
damage has been yielded, so a caller iterating ``for chunk in iter_chunks(path)`` keeps everything
decoded up to the damage (the chunk in progress is yielded short, then the error is raised). Memory is
bounded by the chunk size plus a few MiB of read buffers, whatever the file size.
"""

from __future__ import annotations

import bisect
import io
import logging
import os
import zlib
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Literal, cast

import can
import numpy as np
from can.io import blf as _blf
from can.io.blf import systemtime_to_timestamp
from can.io.canutils import CanutilsLogReader
from numpy.typing import NDArray

from dad_hil.errors import LogError
from dad_hil.jit import njit

__all__ = [
    "FrameChunk",
    "LogFormatError",
    "frames_from_messages",
    "iter_chunks",
]

LOG = logging.getLogger(__name__)

#: What a channel code stands for: exactly the value python-can puts in `can.Message.channel`.
ChannelValue = int | str | None
PositionUnit = Literal["line", "byte", "frame"]

DEFAULT_CHUNK_FRAMES = 1_000_000

# Rows of the (7, n) bool block the parsers fill; FrameChunk exposes each row as its own array.
_EXT, _REMOTE, _ERROR, _FD, _RX, _BRS, _ESI = range(7)

# Parser status codes shared by both numba kernels.
_NEED_MORE = 0  # consumed every complete unit in the buffer; give more bytes (or this was EOF)
_FULL = 1  # the chunk is full
_WIDE_FULL = 2  # the side table of >8-byte payloads is full; grow it and call again
_FIX_FULL = 3  # (.log) the table of timestamps left to python is full; resolve and call again
_SLOW_LINE = 4  # (.log) a line the fast path does not handle; python-can parses it
_TRUNCATED = 5  # (.log) the file ends inside a line
_ERR_NO_OBJECT = 6  # (BLF) no "LOBJ" where the next object should start
_ERR_OBJ_SIZE = 7  # (BLF) object size smaller than its header/fields
_ERR_TOO_LONG = 8  # (BLF) more than 64 valid data bytes

_BLF_ERRORS = {
    _ERR_NO_OBJECT: "no BLF object signature 'LOBJ' where the next object should start",
    _ERR_OBJ_SIZE: "BLF object size is smaller than its header and fields",
    _ERR_TOO_LONG: "CAN FD object claims more than 64 data bytes",
}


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
        self.message = " ".join(str(message).split())  # keep it one line, whatever python-can said
        super().__init__(f"{self.path}: {unit} {self.position}: {self.message}")

    def __reduce__(self) -> tuple[Any, ...]:
        # Exceptions with a custom __init__ need this to survive pickling (multiprocessing workers).
        return (type(self), (self.path, self.position, self.message, self.unit))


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
        return _assemble(_Arrays(0, 0), 0, (), width=width)

    def channel_values(self) -> NDArray[np.object_]:
        """python-can's channel value of every row (object array; for display, not for speed)."""
        table = np.empty(len(self.channels), dtype=object)
        table[:] = list(self.channels)
        return table[self.channel] if len(self) else np.empty(0, dtype=object)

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
                lut = np.array([_code_for(index, table, v) for v in c.channels] or [0], dtype=np.int16)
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


def _channel_of(msg: can.Message) -> ChannelValue:
    """A message's channel as a hashable table value (python-can allows sequences; keep them as tuples)."""
    ch = msg.channel
    if ch is None or isinstance(ch, int | str):
        return ch
    return cast(ChannelValue, tuple(ch))


def _code_for(index: dict[ChannelValue, int], table: list[ChannelValue], value: ChannelValue) -> int:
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
# Chunk assembly shared by all readers


class _Arrays:
    """Preallocated output arrays of one chunk in progress, filled in place by the numba kernels."""

    def __init__(self, cap: int, wide_cap: int) -> None:
        self.cap = cap
        self.out = 0  # rows filled
        self.ts = np.empty(cap, np.float64)
        self.aid = np.empty(cap, np.uint32)
        self.bools = np.empty((7, cap), np.bool_)
        self.dlc = np.empty(cap, np.uint8)
        self.length = np.empty(cap, np.uint8)
        self.chan = np.empty(cap, np.int16)
        self.data8 = np.empty((cap, 8), np.uint8)  # first 8 bytes of every row, zero padded
        # Whole payloads of the rows with more than 8 bytes (CAN FD), in row order, with their row
        # numbers. Kept aside so that classic-only chunks never pay for 64 bytes a frame.
        self.wide = np.empty((wide_cap, 64), np.uint8)
        self.wide_rows = np.empty(wide_cap, np.int64)
        self.nwide = 0

    def grow_wide(self) -> None:
        cap = max(16, min(self.cap, 2 * len(self.wide)))
        wide, rows = np.empty((cap, 64), np.uint8), np.empty(cap, np.int64)
        wide[: self.nwide] = self.wide[: self.nwide]
        rows[: self.nwide] = self.wide_rows[: self.nwide]
        self.wide, self.wide_rows = wide, rows

    def put_message(self, msg: can.Message, code: int) -> None:
        """Write one python-can message into the next row (the slow paths)."""
        row = self.out
        payload = bytes(msg.data)
        if len(payload) > 64:
            raise ValueError(f"{len(payload)} data bytes (at most 64 are supported)")
        if not 0 <= msg.dlc <= 255:
            raise ValueError(f"DLC {msg.dlc} out of range 0..255")
        if len(payload) > 8 and self.nwide >= len(self.wide):
            self.grow_wide()
        self.ts[row] = msg.timestamp
        self.aid[row] = msg.arbitration_id & 0xFFFFFFFF
        b = self.bools[:, row]
        b[_EXT], b[_REMOTE], b[_ERROR] = msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame
        b[_FD], b[_RX], b[_BRS], b[_ESI] = msg.is_fd, msg.is_rx, msg.bitrate_switch, msg.error_state_indicator
        self.dlc[row] = msg.dlc
        self.length[row] = len(payload)
        self.chan[row] = code
        padded = np.frombuffer(payload.ljust(64, b"\0"), np.uint8)
        self.data8[row] = padded[:8]
        if len(payload) > 8:
            self.wide[self.nwide] = padded
            self.wide_rows[self.nwide] = row
            self.nwide += 1
        self.out += 1


def _assemble(a: _Arrays, n: int, channels: tuple[ChannelValue, ...], width: int | None = None) -> FrameChunk:
    """Turn the first ``n`` rows of a chunk in progress into a FrameChunk."""
    rows = a.wide_rows[: a.nwide]
    keep = rows < n  # rows past n exist only when an error cut the chunk short
    if width is None:
        width = 64 if keep.any() else 8
    if width == 8:
        data = a.data8[:n]
    else:
        data = np.zeros((n, 64), np.uint8)
        data[:, :8] = a.data8[:n]
        data[rows[keep]] = a.wide[: a.nwide][keep]
    b = a.bools
    return FrameChunk(
        timestamp=a.ts[:n],
        arbitration_id=a.aid[:n],
        is_extended=b[_EXT, :n],
        is_remote=b[_REMOTE, :n],
        is_error=b[_ERROR, :n],
        is_fd=b[_FD, :n],
        is_rx=b[_RX, :n],
        bitrate_switch=b[_BRS, :n],
        error_state_indicator=b[_ESI, :n],
        channel=a.chan[:n],
        dlc=a.dlc[:n],
        length=a.length[:n],
        data=data,
        channels=channels,
    )


def _first_wide_cap(chunk_frames: int) -> int:
    return min(chunk_frames, 4096)


# ----------------------------------------------------------------------------------------------------------
# Public entry points


def iter_chunks(
    path: str | os.PathLike[str], chunk_frames: int = DEFAULT_CHUNK_FRAMES, *, fast: bool = True
) -> Iterator[FrameChunk]:
    """Stream the frames of a CAN log as `FrameChunk` objects of at most ``chunk_frames`` frames each.

    Args:
        path: the log; its suffix selects the reader (``.log`` and ``.blf``: our fast readers; any other
            suffix ``can.LogReader`` knows: python-can's reader, batched).
        chunk_frames: frames per chunk (the last chunk, and a chunk cut short by damage, have fewer).
            Memory is proportional to it: a chunk takes about 32 bytes a frame (about 100 if it holds
            CAN FD frames of more than 8 bytes), plus ~6 MiB of read buffers, whatever the file size.
        fast: False forces python-can's reader for every suffix (for comparison, or as an escape hatch).

    Yields:
        Chunks in file order; no chunk is empty; an empty file yields nothing.

    Raises:
        LogFormatError: the file is truncated or corrupt — raised only after every complete frame before
            the damage has been yielded. Reading stops at the first damage.
        ValueError: the suffix is not a format python-can can read (raised by ``can.LogReader``).
        OSError: the file cannot be opened or read.
    """
    if chunk_frames < 1:
        raise ValueError(f"chunk_frames must be >= 1, not {chunk_frames}")
    suffix = os.path.splitext(os.fspath(path))[1].lower()
    if fast and suffix == ".log":
        return _iter_candump(path, chunk_frames)
    if fast and suffix == ".blf":
        return _iter_blf(path, chunk_frames)
    return _iter_python_can(path, chunk_frames)


def frames_from_messages(messages: Iterable[can.Message]) -> FrameChunk:
    """Pack python-can messages into one FrameChunk (channel codes in order of first appearance).

    Raises:
        ValueError: a message has more than 64 data bytes or a DLC outside 0..255.
    """
    msgs = list(messages)
    arrays = _Arrays(len(msgs), _first_wide_cap(max(1, len(msgs))))
    index: dict[ChannelValue, int] = {}
    table: list[ChannelValue] = []
    for msg in msgs:
        arrays.put_message(msg, _code_for(index, table, _channel_of(msg)))
    return _assemble(arrays, arrays.out, tuple(table))


# ----------------------------------------------------------------------------------------------------------
# python-can fallback: every format except .log and .blf


def _iter_python_can(path: str | os.PathLike[str], chunk_frames: int) -> Iterator[FrameChunk]:
    if os.path.getsize(path) == 0:
        return  # python-can's readers disagree on empty files (some raise); an empty log has no frames
    try:
        reader = can.LogReader(path)
    except ValueError as exc:
        if "unknown log format" in str(exc):
            raise  # an unsupported suffix, reported as such by the caller
        raise LogFormatError(path, 0, f"python-can cannot open it: {exc}", unit="frame") from exc
    except Exception as exc:  # some readers (MF4 via asammdf) parse the whole header on open
        raise LogFormatError(
            path, 0, f"python-can cannot open it: {type(exc).__name__}: {exc}", unit="frame"
        ) from exc
    index: dict[ChannelValue, int] = {}
    table: list[ChannelValue] = []
    arrays = _Arrays(chunk_frames, _first_wide_cap(chunk_frames))
    total = 0
    failure: LogFormatError | None = None
    try:
        it = iter(reader)
        while True:
            try:
                msg = next(it)
            except StopIteration:
                break
            except Exception as exc:  # python-can raises many types (ValueError, struct.error, ...)
                failure = LogFormatError(
                    path,
                    total,
                    f"python-can's {type(reader).__name__} failed after {total} frames: "
                    f"{type(exc).__name__}: {exc}",
                    unit="frame",
                )
                failure.__cause__ = exc
                break
            try:
                arrays.put_message(msg, _code_for(index, table, _channel_of(msg)))
            except ValueError as exc:
                failure = LogFormatError(path, total, f"frame {total}: {exc}", unit="frame")
                break
            total += 1
            if arrays.out == chunk_frames:
                yield _assemble(arrays, arrays.out, tuple(table))
                arrays = _Arrays(chunk_frames, _first_wide_cap(chunk_frames))
    finally:
        reader.stop()
    if arrays.out:
        yield _assemble(arrays, arrays.out, tuple(table))
    if failure is not None:
        raise failure


# ----------------------------------------------------------------------------------------------------------
# candump -L (.log)

_LOG_BLOCK = 4 << 20  # bytes read at a time; also the longest line accepted
_LOG_MAX_CHANNELS = 255  # distinct channel names the kernel tracks (more go through python-can)
_LOG_CHANNEL_LEN = 32  # longest channel name the kernel tracks (Linux allows 15)
_LOG_FIX_CAP = 65536  # timestamps the kernel leaves to python's float() per call

# int64, not int8: numba widens the digits' arithmetic either way, plain Python (DAD_HIL_NO_JIT)
# computes in the table's type and would overflow int8 in ``can_id * 16 + v`` or ``hi << 4``.
_HEX = np.full(256, -1, np.int64)
for _i, _c in enumerate(b"0123456789abcdef"):
    _HEX[_c] = _i
for _i, _c in enumerate(b"ABCDEF"):
    _HEX[_c] = 10 + _i
del _i, _c
# Exact powers of ten: M / 10**k with integer M < 2**53 and k <= 22 is one correctly rounded IEEE
# division, i.e. exactly what float("<digits>.<digits>") returns (Clinger's fast path).
_POW10 = np.array([float(10**k) for k in range(23)])
_TWO53 = 1 << 53

_CAN_ERR_FLAG = 0x20000000
_CAN_ERR_BUSERROR = 0x00000080


@njit(cache=True)
def _channel_entry(buf, s, cl, ch_bytes, ch_len, n_ch, last_ch):
    """Entry of channel name buf[s:s+cl] in the kernel's table, adding it if new; -1 if it cannot."""
    if cl > ch_bytes.shape[1]:
        return -1, n_ch
    for k in range(n_ch):
        e = last_ch if k == 0 else k  # the previous line's channel first: usually the same
        if e < 1 or (k > 0 and k == last_ch) or ch_len[e] != cl:
            continue
        same = True
        for j in range(cl):
            if ch_bytes[e, j] != buf[s + j]:
                same = False
                break
        if same:
            return e, n_ch
    if n_ch >= ch_bytes.shape[0]:
        return -1, n_ch
    for j in range(cl):
        ch_bytes[n_ch, j] = buf[s + j]
    ch_len[n_ch] = cl
    return n_ch, n_ch + 1


@njit(cache=True)
def _parse_candump(
    buf,
    n,
    pos,
    at_eof,
    line_no,
    cap,
    out,
    ts,
    aid,
    bools,
    dlc,
    length,
    chan,
    data8,
    wide,
    wide_rows,
    nwide,
    ch_bytes,
    ch_len,
    n_ch,
    fix_row,
    fix_start,
    fix_end,
    fix_line,
    tok,
    scratch,
):
    """Parse candump -L lines from buf[pos:n] into the output arrays, starting at row ``out``.

    ``buf[n]`` must be a newline (a sentinel, so that the fast path needs no bounds checks). Each line
    first tries a single-pass parser for the shape python-can and candump write,
    ``(<digits>.<digits>) <channel> <id>#<data>[ R| T]``; any other line goes through a general
    tokenizer that mirrors python-can's CanutilsLogReader, and a line that one does not accept
    either stops the loop with _SLOW_LINE, so python hands it to python-can. Timestamps that are not
    plain decimals with a mantissa below 2**53 are recorded in the fix_* arrays for python's float(). Channel
    names become entries of ch_bytes/ch_len (entry 0 = no channel, for error frames); python maps
    entries to channel codes. Returns (pos, out, nwide, line_no, n_ch, n_fix, status, a, b).
    """
    hexv = _HEX
    pow10 = _POW10
    n_fix = 0
    last_ch = -1
    while True:
        if out >= cap:
            return pos, out, nwide, line_no, n_ch, n_fix, _FULL, 0, 0
        if n_fix >= fix_row.shape[0]:
            return pos, out, nwide, line_no, n_ch, n_fix, _FIX_FULL, 0, 0
        if nwide >= wide.shape[0]:
            return pos, out, nwide, line_no, n_ch, n_fix, _WIDE_FULL, 0, 0
        ls = pos
        t = np.nan
        entry = -1
        can_id = 0
        nid = 0
        is_fd = False
        brs = False
        esi = False
        remote = False
        rx = True
        nbytes = 0
        frame_dlc = 0
        nxt = ls
        fast = False
        # ---- fast path: one pass; every scan stops at the sentinel newline at buf[n] at the latest
        i = ls
        if buf[i] == 40:  # (
            i += 1
            mant = 0
            nd = 0
            while True:
                d = int(buf[i]) - 48
                if d < 0 or d > 9:
                    break
                mant = mant * 10 + d
                nd += 1
                i += 1
            nint = nd
            if buf[i] == 46:  # .
                i += 1
                while True:
                    d = int(buf[i]) - 48
                    if d < 0 or d > 9:
                        break
                    mant = mant * 10 + d
                    nd += 1
                    i += 1
            # an integer mantissa below 2**53 is exact, so one division by 10**k is float()'s result
            if buf[i] == 41 and buf[i + 1] == 32 and 1 <= nd <= 18 and mant < _TWO53:
                t = float(mant) / pow10[nd - nint]
                i += 2
                while buf[i] == 32:
                    i += 1
                s1 = i
                if last_ch > 0:
                    cl = ch_len[last_ch]
                    j = 0
                    while j < cl and ch_bytes[last_ch, j] == buf[s1 + j]:
                        j += 1
                    if j == cl and buf[s1 + cl] == 32:
                        entry = last_ch
                        i = s1 + cl
                if entry < 0:
                    while buf[i] > 32 and buf[i] < 127:
                        i += 1
                    if buf[i] == 32:
                        entry, n_ch = _channel_entry(buf, s1, i - s1, ch_bytes, ch_len, n_ch, last_ch)
                if entry > 0:
                    last_ch = entry
                    while buf[i] == 32:
                        i += 1
                    s2 = i
                    while True:
                        v = hexv[buf[i]]
                        if v < 0:
                            break
                        can_id = can_id * 16 + v
                        i += 1
                    nid = i - s2
                    ok = buf[i] == 35 and 1 <= nid <= 8
                    i += 1
                    if ok and buf[i] == 35:  # ## : CAN FD, then one flags digit
                        fl = int(buf[i + 1]) - 48
                        if fl < 0 or fl > 9:
                            ok = False
                        is_fd = True
                        brs = (fl & 1) != 0
                        esi = (fl & 2) != 0
                        i += 2
                    if ok:
                        if (buf[i] | 0x20) == 114:  # R[<dlc>]: remote frame
                            remote = True
                            i += 1
                            nd = 0
                            while True:
                                d = int(buf[i]) - 48
                                if d < 0 or d > 9:
                                    break
                                frame_dlc = frame_dlc * 10 + d
                                nd += 1
                                i += 1
                            if nd > 3 or frame_dlc > 255:
                                ok = False
                        else:
                            while True:
                                hi = hexv[buf[i]]
                                if hi < 0:
                                    break
                                lo = hexv[buf[i + 1]]
                                if lo < 0 or nbytes >= 64:
                                    ok = False
                                    break
                                scratch[nbytes] = hi * 16 + lo
                                nbytes += 1
                                i += 2
                            frame_dlc = nbytes
                    if ok:
                        if buf[i] == 32:
                            while buf[i] == 32:
                                i += 1
                            c = buf[i] | 0x20
                            if (c == 114 or c == 116) and buf[i + 1] <= 32:  # a lone r/t token
                                rx = c == 114
                                i += 1
                                while buf[i] == 32:
                                    i += 1
                        if buf[i] == 10 and i < n:
                            nxt = i + 1
                            fast = True
                        elif buf[i] == 13 and buf[i + 1] == 10 and i + 1 < n:
                            nxt = i + 2
                            fast = True
        if not fast:
            # ---- general path. Python's text mode ends lines at \n, \r\n and \r.
            t = np.nan
            entry = -1
            can_id = 0
            is_fd = False
            brs = False
            esi = False
            remote = False
            rx = True
            nbytes = 0
            frame_dlc = 0
            le = ls
            while le < n and buf[le] != 10 and buf[le] != 13:
                le += 1
            if le >= n:
                if not at_eof:
                    return pos, out, nwide, line_no, n_ch, n_fix, _NEED_MORE, 0, 0
                nxt = n
            elif buf[le] == 13:
                if le + 1 < n:
                    nxt = le + 2 if buf[le + 1] == 10 else le + 1
                elif at_eof:
                    nxt = le + 1
                else:
                    return pos, out, nwide, line_no, n_ch, n_fix, _NEED_MORE, 0, 0
            else:
                nxt = le + 1
            # whitespace separated tokens (space/tab); other control or non-ASCII bytes are
            # whitespace or text in ways only python-can's str handling gets exactly right
            ntok = 0
            odd = False
            i = ls
            while i < le:
                c = buf[i]
                if c == 32 or c == 9:
                    i += 1
                    continue
                s = i
                while i < le:
                    c = buf[i]
                    if c == 32 or c == 9:
                        break
                    if c < 32 or c >= 127:
                        odd = True
                    i += 1
                if ntok < 5:
                    tok[ntok, 0] = s
                    tok[ntok, 1] = i
                ntok += 1
            if ntok == 0:
                pos = nxt
                if le < n:
                    line_no += 1
                if pos >= n and at_eof:
                    return pos, out, nwide, line_no, n_ch, n_fix, _NEED_MORE, 0, 0
                continue
            if le >= n:
                # content, but the file ended before the line did
                return ls, out, nwide, line_no, n_ch, n_fix, _TRUNCATED, ls, le
            slow = odd or ntok < 3 or ntok > 4
            # rx/tx marker: python-can looks at the last two characters of the stripped line
            if not slow and ntok == 4:
                s3 = tok[3, 0]
                if tok[3, 1] - s3 != 1 or buf[s3 - 1] != 32:
                    slow = True
                else:
                    c = buf[s3] | 0x20
                    if c == 114:  # r
                        rx = True
                    elif c == 116:  # t
                        rx = False
                    else:
                        slow = True
            # frame token: <id>#<data> | <id>#R[<dlc>] | <id>##<flags><data>
            s2 = tok[2, 0]
            e2 = tok[2, 1]
            h = s2
            if not slow:
                while h < e2 and buf[h] != 35:
                    h += 1
                nid = h - s2
                if h >= e2 or nid < 1 or nid > 8:
                    slow = True
            if not slow:
                for j in range(s2, h):
                    v = hexv[buf[j]]
                    if v < 0:
                        slow = True
                        break
                    can_id = can_id * 16 + v
            r = h + 1
            if not slow and r < e2 and buf[r] == 35:
                is_fd = True
                if r + 1 >= e2 or buf[r + 1] < 48 or buf[r + 1] > 57:
                    slow = True
                else:
                    fl = int(buf[r + 1]) - 48
                    brs = (fl & 1) != 0
                    esi = (fl & 2) != 0
                    r += 2
            if not slow:
                if r < e2 and (buf[r] | 0x20) == 114:
                    remote = True
                    if e2 - (r + 1) > 3:
                        slow = True
                    else:
                        for j in range(r + 1, e2):
                            if buf[j] < 48 or buf[j] > 57:
                                slow = True
                                break
                            frame_dlc = frame_dlc * 10 + (int(buf[j]) - 48)
                        if frame_dlc > 255:
                            slow = True
                else:
                    nhex = e2 - r
                    if nhex % 2 != 0 or nhex > 128:
                        slow = True
                    else:
                        nbytes = nhex // 2
                        for j in range(nbytes):
                            hi = hexv[buf[r + 2 * j]]
                            lo = hexv[buf[r + 2 * j + 1]]
                            if hi < 0 or lo < 0:
                                slow = True
                                break
                            scratch[j] = hi * 16 + lo
                        frame_dlc = nbytes
            if not slow:
                entry, n_ch = _channel_entry(
                    buf, tok[1, 0], tok[1, 1] - tok[1, 0], ch_bytes, ch_len, n_ch, last_ch
                )
                if entry < 0:
                    slow = True
                last_ch = entry
            if slow:
                return nxt, out, nwide, line_no + 1, n_ch, n_fix, _SLOW_LINE, ls, le
            # timestamp "(<digits>.<digits>)"; anything else goes to python's float() like python-can
            s0 = tok[0, 0]
            e0 = tok[0, 1]
            fast_ts = e0 - s0 >= 3 and buf[s0] == 40 and buf[e0 - 1] == 41
            if fast_ts:
                j = s0 + 1
                neg = False
                if buf[j] == 45 or buf[j] == 43:
                    neg = buf[j] == 45
                    j += 1
                mant = 0
                nd = 0
                nfrac = 0
                seen_dot = False
                while j < e0 - 1:
                    c = buf[j]
                    if c >= 48 and c <= 57:
                        mant = mant * 10 + (int(c) - 48)
                        nd += 1
                        if seen_dot:
                            nfrac += 1
                        if mant >= _TWO53:
                            fast_ts = False
                            break
                    elif c == 46 and not seen_dot:
                        seen_dot = True
                    else:
                        fast_ts = False
                        break
                    j += 1
                if nd == 0 or nfrac > 22:
                    fast_ts = False
                if fast_ts:
                    t = float(mant) / pow10[nfrac]
                    if neg:
                        t = -t
            if not fast_ts:
                fix_row[n_fix] = out
                fix_start[n_fix] = s0
                fix_end[n_fix] = e0
                fix_line[n_fix] = line_no
                n_fix += 1
        # ---- commit the row
        ts[out] = t
        for j in range(8):
            data8[out, j] = 0
        if (can_id & _CAN_ERR_FLAG) != 0 and (can_id & _CAN_ERR_BUSERROR) != 0:
            # python-can keeps nothing but the timestamp of an error frame: Message(is_error_frame=True)
            aid[out] = 0
            bools[_EXT, out] = True
            bools[_REMOTE, out] = False
            bools[_ERROR, out] = True
            bools[_FD, out] = False
            bools[_RX, out] = True
            bools[_BRS, out] = False
            bools[_ESI, out] = False
            dlc[out] = 0
            length[out] = 0
            chan[out] = 0
        else:
            aid[out] = can_id & 0x1FFFFFFF
            bools[_EXT, out] = nid > 3
            bools[_REMOTE, out] = remote
            bools[_ERROR, out] = False
            bools[_FD, out] = is_fd
            bools[_RX, out] = rx
            bools[_BRS, out] = brs
            bools[_ESI, out] = esi
            dlc[out] = frame_dlc
            length[out] = nbytes
            chan[out] = entry
            for j in range(min(nbytes, 8)):
                data8[out, j] = scratch[j]
            if nbytes > 8:
                for j in range(nbytes):
                    wide[nwide, j] = scratch[j]
                for j in range(nbytes, 64):
                    wide[nwide, j] = 0
                wide_rows[nwide] = out
                nwide += 1
        out += 1
        pos = nxt
        line_no += 1


class _CandumpChannels:
    """Maps the kernel's channel-name entries to channel codes (python-can values, deduplicated)."""

    def __init__(self) -> None:
        self.ch_bytes = np.zeros((_LOG_MAX_CHANNELS + 1, _LOG_CHANNEL_LEN), np.uint8)
        self.ch_len = np.zeros(_LOG_MAX_CHANNELS + 1, np.int64)
        self.n_ch = 1  # entry 0: no channel (error frames)
        self.entry_code = np.full(_LOG_MAX_CHANNELS + 1, -1, np.int16)
        self.index: dict[ChannelValue, int] = {}
        self.table: list[ChannelValue] = []

    def code(self, value: ChannelValue) -> int:
        return _code_for(self.index, self.table, value)

    def map_rows(self, chan: NDArray[np.int16], n_ch: int) -> None:
        """Replace kernel entries by channel codes in place (rows written by one kernel call)."""
        for e in range(self.n_ch, n_ch):
            name = bytes(self.ch_bytes[e, : self.ch_len[e]]).decode("ascii")
            # python-can: a channel of digits only is an int, anything else the name itself
            self.entry_code[e] = self.code(int(name) if name.isdigit() else name)
        self.n_ch = n_ch
        if len(chan) == 0:
            return
        if self.entry_code[0] < 0 and (chan == 0).any():
            self.entry_code[0] = self.code(None)
        chan[:] = self.entry_code[chan]


def _candump_line_with_python_can(raw: bytes) -> list[can.Message]:
    """Parse one line exactly as python-can's CanutilsLogReader does (for lines our kernel leaves)."""
    reader = CanutilsLogReader(io.StringIO(raw.decode("utf-8") + "\n"))
    return list(reader)


def _iter_candump(path: str | os.PathLike[str], chunk_frames: int) -> Iterator[FrameChunk]:
    channels = _CandumpChannels()
    arrays = _Arrays(chunk_frames, _first_wide_cap(chunk_frames))
    buf = np.empty(_LOG_BLOCK + 1, np.uint8)  # + room for the sentinel newline
    fix_row = np.empty(_LOG_FIX_CAP, np.int64)
    fix_start = np.empty(_LOG_FIX_CAP, np.int64)
    fix_end = np.empty(_LOG_FIX_CAP, np.int64)
    fix_line = np.empty(_LOG_FIX_CAP, np.int64)
    tok = np.empty((5, 2), np.int64)
    scratch = np.empty(64, np.uint8)
    fill = pos = 0
    line_no = 1
    at_eof = False
    need_read = True
    with open(path, "rb", buffering=0) as f:
        while True:
            if need_read and not at_eof:
                if pos:
                    buf[: fill - pos] = buf[pos:fill]  # keep the incomplete last line
                    fill -= pos
                    pos = 0
                if fill == _LOG_BLOCK:
                    yield from _flush(arrays, channels.table)
                    raise LogFormatError(
                        path, line_no, f"line longer than {_LOG_BLOCK} bytes: not a candump -L log", "line"
                    )
                nread = f.readinto(buf[fill:_LOG_BLOCK].data)
                if not nread:
                    at_eof = True
                fill += nread or 0
            need_read = False
            buf[fill] = 10  # the kernel's sentinel
            first = arrays.out
            pos, out, nwide, line_no, n_ch, n_fix, status, a, b = _parse_candump(
                buf, fill, pos, at_eof, line_no, arrays.cap, arrays.out,
                arrays.ts, arrays.aid, arrays.bools, arrays.dlc, arrays.length, arrays.chan,
                arrays.data8, arrays.wide, arrays.wide_rows, arrays.nwide,
                channels.ch_bytes, channels.ch_len, channels.n_ch,
                fix_row, fix_start, fix_end, fix_line, tok, scratch,
            )  # fmt: skip
            arrays.out, arrays.nwide = out, nwide
            channels.map_rows(arrays.chan[first:out], n_ch)
            # Timestamps the kernel did not take: python-can's float(token[1:-1]), exactly.
            for k in range(n_fix):
                s, e = int(fix_start[k]), int(fix_end[k])
                try:
                    arrays.ts[fix_row[k]] = float(bytes(buf[s + 1 : e - 1]))
                except ValueError:
                    yield from _flush(arrays, channels.table, upto=int(fix_row[k]))
                    token = bytes(buf[s:e]).decode("ascii", "replace")
                    raise LogFormatError(path, int(fix_line[k]), f"bad timestamp {token!r}", "line") from None
            if status == _NEED_MORE:
                if at_eof:
                    yield from _flush(arrays, channels.table)
                    return
                need_read = True
            elif status == _FULL:
                yield _assemble(arrays, arrays.out, tuple(channels.table))
                arrays = _Arrays(chunk_frames, _first_wide_cap(chunk_frames))
            elif status == _WIDE_FULL:
                arrays.grow_wide()
            elif status == _SLOW_LINE:
                raw = bytes(buf[a:b])
                try:
                    for msg in _candump_line_with_python_can(raw):
                        arrays.put_message(msg, channels.code(_channel_of(msg)))
                except Exception as exc:  # whatever python-can raises on this line is a format error
                    yield from _flush(arrays, channels.table)
                    shown = raw[:80].decode("ascii", "replace")
                    raise LogFormatError(
                        path, line_no - 1, f"cannot parse {shown!r}: {type(exc).__name__}: {exc}", "line"
                    ) from exc
                if arrays.out == arrays.cap:
                    yield _assemble(arrays, arrays.out, tuple(channels.table))
                    arrays = _Arrays(chunk_frames, _first_wide_cap(chunk_frames))
            elif status == _TRUNCATED:
                yield from _flush(arrays, channels.table)
                shown = bytes(buf[a : min(b, a + 80)]).decode("ascii", "replace")
                raise LogFormatError(path, line_no, f"file ends inside line {shown!r} (truncated?)", "line")
            # _FIX_FULL: just call again


def _flush(arrays: _Arrays, table: list[ChannelValue], upto: int | None = None) -> Iterator[FrameChunk]:
    """Yield the rows of a chunk in progress (the first ``upto``), if there are any."""
    n = arrays.out if upto is None else upto
    if n:
        yield _assemble(arrays, n, tuple(table))


# ----------------------------------------------------------------------------------------------------------
# Vector BLF (.blf)

# The container layout and the format's constants are python-can's own (what its BLFReader and
# BLFWriter use), so the two readers cannot drift apart. The CAN objects inside a container are
# parsed field by field in the kernel below.
_FILE_HEADER = _blf.FILE_HEADER_STRUCT
_OBJ_HEADER_BASE = _blf.OBJ_HEADER_BASE_STRUCT  # signature, header size, header version, object size, type
_LOG_CONTAINER = _blf.LOG_CONTAINER_STRUCT  # compression method, uncompressed size
_LOG_CONTAINER_TYPE = _blf.LOG_CONTAINER
_NO_COMPRESSION = _blf.NO_COMPRESSION
_ZLIB_DEFLATE = _blf.ZLIB_DEFLATE
_BLF_PARSE_AT = 4 << 20  # parse the decompressed stream once this much is buffered
_BLF_READ = 1 << 20  # compressed bytes read at a time
_BLF_INFLATE_MAX = 4 << 20  # most bytes one decompress() call may produce (bounds zip bombs)

# Object types; the kernel freezes them as compile-time constants.
_CAN_MESSAGE = _blf.CAN_MESSAGE
_CAN_ERROR_EXT = _blf.CAN_ERROR_EXT
_CAN_MESSAGE2 = _blf.CAN_MESSAGE2
_CAN_FD_MESSAGE = _blf.CAN_FD_MESSAGE
_CAN_FD_MESSAGE_64 = _blf.CAN_FD_MESSAGE_64
_DLC2LEN = np.array([0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64], np.uint8)


@njit(cache=True)
def _u16(b, p):
    return np.int64(b[p]) | (np.int64(b[p + 1]) << 8)


@njit(cache=True)
def _u32(b, p):
    return (
        np.int64(b[p]) | (np.int64(b[p + 1]) << 8) | (np.int64(b[p + 2]) << 16) | (np.int64(b[p + 3]) << 24)
    )


@njit(cache=True)
def _parse_blf(
    buf,
    n,
    pos,
    start_ts,
    cap,
    out,
    ts,
    aid,
    bools,
    dlc,
    length,
    chan,
    data8,
    wide,
    wide_rows,
    nwide,
    lut,
    code_raw,
    n_codes,
):
    """Parse BLF objects from the decompressed container stream buf[pos:n] into the output arrays.

    Follows python-can's BLFReader._parse_data object by object (padding search, header versions,
    the fields of each CAN object type, timestamps). Objects of other types are skipped. Returns
    (pos, out, nwide, n_codes, status, err_pos); on _NEED_MORE ``pos`` is where the incomplete object
    (or its padding) starts. Raw channel numbers are mapped to codes through ``lut`` (-1 = new).
    """
    dlc2len = _DLC2LEN
    while True:
        if out >= cap:
            return pos, out, nwide, n_codes, _FULL, 0
        if nwide >= wide.shape[0]:
            return pos, out, nwide, n_codes, _WIDE_FULL, 0
        # python-can: data.index(b"LOBJ", pos, pos + 8) — skips up to 4 bytes of padding
        p = -1
        j = pos
        lim = min(pos + 8, n) - 4
        while j <= lim:
            if buf[j] == 76 and buf[j + 1] == 79 and buf[j + 2] == 66 and buf[j + 3] == 74:
                p = j
                break
            j += 1
        if p < 0:
            if pos + 8 > n:
                return pos, out, nwide, n_codes, _NEED_MORE, 0
            return pos, out, nwide, n_codes, _ERR_NO_OBJECT, pos
        if p + 16 > n:
            return pos, out, nwide, n_codes, _NEED_MORE, 0
        header_size = _u16(buf, p + 4)
        header_version = _u16(buf, p + 6)
        obj_size = _u32(buf, p + 8)
        obj_type = _u32(buf, p + 12)
        if obj_size < 16:
            return pos, out, nwide, n_codes, _ERR_OBJ_SIZE, p
        next_pos = p + obj_size
        if next_pos > n:
            return pos, out, nwide, n_codes, _NEED_MORE, 0
        if header_version == 1:
            q = p + 32
        elif header_version == 2:
            q = p + 40
        else:
            pos = next_pos  # python-can: unknown header version, skip the object
            continue
        if obj_type in (_CAN_MESSAGE, _CAN_MESSAGE2):
            need = 16
        elif obj_type == _CAN_ERROR_EXT:
            need = 32
        elif obj_type == _CAN_FD_MESSAGE:
            need = 84
        elif obj_type == _CAN_FD_MESSAGE_64:
            need = 40
        else:
            pos = next_pos
            continue
        if q + need > next_pos:
            return pos, out, nwide, n_codes, _ERR_OBJ_SIZE, p
        # timestamp: python-can computes float(Decimal(raw) * 1e-5 or 1e-9) + start; for raw < 2**53
        # one IEEE division by the exact 1e5/1e9 is the same correctly rounded number
        flags = _u32(buf, p + 16)
        raw_ts = float(_u32(buf, p + 28)) * 4294967296.0 + float(_u32(buf, p + 24))
        t = raw_ts / 1e5 + start_ts if flags == 1 else raw_ts / 1e9 + start_ts
        src = q  # where the payload bytes start
        ext_off = 0
        nbytes = 0
        remote = False
        is_err = False
        is_fd = False
        rx = True
        brs = False
        esi = False
        if obj_type in (_CAN_MESSAGE, _CAN_MESSAGE2):
            raw_ch = _u16(buf, q)
            mflags = buf[q + 2]
            frame_dlc = buf[q + 3]
            can_id = _u32(buf, q + 4)
            remote = (mflags & 0x80) != 0
            rx = (mflags & 1) == 0
            nbytes = min(frame_dlc, 8)
            src = q + 8
        elif obj_type == _CAN_ERROR_EXT:
            raw_ch = _u16(buf, q)
            frame_dlc = buf[q + 10]
            can_id = _u32(buf, q + 16)
            is_err = True
            nbytes = min(frame_dlc, 8)
            src = q + 24
        elif obj_type == _CAN_FD_MESSAGE:
            raw_ch = _u16(buf, q)
            mflags = buf[q + 2]
            code = buf[q + 3]
            can_id = _u32(buf, q + 4)
            fd_flags = buf[q + 13]
            valid = buf[q + 14]
            remote = (mflags & 0x80) != 0
            rx = (mflags & 1) == 0
            is_fd = (fd_flags & 1) != 0
            brs = (fd_flags & 2) != 0
            esi = (fd_flags & 4) != 0
            frame_dlc = dlc2len[code] if code <= 15 else 64
            nbytes = min(valid, 64)
            src = q + 20
        else:  # _CAN_FD_MESSAGE_64
            raw_ch = int(buf[q])
            code = buf[q + 1]
            valid = int(buf[q + 2])
            can_id = _u32(buf, q + 4)
            fd_flags = _u32(buf, q + 12)
            direction = buf[q + 34]
            ext_off = int(buf[q + 35])
            remote = (fd_flags & 0x0010) != 0
            is_fd = (fd_flags & 0x1000) != 0
            brs = (fd_flags & 0x2000) != 0
            esi = (fd_flags & 0x4000) != 0
            rx = direction == 0
            frame_dlc = dlc2len[code] if code <= 15 else 64
            if valid > 64 and not remote:
                return pos, out, nwide, n_codes, _ERR_TOO_LONG, p
            nbytes = valid
            src = q + 40
        if remote:
            nbytes = 0  # can.Message drops the data of remote frames
        code_ch = lut[raw_ch]
        if code_ch < 0:
            code_ch = n_codes
            lut[raw_ch] = code_ch
            code_raw[code_ch] = raw_ch
            n_codes += 1
        ts[out] = t
        aid[out] = can_id & 0x1FFFFFFF
        bools[_EXT, out] = (can_id & 0x80000000) != 0
        bools[_REMOTE, out] = remote
        bools[_ERROR, out] = is_err
        bools[_FD, out] = is_fd
        bools[_RX, out] = rx
        bools[_BRS, out] = brs
        bools[_ESI, out] = esi
        dlc[out] = frame_dlc
        length[out] = nbytes
        chan[out] = code_ch
        # bytes actually present: CAN_FD_MESSAGE_64 may claim more than it stores (python-can pads
        # with zeros, :issue:`1905` there)
        avail = nbytes
        if obj_type == _CAN_FD_MESSAGE_64:
            field_end = (ext_off if ext_off != 0 else obj_size) - header_size - 40
            avail = max(0, min(nbytes, field_end, next_pos - src))
        for j in range(8):
            data8[out, j] = buf[src + j] if j < avail else 0
        if nbytes > 8:
            for j in range(64):
                wide[nwide, j] = buf[src + j] if j < avail else 0
            wide_rows[nwide] = out
            nwide += 1
        out += 1
        pos = next_pos


class _Stream:
    """The decompressed BLF object stream, buffered between container reads and kernel calls."""

    def __init__(self) -> None:
        self.buf = np.empty(_BLF_PARSE_AT + _BLF_INFLATE_MAX + (1 << 16), np.uint8)
        self.start = 0  # first unparsed byte
        self.fill = 0
        self.abs0 = 0  # offset of buf[0] in the whole stream (all containers concatenated)
        self.segments: list[tuple[int, int]] = []  # (stream offset where a container starts, file offset)

    def append(self, data: bytes) -> None:
        size = len(data)
        if self.fill + size > len(self.buf):
            keep = self.fill - self.start
            if keep + size > len(self.buf):  # only when one object is larger than the buffer
                grown = np.empty(2 * (keep + size), np.uint8)
                grown[:keep] = self.buf[self.start : self.fill]
                self.buf = grown
            else:
                self.buf[:keep] = self.buf[self.start : self.fill]
            self.abs0 += self.start
            self.start, self.fill = 0, keep
        self.buf[self.fill : self.fill + size] = np.frombuffer(data, np.uint8)
        self.fill += size

    def forget_parsed(self) -> None:
        """Drop the container records that lie wholly before the first unparsed byte."""
        at = self.abs0 + self.start
        keep = bisect.bisect_right(self.segments, (at, 1 << 62)) - 1
        if keep > 0:
            del self.segments[:keep]

    def where(self, pos: int) -> str:
        """Describe a buffer position as (uncompressed offset in its container, container's file offset)."""
        at = self.abs0 + pos
        starts = [s for s, _ in self.segments if s <= at]
        if not starts:
            return f"uncompressed stream offset {at}"
        s, off = self.segments[len(starts) - 1]
        return f"uncompressed offset {at - s} of the log container at byte {off}"

    def container_at(self, pos: int) -> int:
        at = self.abs0 + pos
        offs = [off for s, off in self.segments if s <= at]
        return offs[-1] if offs else 0


class _BlfDecoder:
    """Runs the BLF kernel over the stream and turns its output into chunks."""

    def __init__(self, path: str | os.PathLike[str], chunk_frames: int, start_ts: float) -> None:
        self.path = path
        self.chunk_frames = chunk_frames
        self.start_ts = start_ts
        self.stream = _Stream()
        self.arrays = _Arrays(chunk_frames, _first_wide_cap(chunk_frames))
        self.lut = np.full(65536, -1, np.int16)
        self.code_raw = np.zeros(65536, np.int64)
        self.n_codes = 0
        self.table: list[ChannelValue] = []

    def drain(self) -> Iterator[FrameChunk]:
        """Parse every complete object in the stream; raise LogFormatError on corrupt data."""
        st, a = self.stream, self.arrays
        while True:
            pos, out, nwide, n_codes, status, err_pos = _parse_blf(
                st.buf, st.fill, st.start, self.start_ts, a.cap, a.out,
                a.ts, a.aid, a.bools, a.dlc, a.length, a.chan, a.data8, a.wide, a.wide_rows, a.nwide,
                self.lut, self.code_raw, self.n_codes,
            )  # fmt: skip
            st.start, a.out, a.nwide = pos, out, nwide
            st.forget_parsed()
            # BLF channels are 1-based; python-can reports channel - 1
            self.table.extend(int(r) - 1 for r in self.code_raw[self.n_codes : n_codes])
            self.n_codes = n_codes
            if status == _NEED_MORE:
                return
            if status == _FULL:
                yield _assemble(a, a.out, tuple(self.table))
                a = self.arrays = _Arrays(self.chunk_frames, _first_wide_cap(self.chunk_frames))
            elif status == _WIDE_FULL:
                a.grow_wide()
            else:
                yield from self.flush()
                raise LogFormatError(
                    self.path,
                    st.container_at(err_pos),
                    f"{_BLF_ERRORS[status]} ({st.where(err_pos)})",
                    "byte",
                )

    def flush(self) -> Iterator[FrameChunk]:
        yield from _flush(self.arrays, self.table)
        self.arrays = _Arrays(self.chunk_frames, _first_wide_cap(self.chunk_frames))

    def leftover(self) -> bytes:
        return bytes(self.stream.buf[self.stream.start : self.stream.fill])


def _iter_blf(path: str | os.PathLike[str], chunk_frames: int) -> Iterator[FrameChunk]:
    size = os.path.getsize(path)
    if size == 0:
        return

    def error(position: int, message: str) -> LogFormatError:
        return LogFormatError(path, position, message, "byte")

    with open(path, "rb") as f:
        head = f.read(_FILE_HEADER.size)
        if len(head) < 4 or head[:4] != b"LOGG":
            raise error(0, f"not a BLF file (signature {head[:4]!r}, expected b'LOGG')")
        if len(head) < _FILE_HEADER.size:
            raise error(0, f"file header truncated ({size} bytes)")
        header = _FILE_HEADER.unpack(head)
        header_size = header[1]
        if header_size < _FILE_HEADER.size:
            raise error(0, f"file header size {header_size} is smaller than {_FILE_HEADER.size}")
        if len(f.read(header_size - _FILE_HEADER.size)) < header_size - _FILE_HEADER.size:
            raise error(0, f"file header truncated ({size} bytes, header size {header_size})")
        dec = _BlfDecoder(path, chunk_frames, systemtime_to_timestamp(header[14:22]))
        st = dec.stream
        offset = header_size
        while True:
            base = f.read(_OBJ_HEADER_BASE.size)
            if not base:
                break
            if len(base) < _OBJ_HEADER_BASE.size:
                yield from dec.drain()
                yield from dec.flush()
                raise error(offset, f"file ends inside an object header ({size} bytes)")
            signature, _, _, obj_size, obj_type = _OBJ_HEADER_BASE.unpack(base)
            if signature != b"LOBJ":
                yield from dec.drain()
                yield from dec.flush()
                raise error(offset, f"expected a BLF object ('LOBJ'), found {signature!r}")
            if obj_size < _OBJ_HEADER_BASE.size or (
                obj_type == _LOG_CONTAINER_TYPE and obj_size < _OBJ_HEADER_BASE.size + _LOG_CONTAINER.size
            ):
                yield from dec.drain()
                yield from dec.flush()
                raise error(offset, f"BLF object size {obj_size} is too small")
            end = offset + obj_size
            if obj_type != _LOG_CONTAINER_TYPE:
                # python-can ignores objects outside containers; skip them (and their padding)
                if end > size:
                    yield from dec.drain()
                    yield from dec.flush()
                    raise error(offset, f"file ends inside a BLF object of {obj_size} bytes ({size} bytes)")
                f.seek(end + obj_size % 4)
                offset = end + obj_size % 4
                continue
            head = f.read(_LOG_CONTAINER.size)
            if len(head) < _LOG_CONTAINER.size:
                yield from dec.drain()
                yield from dec.flush()
                raise error(offset, f"file ends inside a log container header ({size} bytes)")
            method, _ = _LOG_CONTAINER.unpack(head)
            remaining = obj_size - _OBJ_HEADER_BASE.size - _LOG_CONTAINER.size
            if method not in (_NO_COMPRESSION, _ZLIB_DEFLATE):
                LOG.warning("%s: container at byte %d: unknown compression %d, skipped", path, offset, method)
                f.seek(end + obj_size % 4)
                offset = end + obj_size % 4
                continue
            st.segments.append((st.abs0 + st.fill, offset))
            inflater = zlib.decompressobj() if method == _ZLIB_DEFLATE else None
            while remaining:
                piece = f.read(min(remaining, _BLF_READ))
                if not piece:
                    if inflater is not None:
                        st.append(inflater.flush())
                    yield from dec.drain()
                    yield from dec.flush()
                    raise error(
                        offset,
                        f"file ends inside the log container at byte {offset} "
                        f"({remaining} of its {obj_size} bytes missing; file has {size} bytes)",
                    )
                remaining -= len(piece)
                if inflater is None:
                    st.append(piece)
                    if st.fill - st.start >= _BLF_PARSE_AT:
                        yield from dec.drain()
                    continue
                while True:  # max_length bounds what one compressed piece may expand to
                    try:
                        inflated = inflater.decompress(piece, _BLF_INFLATE_MAX)
                    except zlib.error as exc:
                        yield from dec.drain()
                        yield from dec.flush()
                        raise error(
                            offset, f"log container at byte {offset}: corrupt compressed data ({exc})"
                        ) from exc
                    st.append(inflated)
                    if st.fill - st.start >= _BLF_PARSE_AT:
                        yield from dec.drain()
                    piece = inflater.unconsumed_tail
                    if not piece and len(inflated) < _BLF_INFLATE_MAX:
                        break
            if inflater is not None and not inflater.eof:
                yield from dec.drain()
                yield from dec.flush()
                raise error(offset, f"log container at byte {offset}: compressed data ends early")
            f.read(obj_size % 4)  # padding, as python-can reads it (missing padding at EOF is harmless)
            offset = end + obj_size % 4
        yield from dec.drain()
        tail = dec.leftover()
        yield from dec.flush()
        # Fewer than 8 bytes without an object are padding; anything else is a cut object.
        if b"LOBJ" in tail[:8] or len(tail) >= 8:
            raise error(
                st.container_at(st.start),
                f"file ends inside a BLF object ({len(tail)} bytes of it present, {st.where(st.start)})",
            )
