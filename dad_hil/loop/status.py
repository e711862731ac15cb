"""The live status line of a run: an observer the caller hands the control loop.

The loop calls its observer's :meth:`~LoopObserver.update` at most every
:attr:`~LoopObserver.interval_s` seconds of loop time (never inside a cycle's timed part: after
the setpoints went out) and :meth:`~LoopObserver.close` once when the cycles end.
:class:`StatusLine` is the one ``dad-hil run`` shows on a terminal: time, angle, error,
commanded currents, the recent lateness p99 and the loop's counters, rewritten in place;
:class:`ProgressLines` the whole line every few seconds it prints when stderr is not a terminal;
:class:`Observers` several as one (with the live view, :mod:`dad_hil.liveview`).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Protocol, TextIO

import numpy as np
import numpy.typing as npt

from dad_hil.series import ERROR, I1_CMD, I2_CMD, LATENESS_S, THETA, T

if TYPE_CHECKING:
    from dad_hil.loop.controller import LoopStats

__all__ = ["RECENT_CYCLES", "LoopObserver", "Observers", "ProgressLines", "StatusLine"]

RECENT_CYCLES = 2000
"""Cycles the status line's lateness p99 covers (2 s at 1 kHz: recent, not the whole run)."""


class LoopObserver(Protocol):
    """What the control loop reports its progress to."""

    interval_s: float
    """Loop seconds between two :meth:`update` calls."""

    def update(self, rec: npt.NDArray[np.float64], k: int, stats: LoopStats) -> None:
        """Cycle ``k`` was recorded in column ``k`` of ``rec`` (rows: :data:`dad_hil.series.LOOP_SIGNALS`)."""

    def close(self) -> None:
        """The cycles are over."""


class StatusLine:
    """A one-line status rewritten in place on ``stream`` (a terminal) every ``interval_s``."""

    def __init__(self, stream: TextIO, interval_s: float = 0.2) -> None:
        self.stream = stream
        self.interval_s = interval_s

    def update(self, rec: npt.NDArray[np.float64], k: int, stats: LoopStats) -> None:
        """Show cycle ``k``: t, θ, e, the commanded currents, recent lateness p99, counters."""
        recent = rec[LATENESS_S, max(0, k + 1 - RECENT_CYCLES) : k + 1]
        recent = recent[~np.isnan(recent)]  # skipped slots have no lateness
        p99 = float(np.percentile(recent, 99)) * 1e3 if len(recent) else 0.0
        self.stream.write(
            f"\rt={rec[T, k]:7.2f}s θ={rec[THETA, k]:+.4f} e={rec[ERROR, k]:+.4f} rad"
            f" i=({rec[I1_CMD, k]:+.3f},{rec[I2_CMD, k]:+.3f}) A"
            f" late p99={p99:.2f} ms overruns={stats.overruns}"
            f" missed={sum(stats.missed_feedback.values())} errfr={stats.error_frames}  "
        )
        self.stream.flush()

    def close(self) -> None:
        """End the line, so what is printed next starts on a line of its own."""
        self.stream.write("\n")
        self.stream.flush()


class ProgressLines:
    """A progress line every ``every_s`` seconds of wall-clock time, for a log or a pipe (not a TTY).

    The loop calls it every :attr:`interval_s` of loop time (lockstep runs faster than real time,
    so the wall clock decides what is printed). Each line is whole: ``run: t=5.00 s, 5000 of 5000
    scheduled cycles executed, 0 slots skipped, lateness p99 0.21 ms, ...``.
    """

    def __init__(self, stream: TextIO, every_s: float = 5.0, interval_s: float = 0.25) -> None:
        self.stream, self.every_s, self.interval_s = stream, every_s, interval_s
        self._next = time.monotonic() + every_s

    def update(self, rec: npt.NDArray[np.float64], k: int, stats: LoopStats) -> None:
        """Print a line for cycle ``k`` when ``every_s`` have passed since the last one."""
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + self.every_s
        recent = rec[LATENESS_S, max(0, k + 1 - RECENT_CYCLES) : k + 1]
        recent = recent[~np.isnan(recent)]
        p99 = float(np.percentile(recent, 99)) * 1e3 if len(recent) else 0.0
        executed = int(np.count_nonzero(~np.isnan(rec[T, : k + 1])))
        self.stream.write(
            f"run: t={rec[T, k]:.2f} s, {executed} of {k + 1} scheduled cycles executed,"
            f" {k + 1 - executed} slots skipped, lateness p99 {p99:.2f} ms (last {RECENT_CYCLES} cycles),"
            f" e={rec[ERROR, k] * 1e3:+.2f} mrad, overruns {stats.overruns},"
            f" missed feedback {sum(stats.missed_feedback.values())}\n"
        )
        self.stream.flush()

    def close(self) -> None:
        """Nothing to end: every line was whole."""


class Observers:
    """Several observers as one (the status line and the live view): each at its own interval.

    The loop calls this one every :attr:`interval_s` (the shortest of theirs); each is passed on
    only when its own interval has passed (on the wall clock, as the loop's own calls are).
    """

    def __init__(self, *observers: LoopObserver) -> None:
        self.observers = observers
        self.interval_s = min(o.interval_s for o in observers)
        self._next = [0.0] * len(observers)

    def update(self, rec: npt.NDArray[np.float64], k: int, stats: LoopStats) -> None:
        """Pass cycle ``k`` on to the observers whose interval has passed."""
        now = time.perf_counter()
        for i, o in enumerate(self.observers):
            if now >= self._next[i]:
                self._next[i] = now + o.interval_s
                o.update(rec, k, stats)

    def close(self) -> None:
        """Close every observer."""
        for o in self.observers:
            o.close()
