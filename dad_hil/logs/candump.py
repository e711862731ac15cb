"""Fast reader of candump ``-L`` logs (``.log``, as python-can's `CanutilsLogWriter` and candump write them).

The file is read in large byte blocks and parsed by a jitted line parser (`_parse_candump`) straight
into a `~dad_hil.logs.chunk.ChunkArrays`. Each line goes through one of two parsers:

* the **fast line** (`_fast_line`): a single pass for the shape python-can and candump write,
  ``(<digits>.<digits>) <channel> <id>#<data>[ R| T]``, with no bounds checks (the block ends with a
  sentinel newline);
* the **general line** (`_general_line`): a tokenizer that mirrors python-can's `CanutilsLogReader`
  (tabs, CR line ends, signed or odd timestamps, ...).

A line neither accepts stops the kernel (``_SLOW_LINE``) and is handed to python-can's own reader, so
unusual spellings are read exactly as python-can reads them; timestamps that are not plain decimals
below 2**53 are left to python's ``float()`` (the ``fix`` table). Deliberate difference: a last line
with no line end is reported as truncated (python-can would decode the cut line).
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Iterator
from typing import NamedTuple

import can
import numpy as np
from can.io.canutils import CanutilsLogReader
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
    MAX_TIMESTAMP_S,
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
    channel_of,
    code_for,
    flush,
    quote,
    shorten,
    store_frame,
    store_payload,
)

__all__ = ["iter_candump"]

_FIX_FULL = 3  # the table of timestamps left to python is full; resolve and call again
_SLOW_LINE = 4  # a line the kernel does not handle; python-can parses it
_TRUNCATED = 5  # the file ends inside a line
# What `_general_line` makes of a line (besides NEED_MORE, _SLOW_LINE, _TRUNCATED)
_FRAME = 6  # a frame, timestamp parsed
_FRAME_FIX = 7  # a frame whose timestamp python's float() must parse
_BLANK = 8  # nothing but whitespace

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
# python-can keeps nothing but the timestamp of an error frame: Message(is_error_frame=True)
_ERROR_FRAME_FLAGS = (1 << EXT) | (1 << ERROR) | (1 << RX)


class _Work(NamedTuple):
    """The kernel's tables besides the chunk, passed as one argument and unpacked on entry (as `ChunkRows`).

    ``ch_bytes``/``ch_len``: channel names by entry (entry 0 = no channel, for error frames);
    ``fix_*``: rows whose timestamp python parses (row, token start/end in the block, line number);
    ``tok``: the (start, end) of the first five tokens of a general line; ``scratch``: the payload of
    the line being parsed.
    """

    ch_bytes: NDArray[np.uint8]
    ch_len: NDArray[np.int64]
    fix_row: NDArray[np.int64]
    fix_start: NDArray[np.int64]
    fix_end: NDArray[np.int64]
    fix_line: NDArray[np.int64]
    tok: NDArray[np.int64]
    scratch: NDArray[np.uint8]

    @classmethod
    def new(cls) -> _Work:
        return cls(
            ch_bytes=np.zeros((_LOG_MAX_CHANNELS + 1, _LOG_CHANNEL_LEN), np.uint8),
            ch_len=np.zeros(_LOG_MAX_CHANNELS + 1, np.int64),
            fix_row=np.empty(_LOG_FIX_CAP, np.int64),
            fix_start=np.empty(_LOG_FIX_CAP, np.int64),
            fix_end=np.empty(_LOG_FIX_CAP, np.int64),
            fix_line=np.empty(_LOG_FIX_CAP, np.int64),
            tok=np.empty((5, 2), np.int64),
            scratch=np.empty(64, np.uint8),
        )


# ----------------------------------------------------------------------------------------------------------
# Kernels: the main loop, then the fast line's states, then the general line's


@njit(cache=True, refcount=False)
def _parse_candump(buf, n, pos, at_eof, line_no, n_ch, rows, work):
    """Parse candump -L lines from buf[pos:n] into ``rows``, from row ``rows.fill[FILLED]`` on.

    ``buf[n]`` must be a newline (the fast line's sentinel). A line the fast parser refuses goes to
    the general one; one that refuses too stops the loop with _SLOW_LINE. Channel names become entries
    of ``work.ch_bytes`` (python maps entries to channel codes). Returns
    (pos, line_no, n_ch, n_fix, status, a, b): ``buf[a:b]`` is the slow or truncated line.
    """
    ts, aid, bools, dlc, length, chan, data8, wide, wide_rows, fill = rows
    ch_bytes, ch_len, fix_row, fix_start, fix_end, fix_line, tok, scratch = work
    out = fill[FILLED]
    nwide = fill[WIDE_FILLED]
    n_fix = 0
    last_ch = -1
    a = 0
    b = 0
    while True:
        if out >= ts.shape[0]:
            status = FULL
            break
        if n_fix >= fix_row.shape[0]:
            status = _FIX_FULL
            break
        if nwide >= wide.shape[0]:
            status = WIDE_FULL
            break
        ok, nxt, t, entry, n_ch, can_id, nid, flags, frame_dlc, nbytes = _fast_line(
            buf, n, pos, ch_bytes, ch_len, scratch, n_ch, last_ch
        )
        if entry > 0:
            last_ch = entry
        if not ok:
            kind, nxt, le, t, entry, n_ch, can_id, nid, flags, frame_dlc, nbytes = _general_line(
                buf, n, pos, at_eof, tok, scratch, ch_bytes, ch_len, n_ch, last_ch
            )
            if kind == _BLANK:
                if le < n:
                    line_no += 1
                pos = nxt
                if pos >= n and at_eof:
                    status = NEED_MORE
                    break
                continue
            if kind in (NEED_MORE, _TRUNCATED, _SLOW_LINE):
                status = kind
                a, b = pos, le
                if kind == _SLOW_LINE:
                    pos = nxt
                    line_no += 1
                break
            last_ch = entry
            if kind == _FRAME_FIX:
                fix_row[n_fix] = out
                fix_start[n_fix] = tok[0, 0]
                fix_end[n_fix] = tok[0, 1]
                fix_line[n_fix] = line_no
                n_fix += 1
        if (can_id & _CAN_ERR_FLAG) != 0 and (can_id & _CAN_ERR_BUSERROR) != 0:
            can_id, flags, frame_dlc, nbytes, entry = 0, _ERROR_FRAME_FLAGS, 0, 0, 0
        else:
            can_id &= 0x1FFFFFFF
            flags |= (1 << EXT) if nid > 3 else 0
        store_frame(ts, aid, bools, dlc, length, chan, out, t, can_id, flags, frame_dlc, nbytes, entry)
        nwide = store_payload(data8, wide, wide_rows, out, nwide, nbytes, scratch, 0, nbytes)
        out += 1
        pos = nxt
        line_no += 1
    fill[FILLED] = out
    fill[WIDE_FILLED] = nwide
    return pos, line_no, n_ch, n_fix, status, a, b


@njit(cache=True, inline=True)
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


@njit(cache=True, inline=True)
def _fast_line(buf, n, ls, ch_bytes, ch_len, scratch, n_ch, last_ch):
    """The fast line at ``ls``: every scan stops at the sentinel newline at buf[n] at the latest.

    Returns (ok, next line, t, channel entry, n_ch, can_id, id digits, flags, dlc, data bytes); the
    payload is in ``scratch``. ``entry`` and ``n_ch`` are valid even when ``ok`` is False (a
    channel seen here is in the table either way).
    """
    t, i = _fast_stamp(buf, ls)
    entry = -1
    if i < 0:
        return False, ls, t, entry, n_ch, 0, 0, 0, 0, 0
    entry, n_ch, i = _fast_channel(buf, i, ch_bytes, ch_len, n_ch, last_ch)
    if entry <= 0:
        return False, ls, t, entry, n_ch, 0, 0, 0, 0, 0
    ok, i, can_id, nid, flags, frame_dlc, nbytes = _fast_frame(buf, i, scratch)
    if not ok:
        return False, ls, t, entry, n_ch, can_id, nid, flags, frame_dlc, nbytes
    # an optional lone r/t token, then the line end
    if buf[i] == 32:
        while buf[i] == 32:
            i += 1
        c = buf[i] | 0x20
        if (c == 114 or c == 116) and buf[i + 1] <= 32:
            if c == 114:
                flags |= 1 << RX
            else:
                flags &= ~(1 << RX)
            i += 1
            while buf[i] == 32:
                i += 1
    if buf[i] == 10 and i < n:
        return True, i + 1, t, entry, n_ch, can_id, nid, flags, frame_dlc, nbytes
    if buf[i] == 13 and buf[i + 1] == 10 and i + 1 < n:
        return True, i + 2, t, entry, n_ch, can_id, nid, flags, frame_dlc, nbytes
    return False, ls, t, entry, n_ch, can_id, nid, flags, frame_dlc, nbytes


@njit(cache=True, inline=True)
def _fast_stamp(buf, i):
    """``(<digits>[.<digits>]) `` at ``i``: (timestamp, index after it), or (nan, -1).

    An integer mantissa below 2**53 is exact, so one division by 10**k is float()'s result.
    """
    if buf[i] != 40:  # (
        return np.nan, -1
    mant, nint, i = _digits(buf, i + 1, 0)
    nd = nint
    if buf[i] == 46:  # .
        mant, nfrac, i = _digits(buf, i + 1, mant)
        nd += nfrac
    if buf[i] == 41 and buf[i + 1] == 32 and 1 <= nd <= 18 and mant < _TWO53:
        t = float(mant) / _POW10[nd - nint]
        if t < MAX_TIMESTAMP_S:  # an absurd one goes the slow way, where it is reported
            return t, i + 2
    return np.nan, -1


@njit(cache=True, inline=True)
def _digits(buf, i, value):
    """Decimal digits at ``i`` appended to ``value``: (value, digits read, index after them).

    The scan stops at the first non-digit, at the sentinel newline at the latest.
    """
    start = i
    while True:
        d = int(buf[i]) - 48
        if d < 0 or d > 9:
            return value, i - start, i
        value = value * 10 + d
        i += 1


@njit(cache=True, inline=True)
def _fast_channel(buf, i, ch_bytes, ch_len, n_ch, last_ch):
    """The channel token after the timestamp: (entry or -1, n_ch, index after it and its spaces)."""
    while buf[i] == 32:
        i += 1
    s1 = i
    entry = -1
    if last_ch > 0:  # usually the previous line's channel: compare with it first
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
        while buf[i] == 32:
            i += 1
    return entry, n_ch, i


@njit(cache=True, inline=True)
def _fast_frame(buf, i, scratch):
    """``<id>#<data>``, ``<id>#R[<dlc>]`` or ``<id>##<flags><data>`` at ``i`` (sentinel-bounded scans).

    Returns (ok, index after it, can_id, id digits, flags, dlc, data bytes); flags has RX set (a
    line without a marker is received) and FD/BRS/ESI/REMOTE as written.
    """
    hexv = _HEX
    can_id = 0
    flags = 1 << RX
    s2 = i
    while True:
        v = hexv[buf[i]]
        if v < 0:
            break
        can_id = can_id * 16 + v
        i += 1
    nid = i - s2
    if not (buf[i] == 35 and 1 <= nid <= 8):
        return False, i, can_id, nid, flags, 0, 0
    i += 1
    if buf[i] == 35:  # ## : CAN FD, then one flags digit
        fl = int(buf[i + 1]) - 48
        flags |= 1 << FD
        if fl < 0 or fl > 9:
            return False, i, can_id, nid, flags, 0, 0
        flags |= ((1 << BRS) if (fl & 1) != 0 else 0) | ((1 << ESI) if (fl & 2) != 0 else 0)
        i += 2
    if (buf[i] | 0x20) == 114:  # R[<dlc>]: remote frame
        flags |= 1 << REMOTE
        frame_dlc, nd, i = _digits(buf, i + 1, 0)
        return nd <= 3 and frame_dlc <= 255, i, can_id, nid, flags, frame_dlc, 0
    nbytes = 0
    while True:
        hi = hexv[buf[i]]
        if hi < 0:
            break
        lo = hexv[buf[i + 1]]
        if lo < 0 or nbytes >= 64:
            return False, i, can_id, nid, flags, nbytes, nbytes
        scratch[nbytes] = hi * 16 + lo
        nbytes += 1
        i += 2
    return True, i, can_id, nid, flags, nbytes, nbytes


@njit(cache=True, inline=True)
def _general_line(buf, n, ls, at_eof, tok, scratch, ch_bytes, ch_len, n_ch, last_ch):
    """The line at ``ls`` as python-can's CanutilsLogReader splits it (its tokens in ``tok``).

    Returns (kind, next line, line end, t, entry, n_ch, can_id, id digits, flags, dlc, data bytes);
    kind is _FRAME, _FRAME_FIX (the timestamp token ``tok[0]`` is left to python), _BLANK,
    NEED_MORE (the line may continue in the next block), _TRUNCATED or _SLOW_LINE.
    """
    le, nxt, more = _line_end(buf, n, ls, at_eof)
    if more:
        return NEED_MORE, ls, le, np.nan, -1, n_ch, 0, 0, 0, 0, 0
    ntok, odd = _tokens(buf, ls, le, tok)
    if ntok == 0:
        return _BLANK, nxt, le, np.nan, -1, n_ch, 0, 0, 0, 0, 0
    if le >= n:  # content, but the file ended before the line did
        return _TRUNCATED, ls, le, np.nan, -1, n_ch, 0, 0, 0, 0, 0
    slow = odd or ntok < 3 or ntok > 4
    rx = True
    if not slow and ntok == 4:
        slow, rx = _rx_marker(buf, tok[3, 0], tok[3, 1])
    can_id = 0
    nid = 0
    flags = 0
    frame_dlc = 0
    nbytes = 0
    if not slow:
        slow, can_id, nid, flags, frame_dlc, nbytes = _frame_token(buf, tok[2, 0], tok[2, 1], scratch)
    entry = -1
    if not slow:
        entry, n_ch = _channel_entry(buf, tok[1, 0], tok[1, 1] - tok[1, 0], ch_bytes, ch_len, n_ch, last_ch)
        slow = entry < 0
    if slow:
        return _SLOW_LINE, nxt, le, np.nan, entry, n_ch, 0, 0, 0, 0, 0
    flags |= (1 << RX) if rx else 0
    ok, t = _token_stamp(buf, tok[0, 0], tok[0, 1])
    kind = _FRAME if ok else _FRAME_FIX
    return kind, nxt, le, t, entry, n_ch, can_id, nid, flags, frame_dlc, nbytes


@njit(cache=True, inline=True)
def _line_end(buf, n, ls, at_eof):
    """Where the line at ``ls`` ends and the next starts (python's text mode: \\n, \\r\\n, \\r).

    Returns (line end, next line, more): ``more`` when the block ends before the line end is known.
    """
    le = ls
    while le < n and buf[le] != 10 and buf[le] != 13:
        le += 1
    if le >= n:
        return le, n, not at_eof
    if buf[le] == 13:
        if le + 1 < n:
            return le, (le + 2 if buf[le + 1] == 10 else le + 1), False
        return le, le + 1, not at_eof
    return le, le + 1, False


@njit(cache=True, inline=True)
def _tokens(buf, ls, le, tok):
    """Split buf[ls:le] at spaces and tabs into ``tok`` (the first five); returns (count, odd).

    ``odd``: a token holds other control or non-ASCII bytes, which are whitespace or text in ways
    only python-can's str handling gets exactly right.
    """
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
    return ntok, odd


@njit(cache=True, inline=True)
def _rx_marker(buf, s3, e3):
    """The fourth token: python-can looks at the last two characters of the stripped line.

    Returns (slow, rx): ``slow`` when it is not a lone r/t after a space.
    """
    if e3 - s3 != 1 or buf[s3 - 1] != 32:
        return True, True
    c = buf[s3] | 0x20
    if c == 114:  # r
        return False, True
    if c == 116:  # t
        return False, False
    return True, True


@njit(cache=True, inline=True)
def _frame_token(buf, s2, e2, scratch):
    """The frame token buf[s2:e2]: ``<id>#<data>``, ``<id>#R[<dlc>]`` or ``<id>##<flags><data>``.

    Returns (slow, can_id, id digits, flags, dlc, data bytes); flags without RX (the caller adds it).
    """
    hexv = _HEX
    h = s2
    while h < e2 and buf[h] != 35:
        h += 1
    nid = h - s2
    if h >= e2 or nid < 1 or nid > 8:
        return True, 0, nid, 0, 0, 0
    can_id = 0
    for j in range(s2, h):
        v = hexv[buf[j]]
        if v < 0:
            return True, 0, nid, 0, 0, 0
        can_id = can_id * 16 + v
    flags = 0
    r = h + 1
    if r < e2 and buf[r] == 35:
        flags |= 1 << FD
        if r + 1 >= e2 or buf[r + 1] < 48 or buf[r + 1] > 57:
            return True, can_id, nid, flags, 0, 0
        fl = int(buf[r + 1]) - 48
        flags |= ((1 << BRS) if (fl & 1) != 0 else 0) | ((1 << ESI) if (fl & 2) != 0 else 0)
        r += 2
    if r < e2 and (buf[r] | 0x20) == 114:
        flags |= 1 << REMOTE
        if e2 - (r + 1) > 3:
            return True, can_id, nid, flags, 0, 0
        frame_dlc = 0
        for j in range(r + 1, e2):
            if buf[j] < 48 or buf[j] > 57:
                return True, can_id, nid, flags, 0, 0
            frame_dlc = frame_dlc * 10 + (int(buf[j]) - 48)
        return frame_dlc > 255, can_id, nid, flags, frame_dlc, 0
    nhex = e2 - r
    if nhex % 2 != 0 or nhex > 128:
        return True, can_id, nid, flags, 0, 0
    nbytes = nhex // 2
    for j in range(nbytes):
        hi = hexv[buf[r + 2 * j]]
        lo = hexv[buf[r + 2 * j + 1]]
        if hi < 0 or lo < 0:
            return True, can_id, nid, flags, 0, 0
        scratch[j] = hi * 16 + lo
    return False, can_id, nid, flags, nbytes, nbytes


@njit(cache=True, inline=True)
def _token_stamp(buf, s0, e0):
    """The timestamp token ``(<digits>.<digits>)``, signed: (ok, t); not ok: python's float() parses it."""
    if not (e0 - s0 >= 3 and buf[s0] == 40 and buf[e0 - 1] == 41):
        return False, np.nan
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
                return False, np.nan
        elif c == 46 and not seen_dot:
            seen_dot = True
        else:
            return False, np.nan
        j += 1
    if nd == 0 or nfrac > 22:
        return False, np.nan
    t = float(mant) / _POW10[nfrac]
    if t >= MAX_TIMESTAMP_S:
        return False, np.nan  # python's float() then reads it, and the reader reports it
    return True, -t if neg else t


# ----------------------------------------------------------------------------------------------------------
# The reader around the kernel


class _Channels:
    """Maps the kernel's channel-name entries to channel codes (python-can values, deduplicated)."""

    def __init__(self, work: _Work) -> None:
        self.work = work
        self.n_ch = 1  # entry 0: no channel (error frames)
        self.entry_code = np.full(_LOG_MAX_CHANNELS + 1, -1, np.int16)
        self.index: dict[ChannelValue, int] = {}
        self.table: list[ChannelValue] = []

    def code(self, value: ChannelValue) -> int:
        return code_for(self.index, self.table, value)

    def map_rows(self, chan: NDArray[np.int16], n_ch: int) -> None:
        """Replace kernel entries by channel codes in place (rows written by one kernel call)."""
        for e in range(self.n_ch, n_ch):
            name = bytes(self.work.ch_bytes[e, : self.work.ch_len[e]]).decode("ascii")
            # python-can: a channel of digits only is an int, anything else the name itself
            self.entry_code[e] = self.code(int(name) if name.isdigit() else name)
        self.n_ch = n_ch
        if len(chan) == 0:
            return
        if self.entry_code[0] < 0 and (chan == 0).any():
            self.entry_code[0] = self.code(None)
        chan[:] = self.entry_code[chan]


def _line_with_python_can(raw: bytes) -> list[can.Message]:
    """Parse one line exactly as python-can's CanutilsLogReader does (for lines our kernel leaves)."""
    reader = CanutilsLogReader(io.StringIO(raw.decode("utf-8") + "\n"))
    return list(reader)


class _Reader:
    """One pass over a candump log: the block buffer, the kernel's tables and the chunk in progress.

    ``damage`` (tolerant read) collects the damaged lines, which are skipped; ``drop`` lists rows
    of the chunk in progress found damaged after the kernel wrote them (a bad timestamp token).
    """

    def __init__(self, path: str | os.PathLike[str], chunk_frames: int, damage: Damage | None) -> None:
        self.path = path
        self.chunk_frames = chunk_frames
        self.damage = damage
        self.drop: list[int] = []
        self.stopped = False
        self.work = _Work.new()
        self.channels = _Channels(self.work)
        self.arrays = ChunkArrays.for_chunk(chunk_frames)
        self.buf = np.empty(_LOG_BLOCK + 1, np.uint8)  # + room for the sentinel newline
        self.fill = self.pos = 0
        self.line_no = 1
        self.at_eof = False

    def error(self, line_no: int, message: str) -> LogFormatError:
        return LogFormatError(self.path, line_no, message, "line")

    def damaged(
        self, error: LogFormatError, *, upto: int | None = None, ends_read: bool = False
    ) -> Iterator[FrameChunk]:
        """Strict: yield the frames before the damage (the first ``upto`` rows), then raise.
        Tolerant: record it and read on (or stop, with ``ends_read``)."""
        if self.damage is None:
            yield from self.flush(upto)
            raise error
        self.damage.add(error, ends_read=ends_read)
        self.stopped = ends_read

    def flush(self, upto: int | None = None) -> Iterator[FrameChunk]:
        """Yield the chunk in progress (its first ``upto`` rows), without the dropped rows."""
        n = self.arrays.out if upto is None else upto
        for chunk in flush(self.arrays, self.channels.table, upto=n):
            yield chunk.without([r for r in self.drop if r < n])
        self.drop = []

    def read_block(self, f: io.RawIOBase) -> Iterator[FrameChunk]:
        """Keep the incomplete last line and fill the rest of the buffer from the file."""
        if self.pos:
            self.buf[: self.fill - self.pos] = self.buf[self.pos : self.fill]
            self.fill -= self.pos
            self.pos = 0
        if self.fill == _LOG_BLOCK:
            error = self.error(self.line_no, f"line longer than {_LOG_BLOCK} bytes: not a candump -L log")
            yield from self.damaged(error, ends_read=True)
            return
        nread = f.readinto(self.buf[self.fill : _LOG_BLOCK].data)
        if not nread:
            self.at_eof = True
        self.fill += nread or 0

    def parse(self) -> tuple[int, int, int]:
        """Run the kernel once over the buffer; returns (status, a, b) as the kernel does."""
        self.buf[self.fill] = 10  # the kernel's sentinel
        first = self.arrays.out
        self.pos, self.line_no, n_ch, n_fix, status, a, b = _parse_candump(
            self.buf, self.fill, self.pos, self.at_eof, self.line_no, self.channels.n_ch,
            self.arrays.rows, self.work,
        )  # fmt: skip
        self.channels.map_rows(self.arrays.rows.chan[first : self.arrays.out], n_ch)
        self.n_fix = n_fix
        return status, a, b

    def fix_timestamps(self) -> Iterator[FrameChunk]:
        """Timestamps the kernel did not take: python-can's float(token[1:-1]), exactly.

        A token float() refuses, and a non-finite or absurd value it accepts (``nan``, ``inf``,
        400 digits), is damage: strict, the read ends before that frame; tolerant, it is dropped.
        """
        w, ts = self.work, self.arrays.rows.ts
        for k in range(self.n_fix):
            s, e = int(w.fix_start[k]), int(w.fix_end[k])
            row = int(w.fix_row[k])
            try:
                t = float(bytes(self.buf[s + 1 : e - 1]))
            except ValueError:
                t = math.nan
            if not abs(t) < MAX_TIMESTAMP_S:
                error = self.error(int(w.fix_line[k]), f"bad timestamp {quote(bytes(self.buf[s:e]), 40)}")
                self.drop.append(row)
                yield from self.damaged(error, upto=row)
            else:
                ts[row] = t

    def slow_line(self, raw: bytes) -> Iterator[FrameChunk]:
        """Hand one line to python-can; a line python-can refuses (or dates absurdly) is damage."""
        try:
            messages = _line_with_python_can(raw)
            for msg in messages:
                if not abs(msg.timestamp) < MAX_TIMESTAMP_S:
                    raise ValueError(f"bad timestamp {msg.timestamp!r}")
        except Exception as exc:  # whatever python-can raises on this line is a format error
            why = f"{type(exc).__name__}: {exc}" if not isinstance(exc, ValueError) else str(exc)
            message = f"cannot parse {quote(raw)}: {shorten(why, 80)}"
            yield from self.damaged(self.error(self.line_no - 1, message))
            return
        for msg in messages:
            self.arrays.put_message(msg, self.channels.code(channel_of(msg)))
        if self.arrays.full:
            yield from self.next_chunk()

    def next_chunk(self) -> Iterator[FrameChunk]:
        yield from self.flush()
        self.arrays = ChunkArrays.for_chunk(self.chunk_frames)


def iter_candump(
    path: str | os.PathLike[str], chunk_frames: int, damage: Damage | None = None
) -> Iterator[FrameChunk]:
    """Stream a candump ``-L`` log as chunks of at most ``chunk_frames`` frames.

    With ``damage`` given, a damaged line (one neither the kernel nor python-can parses, a bad or
    absurd timestamp) is recorded there and skipped, and the read goes on; a line longer than the
    block or a last line with no line end is recorded and ends the read.

    Raises:
        LogFormatError: strict (``damage`` None): at the first damage, after every frame before it
            was yielded.
        OSError: the file cannot be read.
    """
    r = _Reader(path, chunk_frames, damage)
    need_read = True
    with open(path, "rb", buffering=0) as f:
        while True:
            if need_read and not r.at_eof:
                yield from r.read_block(f)
                if r.stopped:
                    yield from r.flush()
                    return
            need_read = False
            status, a, b = r.parse()
            yield from r.fix_timestamps()
            if status == NEED_MORE:
                if r.at_eof:
                    yield from r.flush()
                    return
                need_read = True
            elif status == FULL:
                yield from r.next_chunk()
            elif status == WIDE_FULL:
                r.arrays.grow_wide()
            elif status == _SLOW_LINE:
                yield from r.slow_line(bytes(r.buf[a:b]))
            elif status == _TRUNCATED:
                shown = quote(bytes(r.buf[a : min(b, a + 80)]))
                error = r.error(r.line_no, f"file ends inside line {shown} (truncated?)")
                yield from r.damaged(error, ends_read=True)
                yield from r.flush()
                return
            # _FIX_FULL: just call again
