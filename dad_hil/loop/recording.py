"""Recording every CAN frame of a run with python-can's own writers, off the control thread.

The format follows the file suffix, exactly as python-can's ``can.Logger`` chooses it
(``.blf .asc .log .csv .trc .mf4 .db`` ...), so candump, Vector and PCAN tools read our logs.
Frames go through a queue to a writer thread (the control cycle only pays a ``put``), which
flushes the file every ``flush_s`` so that a run killed mid-way (even with SIGKILL) leaves a
log that reads back up to the last flush.
"""

from __future__ import annotations

import contextlib
import queue
import threading
from pathlib import Path
from typing import Any

import can
from can.io.logger import MESSAGE_WRITERS
from can.io.player import MESSAGE_READERS

from dad_hil.errors import DadHilError

__all__ = ["STALL_S", "Recorder", "check_log_path"]

_STOP = object()
STALL_S = 10.0
"""A writer thread that wrote no frame for this long at the end of a run is given up on."""


# python-can writes .txt too (a human-readable printout), but reads no such log back.
_COMPRESSIBLE = (".asc", ".csv", ".log", ".trc")  # text formats python-can writes and reads as .gz


def check_log_path(path: str | Path) -> Path:
    """Refuse a recording ``dad-hil analyze`` could not read back, or one that would overwrite.

    The suffix must be a format python-can both writes and reads (``.blf .asc .log .csv .trc
    .mf4 .db``, or ``.asc.gz`` etc. for the text formats), and the file must not exist: an
    earlier recording is never overwritten. Called before a run starts, so a bad ``--log``
    costs nothing.
    """
    p = Path(path)
    suffixes = [s.lower() for s in p.suffixes]
    fmt = suffixes[-2] if suffixes[-1:] == [".gz"] and len(suffixes) > 1 else "".join(suffixes[-1:])
    readable = sorted(set(MESSAGE_WRITERS) & set(MESSAGE_READERS))
    if fmt not in readable or (suffixes[-1:] == [".gz"] and fmt not in _COMPRESSIBLE):
        raise DadHilError(
            f"{p}: cannot record in {''.join(suffixes[-2:]) or 'a file without a suffix'!r}: "
            f"use one of {' '.join(readable)} (a format analyze reads back)"
        )
    if p.exists():
        raise DadHilError(
            f"{p}: already exists; an earlier recording is not overwritten (choose another --log)"
        )
    return p


class Recorder:
    """Writes frames to ``path`` (which must not exist: :func:`check_log_path`) in the background;
    use as a context manager."""

    def __init__(self, path: str | Path, flush_s: float = 0.2) -> None:
        self.path = check_log_path(path)
        try:
            self._writer: Any = can.Logger(str(self.path))
        except ValueError as exc:  # python-can: unknown suffix
            raise DadHilError(f"{self.path}: cannot record in this format: {exc}") from exc
        except ImportError as exc:  # e.g. .mf4 needs asammdf
            raise DadHilError(f"{self.path}: this log format needs an extra package: {exc}") from exc
        except OSError as exc:
            raise DadHilError(f"{self.path}: cannot create log file: {exc.strerror}") from exc
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._flush_s = flush_s
        self.frames = 0
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._work, name="dad-hil-recorder", daemon=True)
        self._thread.start()

    def __call__(self, msg: can.Message) -> None:
        """Queue one frame (cheap; safe from the control thread)."""
        self._queue.put(msg)

    def _work(self) -> None:
        try:
            while True:
                try:
                    item = self._queue.get(timeout=self._flush_s)
                except queue.Empty:
                    self._flush()
                    continue
                if item is _STOP:
                    break
                self._writer.on_message_received(item)
                self.frames += 1
                if self._queue.empty():
                    self._flush()
        except BaseException as exc:  # reported by close(); the run itself must go on
            self.error = exc

    def _flush(self) -> None:
        # BLF keeps a compressed container in memory; its writer flushes it on request too.
        flush = getattr(self._writer, "flush", None)
        if flush is not None:
            flush()
        file = getattr(self._writer, "file", None)
        if file is not None and hasattr(file, "flush"):
            with contextlib.suppress(ValueError):
                file.flush()

    def close(self) -> None:
        """Write what is queued, finish the file and stop the writer thread.

        Waits for the writer as long as it makes progress: a slow format (python-can's MF4
        writer, ~1 ms a frame on a loaded machine) may need many seconds after a long run, and
        finishing the file under a thread still writing it corrupts it. Only a writer that has
        written nothing for :data:`STALL_S` is given up on (the file is then left unfinished,
        never finished under it).
        """
        self._queue.put(_STOP)
        written = -1
        while self._thread.is_alive() and self.frames != written:
            written = self.frames
            self._thread.join(timeout=STALL_S)
        if self._thread.is_alive():
            raise DadHilError(
                f"{self.path}: recording failed: the writer stalled for {STALL_S:g} s"
                f" after {self.frames} frames; the file is not finished"
            )
        self._writer.stop()
        if self.error is not None:
            raise DadHilError(f"{self.path}: recording failed: {self.error}") from self.error

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
