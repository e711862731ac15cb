"""The live status line of a run: an observer the caller hands the control loop.

The loop calls its observer's :meth:`~LoopObserver.update` at most every
:attr:`~LoopObserver.interval_s` seconds of loop time (never inside a cycle's timed part: after
the setpoints went out) and :meth:`~LoopObserver.close` once when the cycles end.
:class:`StatusLine` is the one ``dad-hil run`` shows on a terminal: time, angle, error,
commanded currents, the recent lateness p99 and the loop's counters, rewritten in place.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, TextIO

import numpy as np
import numpy.typing as npt

from dad_hil.series import ERROR, I1_CMD, I2_CMD, LATENESS_S, THETA, T

if TYPE_CHECKING:
    from dad_hil.loop.controller import LoopStats

__all__ = ["RECENT_CYCLES", "LoopObserver", "StatusLine"]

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
