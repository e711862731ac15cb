"""The real-time loop's timing: when a run's timing broke the control, and how it is reported.

- :func:`timing_limits` / :func:`timing_verdict` -- the longest hold between two SYNCs and the
  share of skipped slots the designed law tolerates, and the one-line warning when a run
  exceeded them;
- :func:`schedule_report` -- scheduled vs executed cycles, skipped slots, the longest SYNC
  interval and that verdict, from a run's series;
- :func:`timing_summary` -- the ``timing`` section of a run (percentiles of the per-cycle
  timing series plus the schedule report);
- :class:`StallPattern` -- deliberate stalls before SYNCs (tests and the timing benchmark).

Pure functions of recorded data and configuration: nothing here touches a bus or a clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from dad_hil.config import GainsConfig
from dad_hil.errors import UsageError

__all__ = [
    "MAX_SKIPPED_FRACTION",
    "PHASE_LAG_LIMIT_RAD",
    "POLE_RTOL",
    "StallPattern",
    "TimingLimits",
    "percentiles",
    "schedule_report",
    "timing_limits",
    "timing_summary",
    "timing_verdict",
]

POLE_RTOL = 1e-4
"""Relative tolerance of the interval limit: numpy.roots finds a root of multiplicity m only to
~ε^(1/m) (the default (λ + 5)³ comes out as 5.00001), so a hold of exactly 0.1/p must not count."""
PHASE_LAG_LIMIT_RAD = 0.1
"""Phase lag a hold may add at the error dynamics' fastest pole before timing counts as broken."""
MAX_SKIPPED_FRACTION = 0.05
"""Share of the scheduled slots that may be skipped before timing counts as broken."""


@dataclass(frozen=True)
class TimingLimits:
    """When a run's timing broke the control (see :func:`timing_limits`)."""

    pole_rad_s: float
    """Magnitude of the error dynamics' fastest pole p (rad/s)."""
    max_interval_s: float
    """Longest acceptable hold between two SYNCs: PHASE_LAG_LIMIT_RAD / p."""
    max_skipped_fraction: float = MAX_SKIPPED_FRACTION


def timing_limits(k1: float, k2: float, ki: float) -> TimingLimits:
    """The timing a run must keep for the law to be the law it was designed as.

    The law places the tracking error's dynamics at the roots of λ³ + k2·λ² + k1·λ + ki
    (λ² + k2·λ + k1 with ki = 0); let p be the magnitude of the fastest root (numpy.roots of the
    configured gains: (λ + 5)³ → p = 5 rad/s). While no SYNC comes, the drives hold the last
    setpoint: a hold of Δ seconds is a delay, which adds a phase lag of p·Δ rad at that pole --
    the fastest mode is the first to lose its damping. Timing broke the control when the longest
    hold between two SYNCs exceeds 0.1/p seconds (0.1 rad ≈ 5.7° of lag; 20 ms for the defaults)
    or more than 5 % of the scheduled slots were skipped (then it is no longer a 1/T-rate
    controller, even if each single gap is short). The lead developer's definition; the numbers
    are :data:`PHASE_LAG_LIMIT_RAD` and :data:`MAX_SKIPPED_FRACTION`.
    """
    coeffs = [1.0, k2, k1, ki] if ki != 0.0 else [1.0, k2, k1]
    pole = float(np.max(np.abs(np.roots(coeffs))))
    return TimingLimits(pole_rad_s=pole, max_interval_s=PHASE_LAG_LIMIT_RAD / pole)


def timing_verdict(
    limits: TimingLimits, longest_hold_s: float | None, skipped: int, scheduled: int
) -> str | None:
    """The one-line warning when the timing broke the control (``limits``), else None."""
    why: list[str] = []
    if longest_hold_s is not None and longest_hold_s > limits.max_interval_s * (1.0 + POLE_RTOL):
        why.append(
            f"longest interval between SYNCs {longest_hold_s * 1e3:.1f} ms > {limits.max_interval_s * 1e3:.1f} ms"
            f" ({longest_hold_s * limits.pole_rad_s:.2f} rad of lag at the {limits.pole_rad_s:.3g} rad/s pole)"
        )
    frac = skipped / scheduled if scheduled else 0.0
    if frac > limits.max_skipped_fraction:
        why.append(
            f"{skipped} of {scheduled} slots skipped ({frac * 100:.1f} % > {limits.max_skipped_fraction * 100:g} %)"
        )
    if not why:
        return None
    return "timing broke the control: " + "; ".join(why) + " -- the metrics are not those of the designed law"


