"""Reading any CAN log into `FrameChunk` objects: one table of readers by file suffix.

`read_chunks(path)` and `iter_chunks(path)` stream a log as a sequence of `FrameChunk` objects, each
holding at most ``chunk_frames`` frames as parallel numpy arrays, so that the analysis can decode
signals per arbitration id with numpy instead of one python-can `Message` at a time (docs/design.md §7).

The reader is chosen by the file suffix (case-insensitive) in one table, `READERS`, as python-can's
``can.io.player.MESSAGE_READERS`` does; `reader_for` is the one lookup:

* ``.log`` (candump ``-L``): our own numba line parser, :mod:`dad_hil.logs.candump`;
* ``.blf`` (Vector BLF): our own numba object parser over the inflated containers, :mod:`dad_hil.logs.blf`;
* ``.asc .trc .csv``: python-can's readers behind a line checker, :mod:`dad_hil.logs.text` (used by
  `read_chunks`; `iter_chunks` gives python-can's readers unchecked, as python-can reads them);
* anything else ``can.LogReader`` supports (``.mf4 .db``, ``*.gz`` ...): python-can's own reader, whose
  messages are batched into chunks. python-can stays the reference for all formats.

The two fast readers agree frame for frame with ``can.LogReader`` on every file python-can reads
(tests/test_log_frames.py checks this on files written by python-can's writers); their deliberate
differences, all on damaged files, are in their modules' docstrings, as are the frames python-can could
only represent with more than 64 data bytes or a DLC above 255 (errors here).

Errors: a truncated or corrupt file raises `LogFormatError` **after** every complete frame before the
damage has been yielded, so a caller iterating ``for chunk in iter_chunks(path)`` keeps everything
decoded up to the damage (the chunk in progress is yielded short, then the error is raised). Memory is
bounded by the chunk size plus a few MiB of read buffers, whatever the file size. A suffix that is no
log format python-can reads is one `LogError`, whichever entry point is used.
"""

from __future__ import annotations

import gc
import os
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Final, Literal

import can
from can.io.player import MESSAGE_READERS

from dad_hil.errors import LogError
from dad_hil.logs.blf import FILE_HEADER, OBJECT_COUNT_FIELD, iter_blf
from dad_hil.logs.candump import iter_candump
from dad_hil.logs.chunk import (
    DEFAULT_CHUNK_FRAMES,
    MAX_TIMESTAMP_S,
    ChannelValue,
    ChunkArrays,
    Damage,
    FrameChunk,
    LogFormatError,
    assemble,
    channel_of,
    code_for,
    frames_from_messages,
    messages_until_failure,
)
from dad_hil.logs.text import iter_asc, iter_csv, iter_trc

__all__ = [
    "DEFAULT_CHUNK_FRAMES",
    "READERS",
    "ChunkReader",
    "FormatReader",
    "FrameChunk",
    "LogFormatError",
    "estimate_frames",
    "frames_from_messages",
    "iter_chunks",
    "read_chunks",
    "reader_for",
]

ChunkReader = Callable[[str | os.PathLike[str], int, Damage | None], Iterator[FrameChunk]]
"""A reader: ``reader(path, chunk_frames, damage)`` streams the file's frames as chunks.

``damage`` None: strict, the first damage raises `LogFormatError` after the frames before it.
A `Damage`: damaged units are recorded there and skipped where the format allows it."""

_FALLBACK_BYTES_PER_FRAME: Final = 40


def _estimate_by_lines(head: bytes, size: int) -> int:
    """Frames in a file of one frame a line, from the line count of its first bytes (0: no idea)."""
    lines = head.count(b"\n")
    return max(1, round(size * lines / len(head))) if lines else 0


def _estimate_blf(head: bytes, size: int) -> int:
    """The object count python-can's writer puts in the BLF file header (0 if absent)."""
    if len(head) >= FILE_HEADER.size and head[:4] == b"LOGG":
        return int(FILE_HEADER.unpack_from(head)[OBJECT_COUNT_FIELD])
    return 0


