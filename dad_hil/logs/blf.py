"""Fast reader of Vector BLF logs (``.blf``, as python-can's `BLFWriter` writes them).

The file is read container by container; each log container is inflated through
`zlib.decompressobj` in bounded pieces into one object stream (`_Stream`), and a jitted object
parser (`_parse_blf`) follows python-can's `BLFReader._parse_data` object by object over it, straight
into a `~dad_hil.logs.chunk.ChunkArrays`. The container layout and the format's constants are
python-can's own (its exported structs and object types), so the two readers cannot drift apart;
the CAN objects inside a container are parsed field by field in the kernels below, one per object
type. Deliberate differences: a BLF cut inside a container or an object is reported as truncated
(python-can stops silently), an object claiming more than 64 valid data bytes is an error, and so
is an object inside a container claiming more than 1 MiB (a damaged size field; waiting for its end
would buffer the rest of the file). A tolerant read (a `~dad_hil.logs.chunk.Damage` given) records
each damage and goes on at the next object signature: after a damaged object, after a container
whose compressed data is corrupt (its remaining objects are lost), where a container's compressed
data ends when its size field claims more, and at the next ``LOBJ`` in the file after a damaged
top-level header.
"""

from __future__ import annotations

import bisect
import logging
import os
import zlib
from collections.abc import Generator, Iterator
from typing import BinaryIO, NamedTuple

import numpy as np
from can.io import blf as _blf
from can.io.blf import systemtime_to_timestamp
from numpy.typing import NDArray

from dad_hil.jit import njit
from dad_hil.logs.chunk import (
    BRS,
    ERROR,
    ESI,
    EXT,
    FD,
    FILLED,
    FULL,
    NEED_MORE,
    REMOTE,
    RX,
    WIDE_FILLED,
    WIDE_FULL,
    ChannelValue,
    ChunkArrays,
    Damage,
    FrameChunk,
    LogFormatError,
    assemble,
    flush,
    store_frame,
    store_payload,
)

__all__ = ["FILE_HEADER", "OBJECT_COUNT_FIELD", "iter_blf"]

LOG = logging.getLogger(__name__)

_ERR_NO_OBJECT = 6  # no "LOBJ" where the next object should start
_ERR_OBJ_SIZE = 7  # object size smaller than its header/fields
_ERR_TOO_LONG = 8  # more than 64 valid data bytes
_FOUND = 9  # (`_find_object`) an object header is at the returned position
_ERR_HUGE = 10  # object size beyond _BLF_MAX_OBJECT

_BLF_ERRORS = {
    _ERR_NO_OBJECT: "no BLF object signature 'LOBJ' where the next object should start",
    _ERR_OBJ_SIZE: "BLF object size is smaller than its header and fields",
    _ERR_TOO_LONG: "CAN FD object claims more than 64 data bytes",
    _ERR_HUGE: "BLF object claims more than 1 MiB (a damaged size field)",
}

FILE_HEADER = _blf.FILE_HEADER_STRUCT
"""python-can's struct of the BLF file header."""
OBJECT_COUNT_FIELD = 12
"""Index of the object count among `FILE_HEADER`'s fields (for estimates: python-can's writer fills it)."""
_OBJ_HEADER_BASE = _blf.OBJ_HEADER_BASE_STRUCT  # signature, header size, header version, object size, type
_LOG_CONTAINER = _blf.LOG_CONTAINER_STRUCT  # compression method, uncompressed size
_LOG_CONTAINER_TYPE = _blf.LOG_CONTAINER
_NO_COMPRESSION = _blf.NO_COMPRESSION
_ZLIB_DEFLATE = _blf.ZLIB_DEFLATE
_BLF_PARSE_AT = 4 << 20  # parse the decompressed stream once this much is buffered
_BLF_READ = 1 << 20  # compressed bytes read at a time
_BLF_INFLATE_MAX = 4 << 20  # most bytes one decompress() call may produce (bounds zip bombs)
# An object inside a container larger than this is damage, not data: CAN objects are at most a
# few hundred bytes and Vector's containers hold 128 KiB. Without the bound, one damaged size
# field (~4 GiB) made the reader buffer the rest of the file waiting for the object's end.
_BLF_MAX_OBJECT = 1 << 20
_SCAN_BLOCK = 1 << 20  # bytes read at a time when searching the file for the next object