class StallPattern:
    """Deliberate controller stalls, for tests and the timing benchmark (not a config key).

    Slot k stalls with ``probability`` for a time uniform in (0, ``max_stall_s``], drawn from a
    hash of (``seed``, k): the same slots stall whatever ran before, in lockstep and in real
    time. A stall happens just before the slot's SYNC. In real time the loop really sleeps that
    long, so the ordinary overrun logic skips the slots that passed; in lockstep (no clock) it
    skips round(stall / T) slots, so the SYNC counter jumps just the same. Skipped slots do not
    stall; with stalls up to 20 ms (10 slots skipped on average) ``probability`` 0.011 skips
    about 10 % of the slots.
    """

    def __init__(self, probability: float, max_stall_s: float, seed: int = 0) -> None:
        if not (0.0 <= probability <= 1.0):
            raise UsageError(f"stall probability must be in [0, 1], got {probability}")
        if not (math.isfinite(max_stall_s) and max_stall_s >= 0.0):
            raise UsageError(f"max stall must be a finite number of seconds >= 0, got {max_stall_s}")
        self.probability = float(probability)
        self.max_stall_s = float(max_stall_s)
        self.seed = int(seed)

    def __repr__(self) -> str:
        return f"StallPattern({self.probability:g}, {self.max_stall_s:g}, seed={self.seed})"

    @staticmethod
    def _unit(seed: int, k: int, stream: int) -> float:
        """A uniform number in [0, 1) from (seed, k, stream): splitmix64 (a few integer ops)."""
        m = 0xFFFFFFFFFFFFFFFF
        z = (seed * 0x9E3779B97F4A7C15 + k * 0xBF58476D1CE4E5B9 + stream * 0x94D049BB133111EB + 1) & m
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & m
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & m
        z ^= z >> 31
        return (z >> 11) * (1.0 / (1 << 53))

    def stall_s(self, k: int) -> float:
        """How long the controller stalls before the SYNC of slot ``k`` (0.0: not at all)."""
        if self.probability <= 0.0 or self.max_stall_s <= 0.0:
            return 0.0
        if self._unit(self.seed, k, 0) >= self.probability:
            return 0.0
        return self.max_stall_s * (1.0 - self._unit(self.seed, k, 1))

    @staticmethod
    def lockstep_slots(stall_s: float, period_s: float) -> int:
        """Slots a lockstep loop skips for a stall: round(stall / T), never a multiple of 256 > 0."""
        n = round(stall_s / period_s)
        if n and n % 256 == 0:
            n += 1  # Δcounter = 0 would read as a repeated SYNC, not a jump
        return n


def percentiles(values: npt.NDArray[np.float64]) -> dict[str, float | None]:
    """p50 / p99 / max of a sample (None when empty)."""
    if len(values) == 0:
        return {"p50": None, "p99": None, "max": None}
    return {
        "p50": float(np.percentile(values, 50)),
        "p99": float(np.percentile(values, 99)),
        "max": float(np.max(values)),
    }


def schedule_report(
    series: dict[str, npt.NDArray[np.float64]],
    *,
    period_s: float,
    lockstep: bool,
    gains: GainsConfig,
    skipped: int,
    scheduled: int,
    executed: int,
    wake_lateness_max_s: float,
) -> dict[str, Any]:
    """Scheduled vs executed cycles, skips, the longest SYNC interval, the timing verdict.

    The longest interval is between consecutive SYNCs actually sent, on the loop's clock
    (``sync_s``), however many slots apart. What the control felt is that interval in real
    time; in lockstep the plant does not follow the wall clock but the counter, so there the
    hold is the largest counter step times the period. ``wake_lateness_max_s`` is the latest
    wake-up after a slot's deadline before any skip (reported in real time only).
    """
    sent = series["sync_s"][~np.isnan(series["sync_s"])]
    intervals = np.diff(sent)
    interval_max = float(intervals.max()) if len(intervals) else None
    steps = np.diff(np.rint(series["t"] / period_s))
    gap_max = int(steps.max()) if len(steps) else None
    hold = (gap_max * period_s if gap_max is not None else None) if lockstep else interval_max
    limits = timing_limits(gains.k1, gains.k2, gains.ki)
    warning = timing_verdict(limits, hold, skipped, scheduled)
    return {
        "scheduled_cycles": scheduled,
        "executed_cycles": executed,
        "skipped_slots": skipped,
        "skipped_fraction": skipped / scheduled if scheduled else 0.0,
        "sync_interval_max_s": interval_max,
        "sync_step_max_cycles": gap_max,
        # How late the loop woke for a slot, before skipping: the stall that caused a skip.
        "wake_lateness_max_s": None if lockstep else wake_lateness_max_s,
        "longest_hold_s": hold,
        "limits": {
            "pole_rad_s": limits.pole_rad_s,
            "max_interval_s": limits.max_interval_s,
            "max_skipped_fraction": limits.max_skipped_fraction,
        },
        "broke_control": warning is not None,
        "warning": warning,
    }


def timing_summary(
    series: dict[str, npt.NDArray[np.float64]], schedule: dict[str, Any], *, period_s: float, lockstep: bool
) -> dict[str, Any]:
    """A run's ``timing`` section: percentiles of the per-cycle timing series and ``schedule``
    (:func:`schedule_report`)."""
    return {
        "lateness_s": percentiles(series["lateness_s"]),
        "compute_s": percentiles(series["compute_s"]),
        "compute_excluding_send_s": percentiles(series["compute_s"] - series["send_s"]),
        "feedback_latency_s": percentiles(
            series["feedback_latency_s"][~np.isnan(series["feedback_latency_s"])]
        ),
        "period_s": period_s,
        "lockstep": lockstep,
        "schedule": schedule,
    }