@dataclass(frozen=True)
class FormatReader:
    """How dad-hil reads one suffix.

    Attributes:
        read: the reader.
        kind: ``"parser"`` -- our own parser of the bytes, used by every entry point unless
            ``fast=False``; ``"checked"`` -- python-can's reader behind line checks, used by
            `read_chunks` (`iter_chunks` reads these formats with python-can's reader unchecked).
        estimate: ``estimate(first bytes, file size)``: frames in the file, roughly (0: no idea).
    """

    read: ChunkReader
    kind: Literal["parser", "checked"]
    estimate: Callable[[bytes, int], int]


READERS: Final[dict[str, FormatReader]] = {
    ".log": FormatReader(iter_candump, "parser", _estimate_by_lines),
    ".blf": FormatReader(iter_blf, "parser", _estimate_blf),
    ".asc": FormatReader(iter_asc, "checked", _estimate_by_lines),
    ".trc": FormatReader(iter_trc, "checked", _estimate_by_lines),
    ".csv": FormatReader(iter_csv, "checked", _estimate_by_lines),
}
"""Our readers by (lower-case) suffix; every other suffix python-can reads goes to python-can's reader."""


def reader_for(path: str | os.PathLike[str], *, fast: bool = True, checked: bool = True) -> ChunkReader:
    """The reader for a log file, by its suffix (case-insensitive).

    Args:
        path: the log (``<name>.<format>.gz`` is a compressed log python-can reads).
        fast: False: python-can's reader for every suffix (for comparison, or as an escape hatch).
        checked: False: python-can's readers unchecked for the text formats too.

    Raises:
        LogError: the suffix is no log format python-can reads.
    """
    p = os.fspath(path)
    suffixes = [s.lower() for s in Path(p).suffixes]
    suffix = suffixes[-1] if suffixes else ""
    # python-can reads compressed logs as <name>.<format>.gz
    fmt = suffixes[-2] if suffix == ".gz" and len(suffixes) > 1 else suffix
    if fmt not in MESSAGE_READERS:
        known = " ".join(sorted(MESSAGE_READERS))
        raise LogError(
            f"{p}: no log format for the suffix {''.join(suffixes[-2:]) or '(none)'!r} (python-can reads {known})"
        )
    entry = READERS.get(suffix)
    if entry is not None and fast and (entry.kind == "parser" or checked):
        return entry.read
    return _iter_python_can


def iter_chunks(
    path: str | os.PathLike[str],
    chunk_frames: int = DEFAULT_CHUNK_FRAMES,
    *,
    fast: bool = True,
    damage: Damage | None = None,
) -> Iterator[FrameChunk]:
    """Stream the frames of a CAN log as `FrameChunk` objects of at most ``chunk_frames`` frames each.

    Args:
        path: the log; its suffix selects the reader (``.log`` and ``.blf``: our fast readers; any other
            suffix ``can.LogReader`` knows: python-can's reader, batched).
        chunk_frames: frames per chunk (the last chunk, and a chunk cut short by damage, have fewer).
            Memory is proportional to it: a chunk takes about 32 bytes a frame (about 100 if it holds
            CAN FD frames of more than 8 bytes), plus ~6 MiB of read buffers, whatever the file size.
        fast: False forces python-can's reader for every suffix (for comparison, or as an escape hatch).
        damage: None reads strictly (the first damage raises); a `Damage` collects the damage and the
            read goes on past it where the format allows (see `Damage`).

    Yields:
        Chunks in file order; no chunk is empty; an empty file yields nothing.

    Raises:
        LogFormatError: strict only: the file is truncated or corrupt — raised only after every complete
            frame before the damage has been yielded. Reading stops at the first damage.
        LogError: the suffix is not a format python-can can read (a ValueError).
        OSError: the file cannot be opened or read.
    """
    if chunk_frames < 1:
        raise ValueError(f"chunk_frames must be >= 1, not {chunk_frames}")
    return reader_for(path, fast=fast, checked=False)(path, chunk_frames, damage)


def read_chunks(
    path: str | os.PathLike[str], chunk_frames: int = DEFAULT_CHUNK_FRAMES, damage: Damage | None = None
) -> Iterator[FrameChunk]:
    """Stream a log of any python-can format (by suffix) as `FrameChunk` objects, text formats checked.

    ``damage``: as for `iter_chunks` (None: strict).

    Raises:
        LogFormatError: strict only: truncated or corrupt file, after every frame before the damage.
        LogError: the file cannot be opened or its suffix is no log format python-can reads.
    """
    p = os.fspath(path)
    if os.path.isdir(p):
        raise LogError(f"{p}: is a folder; name the log files in it (e.g. {os.path.join(p, '*.blf')})")
    if not os.path.isfile(p):
        raise LogError(f"{p}: no such log file")
    return reader_for(p)(p, chunk_frames, damage)