# Object types; the kernels freeze them as compile-time constants.
_CAN_MESSAGE = _blf.CAN_MESSAGE
_CAN_ERROR_EXT = _blf.CAN_ERROR_EXT
_CAN_MESSAGE2 = _blf.CAN_MESSAGE2
_CAN_FD_MESSAGE = _blf.CAN_FD_MESSAGE
_CAN_FD_MESSAGE_64 = _blf.CAN_FD_MESSAGE_64
_DLC2LEN = np.array([0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64], np.uint8)


class _ChannelTable(NamedTuple):
    """Raw BLF channel number -> channel code (``lut``, -1 = not seen yet) and back (``code_raw``)."""

    lut: NDArray[np.int16]
    code_raw: NDArray[np.int64]


# ----------------------------------------------------------------------------------------------------------
# Kernels: the object loop, then one per CAN object type


@njit(cache=True, inline=True)
def _u16(b, p):
    return np.int64(b[p]) | (np.int64(b[p + 1]) << 8)


@njit(cache=True, inline=True)
def _u32(b, p):
    return (
        np.int64(b[p]) | (np.int64(b[p + 1]) << 8) | (np.int64(b[p + 2]) << 16) | (np.int64(b[p + 3]) << 24)
    )


@njit(cache=True, refcount=False)
def _parse_blf(buf, n, pos, start_ts, rows, channels, n_codes):
    """Parse BLF objects from the decompressed container stream buf[pos:n] into ``rows``.

    Objects of other types and of unknown header versions are skipped, as python-can does. Returns
    (pos, n_codes, status, err_pos); on NEED_MORE ``pos`` is where the incomplete object (or its
    padding) starts. Raw channel numbers are mapped to codes through ``channels`` (new ones appended).
    """
    ts, aid, bools, dlc, length, chan, data8, wide, wide_rows, fill = rows
    lut, code_raw = channels
    out = fill[FILLED]
    nwide = fill[WIDE_FILLED]
    err_pos = 0
    while True:
        if out >= ts.shape[0]:
            status = FULL
            break
        if nwide >= wide.shape[0]:
            status = WIDE_FULL
            break
        p, status = _find_object(buf, n, pos)
        if status != _FOUND:
            err_pos = pos
            break
        status, next_pos, q, obj_type, obj_size, header_size = _object_bounds(buf, n, p)
        if status != _FOUND:
            err_pos = p
            break
        if q < 0:
            pos = next_pos  # not a CAN object, or a header version python-can skips
            continue
        # timestamp: python-can computes float(Decimal(raw) * 1e-5 or 1e-9) + start; for raw < 2**53
        # one IEEE division by the exact 1e5/1e9 is the same correctly rounded number
        raw_ts = float(_u32(buf, p + 28)) * 4294967296.0 + float(_u32(buf, p + 24))
        t = raw_ts / 1e5 + start_ts if _u32(buf, p + 16) == 1 else raw_ts / 1e9 + start_ts
        raw_ch, can_id, frame_dlc, nbytes, flags, src, avail = _can_object(
            buf, q, obj_type, obj_size, header_size, next_pos
        )
        if nbytes < 0:
            status = _ERR_TOO_LONG
            err_pos = p
            break
        code_ch = lut[raw_ch]
        if code_ch < 0:
            code_ch = n_codes
            lut[raw_ch] = code_ch
            code_raw[code_ch] = raw_ch
            n_codes += 1
        can_id &= 0x1FFFFFFF
        store_frame(ts, aid, bools, dlc, length, chan, out, t, can_id, flags, frame_dlc, nbytes, code_ch)
        nwide = store_payload(data8, wide, wide_rows, out, nwide, nbytes, buf, src, avail)
        out += 1
        pos = next_pos
    fill[FILLED] = out
    fill[WIDE_FILLED] = nwide
    return pos, n_codes, status, err_pos


