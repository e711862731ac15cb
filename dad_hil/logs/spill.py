"""Disk-backed per-cycle arrays for log analysis, so a log longer than RAM can be analysed.

A 24 h log at 1 kHz has 86 M control cycles; its rebuilt rows and the float series the metrics
read are 20+ GB. :class:`SpillDir` keeps them in files of a private temporary directory,
mapped with ``np.memmap``: the pages live in the OS page cache, which the kernel writes back and
evicts under memory pressure, so the process's own (anonymous) memory stays bounded by the
blocks being worked on.

Clean-up cannot be forgotten: a file is unlinked as soon as it is mapped (on POSIX a mapping
keeps an unlinked file's data alive until the array is garbage-collected, then the kernel frees
it -- even when the process is killed), and :meth:`SpillDir.close` removes the directory and
whatever a failed run left in it. The directory is under ``$DAD_HIL_SPILL_DIR`` when set, else
the system temporary directory: point it at a disk, not a RAM-backed tmpfs, for huge logs.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from types import TracebackType
from typing import IO, Any, Final

import numpy as np
from numpy.typing import DTypeLike, NDArray

__all__ = ["SPILL_DIR_ENV", "ColumnFile", "SpillDir"]

SPILL_DIR_ENV: Final = "DAD_HIL_SPILL_DIR"
"""Environment variable naming where the temporary directory is made (default: the system's)."""


class ColumnFile:
    """One column growing block by block on disk; :meth:`array` maps the whole of it read-only."""

    def __init__(self, path: str, dtype: np.dtype[Any], tail: tuple[int, ...]) -> None:
        self.path = path
        self.dtype = dtype
        self.tail = tail
        self.rows = 0
        self._f: IO[bytes] | None = open(path, "wb")  # noqa: SIM115 (closed by array() or SpillDir.close)

    def append(self, block: NDArray[Any]) -> None:
        if self._f is None:
            raise ValueError(f"{self.path}: column already mapped")
        np.ascontiguousarray(block, dtype=self.dtype).tofile(self._f)
        self.rows += len(block)

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def array(self) -> NDArray[Any]:
        """The column as a read-only memmap (an empty array when no row was written); unlinks the file."""
        self.close()
        shape = (self.rows, *self.tail)
        if self.rows == 0:
            out: NDArray[Any] = np.zeros(shape, self.dtype)
        else:
            out = np.memmap(self.path, dtype=self.dtype, mode="r", shape=shape)
        with contextlib.suppress(OSError):  # a platform that cannot unlink a mapped file: close() does it
            os.unlink(self.path)
        return out


class SpillDir:
    """A private temporary directory of memmapped arrays (a context manager: removed on exit)."""

    def __init__(self, parent: str | os.PathLike[str] | None = None) -> None:
        where = parent if parent is not None else os.environ.get(SPILL_DIR_ENV) or None
        self.path = tempfile.mkdtemp(prefix="dad-hil-spill-", dir=where)
        self._columns: list[ColumnFile] = []
        self._n = 0

    def _name(self, name: str) -> str:
        self._n += 1
        return os.path.join(self.path, f"{self._n:04d}-{name}.bin")

    def column(self, name: str, dtype: DTypeLike, tail: tuple[int, ...] = ()) -> ColumnFile:
        """A new column file to append blocks of rows (each of shape ``(rows, *tail)``) to."""
        col = ColumnFile(self._name(name), np.dtype(dtype), tail)
        self._columns.append(col)
        return col

    def array(self, name: str, shape: tuple[int, ...], dtype: DTypeLike = np.float64) -> NDArray[Any]:
        """A new zero-filled writable memmap of ``shape`` (already unlinked; freed with the array)."""
        if shape[0] == 0:
            return np.zeros(shape, dtype)
        path = self._name(name)
        out: NDArray[Any] = np.memmap(path, dtype=dtype, mode="w+", shape=shape)
        with contextlib.suppress(OSError):
            os.unlink(path)
        return out

    def close(self) -> None:
        """Close every column still open and remove the directory (arrays already mapped stay valid)."""
        for col in self._columns:
            col.close()
        self._columns.clear()
        shutil.rmtree(self.path, ignore_errors=True)

    def __enter__(self) -> SpillDir:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