def estimate_frames(path: str | os.PathLike[str], sample_bytes: int = 1 << 20) -> int:
    """A quick estimate of the frames in a log (for a progress bar; never exact, never 0).

    Reads at most ``sample_bytes`` of the file.
    """
    p = os.fspath(path)
    size = os.path.getsize(p)
    try:
        with open(p, "rb") as f:
            head = f.read(sample_bytes)
    except OSError:
        return 1
    entry = READERS.get(os.path.splitext(p)[1].lower())
    estimate = entry.estimate(head, size) if entry is not None and head else 0
    return estimate if estimate > 0 else max(1, size // _FALLBACK_BYTES_PER_FRAME)


# ----------------------------------------------------------------------------------------------------------
# python-can's readers, batched: every format without a reader of ours


def _release_quietly(exc: BaseException) -> None:
    """Free the reader a failed open left half-built, with its destructor's errors silenced.

    asammdf's ``MDF4.__del__`` raises ``AttributeError`` on an object whose ``__init__`` failed
    (a truncated ``.mf4``), which Python prints as an "Exception ignored" traceback when the
    object is collected -- after our one-line error. The exception's frames are what keep the
    object alive, so they are dropped and the object collected here, where that noise is known
    to be about a file already reported as damaged.
    """
    hook = sys.unraisablehook
    sys.unraisablehook = lambda _info: None
    try:
        for e in (exc, exc.__context__, exc.__cause__):
            if e is not None:
                e.__traceback__ = None
        gc.collect()
    finally:
        sys.unraisablehook = hook


def _iter_python_can(
    path: str | os.PathLike[str], chunk_frames: int, damage: Damage | None = None
) -> Iterator[FrameChunk]:
    """python-can's reader for ``path``, batched. It cannot resynchronise, so any damage ends the
    read (recorded in ``damage``, or raised when strict); a frame with a non-finite or absurd
    timestamp is skipped as damage (a tolerant read goes on after it)."""
    if os.path.getsize(path) == 0:
        return  # python-can's readers disagree on empty files (some raise); an empty log has no frames
    try:
        reader = can.LogReader(path)
    except Exception as exc:  # some readers (MF4 via asammdf) parse the whole header on open
        if isinstance(exc, ValueError) and "unknown log format" in str(exc):
            raise  # an unsupported suffix, reported as such by the caller
        why = str(exc) if isinstance(exc, ValueError) else f"{type(exc).__name__}: {exc}"
        _release_quietly(exc)
        error = LogFormatError(path, 0, f"python-can cannot open it: {why}", unit="frame")
        if damage is None:
            raise error from None
        damage.add(error, ends_read=True)
        return
    index: dict[ChannelValue, int] = {}
    table: list[ChannelValue] = []
    arrays = ChunkArrays.for_chunk(chunk_frames)
    total = 0
    failed: list[Exception] = []
    try:
        # ``position``: the frame's 0-based index in the file (damaged frames counted too).
        for position, msg in enumerate(messages_until_failure(reader, failed)):
            try:
                if not abs(msg.timestamp) < MAX_TIMESTAMP_S:
                    raise ValueError(f"bad timestamp {msg.timestamp!r}")
                arrays.put_message(msg, code_for(index, table, channel_of(msg)))
            except ValueError as exc:
                error = LogFormatError(path, position, str(exc), unit="frame")
                if damage is None:
                    failed.append(error)
                    break
                damage.add(error)
                continue
            total += 1
            if arrays.out == chunk_frames:
                yield assemble(arrays, arrays.out, tuple(table))
                arrays = ChunkArrays.for_chunk(chunk_frames)
    finally:
        reader.stop()
    if arrays.out:
        yield assemble(arrays, arrays.out, tuple(table))
    for cause in failed:
        if isinstance(cause, LogFormatError):
            raise cause
        error = LogFormatError(
            path,
            total,
            f"python-can's {type(reader).__name__} failed after {total} frames: {type(cause).__name__}: {cause}",
            unit="frame",
        )
        if damage is None:
            raise error from cause
        damage.add(error, ends_read=True)