@njit(cache=True, inline=True)
def _find_object(buf, n, pos):
    """python-can's ``data.index(b"LOBJ", pos, pos + 8)``, which skips up to 4 bytes of padding.

    Returns (position, _FOUND) with its 16-byte base header in the buffer, or (pos, NEED_MORE /
    _ERR_NO_OBJECT).
    """
    j = pos
    lim = min(pos + 8, n) - 4
    while j <= lim:
        if buf[j] == 76 and buf[j + 1] == 79 and buf[j + 2] == 66 and buf[j + 3] == 74:
            if j + 16 > n:
                return pos, NEED_MORE
            return j, _FOUND
        j += 1
    if pos + 8 > n:
        return pos, NEED_MORE
    return pos, _ERR_NO_OBJECT


@njit(cache=True, inline=True)
def _object_bounds(buf, n, p):
    """The object whose base header is at ``p``: (status, next object, fields, type, size, header size).

    ``fields`` is -1 for an object to skip (another type, an unknown header version). Status is
    _FOUND, NEED_MORE (the object is not wholly in the buffer) or _ERR_OBJ_SIZE.
    """
    header_size = _u16(buf, p + 4)
    header_version = _u16(buf, p + 6)
    obj_size = _u32(buf, p + 8)
    obj_type = _u32(buf, p + 12)
    if obj_size < 16:
        return _ERR_OBJ_SIZE, p, -1, obj_type, obj_size, header_size
    if obj_size > _BLF_MAX_OBJECT:
        return _ERR_HUGE, p, -1, obj_type, obj_size, header_size
    next_pos = p + obj_size
    if next_pos > n:
        return NEED_MORE, p, -1, obj_type, obj_size, header_size
    if header_version == 1:
        q = p + 32
    elif header_version == 2:
        q = p + 40
    else:
        return _FOUND, next_pos, -1, obj_type, obj_size, header_size
    if obj_type in (_CAN_MESSAGE, _CAN_MESSAGE2):
        need = 16
    elif obj_type == _CAN_ERROR_EXT:
        need = 32
    elif obj_type == _CAN_FD_MESSAGE:
        need = 84
    elif obj_type == _CAN_FD_MESSAGE_64:
        need = 40
    else:
        return _FOUND, next_pos, -1, obj_type, obj_size, header_size
    if q + need > next_pos:
        return _ERR_OBJ_SIZE, p, -1, obj_type, obj_size, header_size
    return _FOUND, next_pos, q, obj_type, obj_size, header_size


@njit(cache=True, inline=True)
def _can_object(buf, q, obj_type, obj_size, header_size, next_pos):
    """The frame of the CAN object whose fields start at ``q``.

    Returns (raw channel, can_id with the extended bit, dlc, data bytes, flags, payload start,
    payload bytes present); data bytes is -1 for an FD object claiming more than 64.
    """
    if obj_type in (_CAN_MESSAGE, _CAN_MESSAGE2):
        raw_ch, can_id, frame_dlc, nbytes, flags = _can_message(buf, q)
        src = q + 8
    elif obj_type == _CAN_ERROR_EXT:
        raw_ch = _u16(buf, q)
        frame_dlc = int(buf[q + 10])
        can_id = _u32(buf, q + 16)
        nbytes = min(frame_dlc, 8)
        flags = (1 << ERROR) | (1 << RX)
        src = q + 24
    elif obj_type == _CAN_FD_MESSAGE:
        raw_ch, can_id, frame_dlc, nbytes, flags = _can_fd_message(buf, q)
        src = q + 20
    else:
        raw_ch, can_id, frame_dlc, nbytes, flags = _can_fd_message_64(buf, q)
        src = q + 40
    if (can_id & 0x80000000) != 0:
        flags |= 1 << EXT
    if (flags & (1 << REMOTE)) != 0:
        nbytes = 0  # can.Message drops the data of remote frames
    avail = nbytes
    if obj_type == _CAN_FD_MESSAGE_64 and nbytes >= 0:
        # bytes actually present: CAN_FD_MESSAGE_64 may claim more than it stores (python-can pads
        # with zeros, :issue:`1905` there); the extended data offset, if any, ends the payload
        ext_off = int(buf[q + 35])
        field_end = (ext_off if ext_off != 0 else obj_size) - header_size - 40
        avail = max(0, min(nbytes, field_end, next_pos - src))
    return raw_ch, can_id, frame_dlc, nbytes, flags, src, avail


