"""python-can's text-format readers (ASC, TRC, CSV) behind a line checker.

python-can skips lines it does not understand in ASC and TRC without a word, and decodes a last line
cut short as if it were whole. Here a line that is not part of the format (a regular expression of
what python-can reads or deliberately skips), a line python-can's reader warns about, a frame with a
non-finite or absurd timestamp, or a last line cut short is damage, named by its line: a strict read
ends there with a `~dad_hil.logs.chunk.LogFormatError` (after every frame before it was yielded); a
tolerant one (a `~dad_hil.logs.chunk.Damage` given) records it, skips the line and reads on. A line
python-can's reader raises on ends the read either way (its generator cannot go on). The frames
themselves are python-can's, batched into chunks.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Callable, Iterator
from typing import Final, TextIO

import can

from dad_hil.logs.chunk import (
    MAX_TIMESTAMP_S,
    Damage,
    FrameChunk,
    LogFormatError,
    frames_from_messages,
    messages_until_failure,
    quote,
)

__all__ = ["iter_asc", "iter_csv", "iter_trc"]


# ASC lines python-can reads or deliberately skips: header, comments, trigger blocks, and every
# event line (they start with a timestamp). Anything else is not ASC.
_ASC_LINE: Final = re.compile(
    r"(?:$|//|date\s|base\s|(?:no\s+)?internal\s+events\s+logged|begin\s+triggerblock"
    r"|end\s+triggerblock|\d+(?:\.\d*)?(?:\s|$))",
    re.IGNORECASE,
)
# TRC: header/comment lines start with ';'; data lines with the message number then the time offset.
_TRC_LINE: Final = re.compile(r"(?:$|;|\d+\)?\s+-?\d+(?:\.\d*)?\s+\S)")


def _asc_problem(line: str) -> str | None:
    return None if _ASC_LINE.match(line.strip()) else "not an ASC line"


def _trc_problem(line: str) -> str | None:
    return None if _TRC_LINE.match(line.strip()) else "not a TRC line"


_TEXT_READERS: Final[
    dict[str, tuple[type[can.io.generic.MessageReader], Callable[[str], str | None] | None]]
] = {
    ".asc": (can.ASCReader, _asc_problem),
    ".trc": (can.TRCReader, _trc_problem),
    ".csv": (can.CSVReader, None),
}


class _CheckedLines:
    """A text file's lines for a python-can reader, checked one by one.

    python-can's readers iterate ``self.file``. Strict (``damage`` None), this iterator ends early
    at a bad or cut line and keeps the error, so the reader yields exactly the frames before the
    damage. Tolerant, a bad line is recorded in ``damage`` and withheld from python-can, which
    reads on at the next line.
    """

    def __init__(
        self, f: TextIO, path: str, check: Callable[[str], str | None] | None, damage: Damage | None
    ) -> None:
        self._f = f
        self._path = path
        self._check = check
        self.damage = damage
        self.line_no = 0
        self.error: LogFormatError | None = None

    def __iter__(self) -> _CheckedLines:
        return self

    def __next__(self) -> str:
        while self.error is None:
            line = self._f.readline()
            if not line:
                break
            self.line_no += 1
            if not line.endswith("\n"):
                if line.strip():
                    self.fail(f"file ends inside the line {quote(line)} (truncated?)", ends_read=True)
                    break
                return line
            problem = self._check(line) if self._check is not None else None
            if problem is None:
                return line
            self.fail(f"{problem}: {quote(line)}")  # strict: the loop ends; tolerant: next line
        raise StopIteration

    def fail(self, message: str, line_no: int | None = None, *, ends_read: bool = False) -> None:
        """Record a problem at the current line (unless given): strict, the first one, and the
        lines stop; tolerant, every one, in ``damage``."""
        error = LogFormatError(self._path, self.line_no if line_no is None else line_no, message, "line")
        if self.damage is not None:
            self.damage.add(error, ends_read=ends_read)
        elif self.error is None:
            self.error = error

    @property
    def closed(self) -> bool:
        return self._f.closed

    def close(self) -> None:
        self._f.close()


class _WarningCatcher(logging.Handler):
    """python-can's TRC reader only logs a line it cannot parse; turn that into an error at the line."""

    def __init__(self, lines: _CheckedLines) -> None:
        super().__init__(logging.WARNING)
        self.lines = lines

    def emit(self, record: logging.LogRecord) -> None:
        if "failed to parse" in record.getMessage().lower():
            self.lines.fail(f"python-can cannot parse the line: {record.getMessage()}")


def _iter_text(path: str, suffix: str, chunk_frames: int, damage: Damage | None) -> Iterator[FrameChunk]:
    reader_cls, check = _TEXT_READERS[suffix]
    f = open(path, encoding="utf-8", errors="replace")  # noqa: SIM115 (closed by the reader's stop())
    lines = _CheckedLines(f, path, check, damage)
    catcher = _WarningCatcher(lines)
    py_logger = logging.getLogger(reader_cls.__module__)
    py_logger.addHandler(catcher)
    batch: list[can.Message] = []
    try:
        reader = reader_cls(lines)  # type: ignore[arg-type]
        failed: list[Exception] = []
        for msg in messages_until_failure(reader, failed):
            if lines.error is not None:
                break  # the warning came from this line: its frame (if any) is not trusted
            if not abs(msg.timestamp) < MAX_TIMESTAMP_S:
                lines.fail(f"bad timestamp {msg.timestamp!r}")
                continue  # strict: the loop ends at the check above
            batch.append(msg)
            if len(batch) == chunk_frames:
                yield frames_from_messages(batch)
                batch = []
        for cause in failed:
            why = f"{type(cause).__name__}: {cause}"
            lines.fail(f"python-can's {reader_cls.__name__} cannot parse it: {why}", ends_read=True)
    finally:
        py_logger.removeHandler(catcher)
        lines.close()
    if batch:
        yield frames_from_messages(batch)
    if lines.error is not None:
        raise lines.error


def iter_asc(
    path: str | os.PathLike[str], chunk_frames: int, damage: Damage | None = None
) -> Iterator[FrameChunk]:
    """Stream a Vector ASC log through python-can's `ASCReader`, refusing lines that are not ASC."""
    return _iter_text(os.fspath(path), ".asc", chunk_frames, damage)


def iter_trc(
    path: str | os.PathLike[str], chunk_frames: int, damage: Damage | None = None
) -> Iterator[FrameChunk]:
    """Stream a PEAK TRC log through python-can's `TRCReader`, refusing lines that are not TRC."""
    return _iter_text(os.fspath(path), ".trc", chunk_frames, damage)


def iter_csv(
    path: str | os.PathLike[str], chunk_frames: int, damage: Damage | None = None
) -> Iterator[FrameChunk]:
    """Stream a python-can CSV log through its `CSVReader` (lines it fails on, or cut, are errors)."""
    return _iter_text(os.fspath(path), ".csv", chunk_frames, damage)
