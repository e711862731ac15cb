"""The loop's side of the live view: a :class:`~dad_hil.loop.status.LoopObserver` that never blocks.

:class:`LiveFeed` is handed to the control loop like the status line. Every
:attr:`LiveFeed.interval_s` (after a cycle's setpoints went out, outside its timed part) it copies
the record's columns since its last call -- only the rows the page draws, a few kB -- and the
loop's counters into one :class:`Chunk`, and offers it to a bounded :class:`queue.Queue` with
``put_nowait``: when the queue is full (nobody drains it, or the drainer is slow) the chunk is
dropped and counted (:attr:`LiveFeed.dropped`), so the loop never waits for the page. Decimation,
JSON and HTTP are the server thread's (:mod:`dad_hil.liveview.server`).

The feed only reads the record: a run with the live view records what one without it records.
"""

from __future__ import annotations

import queue
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from dad_hil.series import ERROR, I1_CMD, I1_MEAS, I2_CMD, I2_MEAS, LATENESS_S, THETA, R, T

if TYPE_CHECKING:
    from dad_hil.loop.controller import LoopStats

__all__ = ["LIVE_ROWS", "QUEUE_CHUNKS", "Chunk", "LiveFeed"]

LIVE_ROWS: tuple[int, ...] = (T, R, THETA, ERROR, I1_CMD, I2_CMD, I1_MEAS, I2_MEAS, LATENESS_S)
"""The record's rows the page draws, in this order (:data:`dad_hil.series.LOOP_SIGNALS` indices)."""
LIVE_NAMES: tuple[str, ...] = (
    "t",
    "r",
    "theta",
    "error",
    "i1_cmd",
    "i2_cmd",
    "i1_meas",
    "i2_meas",
    "lateness_s",
)
"""The names of :data:`LIVE_ROWS` (the record's own names)."""
QUEUE_CHUNKS = 64
"""Chunks the queue holds (6 s at the default 0.1 s interval) before new ones are dropped."""


@dataclass(frozen=True)
class Chunk:
    """What one observer call hands to the server: the new columns and the counters then."""

    cols: npt.NDArray[np.float64]
    """Rows :data:`LIVE_ROWS` of the cycles since the previous chunk (skipped slots: NaN ``t``)."""
    cycle: int
    """The slot of the last column (0-based)."""
    skipped: int
    overruns: int
    missed: dict[str, int]
    """Missed feedback by drive name, as of this chunk."""
    final: bool = False
    """The cycles are over (no columns)."""


@dataclass
class LiveFeed:
    """The loop observer feeding the live view through a bounded queue (see the module docstring)."""

    interval_s: float = 0.1
    """Seconds between two chunks (the loop's clock; ten updates a second)."""
    chunks: queue.Queue[Chunk] = field(default_factory=lambda: queue.Queue(QUEUE_CHUNKS))
    dropped: int = 0
    """Chunks dropped because the queue was full (the page shows a gap there)."""
    _next: int = 0
    _counts: tuple[int, int, dict[str, int]] = (0, 0, {})
    _rec: npt.NDArray[np.float64] | None = None

    def update(self, rec: npt.NDArray[np.float64], k: int, stats: LoopStats) -> None:
        """Offer cycles ``_next .. k`` of ``rec`` as one chunk; drop it when the queue is full."""
        cols = rec[LIVE_ROWS, self._next : k + 1]  # fancy indexing: a copy, the loop may go on writing rec
        self._next, self._rec = k + 1, rec
        self._counts = (stats.skipped_cycles, stats.overruns, dict(stats.missed_feedback))
        self._offer(Chunk(cols, k, *self._counts))

    def close(self) -> None:
        """The cycles are over: the cycles since the last chunk (the unrun tail is NaN: the server
        drops it), then the end (both dropped too when the queue is full)."""
        if self._rec is not None and self._next < self._rec.shape[1]:
            n = self._rec.shape[1]
            self._offer(Chunk(self._rec[LIVE_ROWS, self._next :], n - 1, *self._counts))
        self._offer(Chunk(np.empty((len(LIVE_ROWS), 0)), self._next - 1, *self._counts, final=True))

    def _offer(self, chunk: Chunk) -> None:
        try:
            self.chunks.put_nowait(chunk)
        except queue.Full:
            self.dropped += 1  # only this thread writes it; the server thread only reads it