@njit(cache=True, inline=True)
def _can_message(buf, q):
    """CAN_MESSAGE / CAN_MESSAGE2: (raw channel, can_id, dlc, data bytes, flags)."""
    mflags = buf[q + 2]
    frame_dlc = int(buf[q + 3])
    flags = (1 << REMOTE) if (mflags & 0x80) != 0 else 0
    flags |= (1 << RX) if (mflags & 1) == 0 else 0
    return _u16(buf, q), _u32(buf, q + 4), frame_dlc, min(frame_dlc, 8), flags


@njit(cache=True, inline=True)
def _can_fd_message(buf, q):
    """CAN_FD_MESSAGE: (raw channel, can_id, dlc, data bytes, flags)."""
    mflags = buf[q + 2]
    code = int(buf[q + 3])
    fd_flags = buf[q + 13]
    flags = (1 << REMOTE) if (mflags & 0x80) != 0 else 0
    flags |= (1 << RX) if (mflags & 1) == 0 else 0
    flags |= (1 << FD) if (fd_flags & 1) != 0 else 0
    flags |= (1 << BRS) if (fd_flags & 2) != 0 else 0
    flags |= (1 << ESI) if (fd_flags & 4) != 0 else 0
    frame_dlc = int(_DLC2LEN[code]) if code <= 15 else 64
    return _u16(buf, q), _u32(buf, q + 4), frame_dlc, min(int(buf[q + 14]), 64), flags


@njit(cache=True, inline=True)
def _can_fd_message_64(buf, q):
    """CAN_FD_MESSAGE_64: (raw channel, can_id, dlc, data bytes or -1 if over 64, flags)."""
    code = int(buf[q + 1])
    valid = int(buf[q + 2])
    fd_flags = _u32(buf, q + 12)
    flags = (1 << REMOTE) if (fd_flags & 0x0010) != 0 else 0
    flags |= (1 << FD) if (fd_flags & 0x1000) != 0 else 0
    flags |= (1 << BRS) if (fd_flags & 0x2000) != 0 else 0
    flags |= (1 << ESI) if (fd_flags & 0x4000) != 0 else 0
    flags |= (1 << RX) if buf[q + 34] == 0 else 0
    frame_dlc = int(_DLC2LEN[code]) if code <= 15 else 64
    if valid > 64 and (flags & (1 << REMOTE)) == 0:
        valid = -1
    return np.int64(buf[q]), _u32(buf, q + 4), frame_dlc, valid, flags


# ----------------------------------------------------------------------------------------------------------
# The reader around the kernel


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


class _Decoder:
    """Runs the BLF kernel over the stream and turns its output into chunks.

    ``damage`` None: strict, the first damage raises after the frames before it. A `Damage`: the
    damage is recorded, and the stream resynchronises on the next object signature ``LOBJ``
    (``resync``: still looking for it when the buffered bytes ran out).
    """

    def __init__(
        self, path: str | os.PathLike[str], chunk_frames: int, start_ts: float, damage: Damage | None
    ) -> None:
        self.path = path
        self.chunk_frames = chunk_frames
        self.start_ts = start_ts
        self.damage = damage
        self.resync = False
        self.stream = _Stream()
        self.arrays = ChunkArrays.for_chunk(chunk_frames)
        self.channels = _ChannelTable(np.full(65536, -1, np.int16), np.zeros(65536, np.int64))
        self.n_codes = 0
        self.table: list[ChannelValue] = []

    def drain(self) -> Iterator[FrameChunk]:
        """Parse every complete object in the stream; damage is `damaged` (raise, or resync)."""
        st = self.stream
        while not self.resync or self._find_signature(st.start):
            st.start, n_codes, status, err_pos = _parse_blf(
                st.buf, st.fill, st.start, self.start_ts, self.arrays.rows, self.channels, self.n_codes
            )
            st.forget_parsed()
            # BLF channels are 1-based; python-can reports channel - 1
            self.table.extend(int(r) - 1 for r in self.channels.code_raw[self.n_codes : n_codes])
            self.n_codes = n_codes
            if status == NEED_MORE:
                return
            if status == FULL:
                yield assemble(self.arrays, self.arrays.out, tuple(self.table))
                self.arrays = ChunkArrays.for_chunk(self.chunk_frames)
            elif status == WIDE_FULL:
                self.arrays.grow_wide()
            else:
                where = f"{_BLF_ERRORS[status]} ({st.where(err_pos)})"
                yield from self.damaged(_error(self.path, st.container_at(err_pos), where))
                st.start = err_pos + 1  # tolerant: look for the next object after the damage

    def _find_signature(self, start: int) -> bool:
        """Move the stream to the next ``LOBJ`` at or after ``start``; False (keeping the last three
        bytes, which may begin one) when the buffered stream has none."""
        st = self.stream
        found = st.buf[start : st.fill].tobytes().find(b"LOBJ")
        if found < 0:
            st.start = max(start, st.fill - 3)
            return False
        st.start = start + found
        self.resync = False
        return True

    def damaged(self, error: LogFormatError, *, ends_read: bool = False) -> Iterator[FrameChunk]:
        """Strict: yield every frame before the damage, then raise ``error``. Tolerant: record it
        and resynchronise on the next object (``ends_read``: nothing after it can be read)."""
        if self.damage is None:
            yield from self.flush()
            raise error
        self.damage.add(error, ends_read=ends_read)
        self.resync = True

    def container_damaged(self, error: LogFormatError, *, cut: bool = True) -> Iterator[FrameChunk]:
        """Damage found outside the object stream (a container, the file): the objects already
        in the stream are parsed first, then `damaged`. ``cut``: the stream lost bytes there."""
        yield from self.drain()
        yield from self.damaged(error)
        if cut:
            # Tolerant: the object the damage cut short starts at the stream's start; its rest
            # is lost, so the search for the next object begins after its signature.
            self.stream.start = min(self.stream.start + 1, self.stream.fill)

    def damaged_to_the_end(self) -> None:
        """Tolerant: no object follows the last damage, so the read ended there."""
        if self.damage is not None:
            self.damage.ended_early = True

    def flush(self) -> Iterator[FrameChunk]:
        yield from flush(self.arrays, self.table)
        self.arrays = ChunkArrays.for_chunk(self.chunk_frames)

    def fail(self, error: LogFormatError) -> Iterator[FrameChunk]:
        """The file ends inside a unit: every frame before it, then ``error`` (recorded when
        tolerant; either way the read ends, by the exception `iter_blf` turns into damage)."""
        yield from self.drain()
        yield from self.flush()
        raise error

    def leftover(self) -> bytes:
        return bytes(self.stream.buf[self.stream.start : self.stream.fill])


def _error(path: str | os.PathLike[str], position: int, message: str) -> LogFormatError:
    return LogFormatError(path, position, message, "byte")


def _read_file_header(f: BinaryIO, path: str | os.PathLike[str], size: int) -> tuple[int, float]:
    """Check the file header: (its size, the start timestamp the object times count from)."""
    head = f.read(FILE_HEADER.size)
    if len(head) < 4 or head[:4] != b"LOGG":
        raise _error(path, 0, f"not a BLF file (signature {head[:4]!r}, expected b'LOGG')")
    if len(head) < FILE_HEADER.size:
        raise _error(path, 0, f"file header truncated ({size} bytes)")
    header = FILE_HEADER.unpack(head)
    header_size = header[1]
    if header_size < FILE_HEADER.size:
        raise _error(path, 0, f"file header size {header_size} is smaller than {FILE_HEADER.size}")
    if len(f.read(header_size - FILE_HEADER.size)) < header_size - FILE_HEADER.size:
        raise _error(path, 0, f"file header truncated ({size} bytes, header size {header_size})")
    return header_size, systemtime_to_timestamp(header[14:22])


def _object_header(
    f: BinaryIO, path: str | os.PathLike[str], offset: int, size: int
) -> tuple[int, int] | LogFormatError | None:
    """The next top-level object's (size, type); None at the end of the file; the error if damaged."""
    base = f.read(_OBJ_HEADER_BASE.size)
    if not base:
        return None
    if len(base) < _OBJ_HEADER_BASE.size:
        return _error(path, offset, f"file ends inside an object header ({size} bytes)")
    signature, _, _, obj_size, obj_type = _OBJ_HEADER_BASE.unpack(base)
    if signature != b"LOBJ":
        return _error(path, offset, f"expected a BLF object ('LOBJ'), found {signature!r}")
    if obj_size < _OBJ_HEADER_BASE.size or (
        obj_type == _LOG_CONTAINER_TYPE and obj_size < _OBJ_HEADER_BASE.size + _LOG_CONTAINER.size
    ):
        return _error(path, offset, f"BLF object size {obj_size} is too small")
    if obj_type != _LOG_CONTAINER_TYPE and offset + obj_size > size:
        return _error(path, offset, f"file ends inside a BLF object of {obj_size} bytes ({size} bytes)")
    return obj_size, obj_type


def _next_signature(f: BinaryIO, start: int) -> int | None:
    """File offset of the next ``LOBJ`` at or after ``start`` (None: there is none), read in blocks."""
    f.seek(start)
    at, carry = start, b""
    while True:
        block = f.read(_SCAN_BLOCK)
        if not block:
            return None
        data = carry + block
        found = data.find(b"LOBJ")
        if found >= 0:
            return at - len(carry) + found
        carry = data[-3:]
        at += len(block)


def _read_container(
    f: BinaryIO, dec: _Decoder, offset: int, obj_size: int, size: int
) -> Iterator[FrameChunk]:
    """Feed one log container's (inflated) contents to the decoder, parsing as the stream fills.

    Returns with the file at the next top-level object: after the container (and its padding), or,
    tolerant, after its damage -- a container whose compressed data is corrupt is skipped, and one
    whose compressed data ends before the size it claims ends where the data ends.
    """
    path, st = dec.path, dec.stream
    head = f.read(_LOG_CONTAINER.size)
    if len(head) < _LOG_CONTAINER.size:
        yield from dec.fail(_error(path, offset, f"file ends inside a log container header ({size} bytes)"))
    method, _ = _LOG_CONTAINER.unpack(head)
    remaining = obj_size - _OBJ_HEADER_BASE.size - _LOG_CONTAINER.size
    if method not in (_NO_COMPRESSION, _ZLIB_DEFLATE):
        LOG.warning("%s: container at byte %d: unknown compression %d, skipped", path, offset, method)
        f.seek(offset + obj_size + obj_size % 4)
        return
    st.segments.append((st.abs0 + st.fill, offset))
    inflater = zlib.decompressobj() if method == _ZLIB_DEFLATE else None
    while remaining:
        piece = f.read(min(remaining, _BLF_READ))
        if not piece:
            if inflater is not None:
                st.append(inflater.flush())
            missing = f"({remaining} of its {obj_size} bytes missing; file has {size} bytes)"
            yield from dec.fail(
                _error(path, offset, f"file ends inside the log container at byte {offset} {missing}")
            )
        remaining -= len(piece)
        if inflater is None:
            st.append(piece)
            if st.fill - st.start >= _BLF_PARSE_AT:
                yield from dec.drain()
            continue
        if not (yield from _inflate(inflater, piece, dec, offset)):
            f.seek(offset + obj_size + obj_size % 4)  # tolerant: the corrupt container is skipped
            return
        if inflater.eof and (remaining or inflater.unused_data):
            # The compressed data ended before the size the container claims: the size field is
            # damaged. What follows the data is the next object (reading on would buffer it all).
            end = f.tell() - len(inflater.unused_data)
            claimed = f"claims {obj_size} bytes, its compressed data ends after {end - offset}"
            error = _error(path, offset, f"log container at byte {offset} {claimed}")
            yield from dec.container_damaged(error, cut=False)  # the stream itself is whole
            f.seek(end)
            return
    if inflater is not None and not inflater.eof:
        yield from dec.container_damaged(
            _error(path, offset, f"log container at byte {offset}: compressed data ends early")
        )
    f.read(obj_size % 4)  # padding, as python-can reads it (missing padding at EOF is harmless)


def _inflate(
    inflater: zlib._Decompress, piece: bytes, dec: _Decoder, offset: int
) -> Generator[FrameChunk, None, bool]:
    """Inflate one compressed piece into the stream; max_length bounds what it may expand to.

    Returns False when the data is corrupt (tolerant: recorded; the rest of the container is lost).
    """
    st = dec.stream
    while True:
        try:
            inflated = inflater.decompress(piece, _BLF_INFLATE_MAX)
        except zlib.error as exc:
            error = _error(
                dec.path, offset, f"log container at byte {offset}: corrupt compressed data ({exc})"
            )
            error.__cause__ = exc
            yield from dec.container_damaged(error)
            return False
        st.append(inflated)
        if st.fill - st.start >= _BLF_PARSE_AT:
            yield from dec.drain()
        piece = inflater.unconsumed_tail
        if not piece and len(inflated) < _BLF_INFLATE_MAX:
            return True


def iter_blf(
    path: str | os.PathLike[str], chunk_frames: int, damage: Damage | None = None
) -> Iterator[FrameChunk]:
    """Stream a BLF log as chunks of at most ``chunk_frames`` frames.

    With ``damage`` given, a damaged object or container is recorded there and the read goes on at
    the next object signature (``LOBJ``) after it, as far as the file allows; a file cut inside a
    unit is recorded and ends the read. Memory stays bounded whatever a size field claims.

    Raises:
        LogFormatError: strict (``damage`` None): a damaged header, container or object, or a file
            cut inside one (the position is the byte offset of the top-level object where the damage
            was found) -- after every frame before it was yielded.
        OSError: the file cannot be read.
    """
    try:
        yield from _iter_blf(path, chunk_frames, damage)
    except LogFormatError as error:
        if damage is None:
            raise
        damage.add(error, ends_read=True)


def _iter_blf(path: str | os.PathLike[str], chunk_frames: int, damage: Damage | None) -> Iterator[FrameChunk]:
    """`iter_blf`; a damage it cannot read past is raised, also when tolerant."""
    size = os.path.getsize(path)
    if size == 0:
        return
    with open(path, "rb") as f:
        header_size, start_ts = _read_file_header(f, path, size)
        dec = _Decoder(path, chunk_frames, start_ts, damage)
        st = dec.stream
        offset = header_size
        while True:
            found = _object_header(f, path, offset, size)
            if found is None:
                break
            if isinstance(found, LogFormatError):
                if "file ends" in found.message or damage is None:
                    yield from dec.fail(found)
                yield from dec.container_damaged(found)
                resume = _next_signature(f, offset + 1)
                if resume is None:  # (tolerant here: strict raised in fail)
                    dec.damaged_to_the_end()
                    break
                f.seek(offset := resume)
                continue
            obj_size, obj_type = found
            if obj_type == _LOG_CONTAINER_TYPE:
                yield from _read_container(f, dec, offset, obj_size, size)
                offset = f.tell()
            else:  # python-can ignores objects outside containers; skip them (and their padding)
                offset += obj_size + obj_size % 4
                f.seek(offset)
        yield from dec.drain()
        tail = dec.leftover()
        yield from dec.flush()
        # Fewer than 8 bytes without an object are padding; anything else is a cut object.
        if (b"LOBJ" in tail[:8] or len(tail) >= 8) and not dec.resync:
            raise _error(
                path,
                st.container_at(st.start),
                f"file ends inside a BLF object ({len(tail)} bytes of it present, {st.where(st.start)})",
            )
