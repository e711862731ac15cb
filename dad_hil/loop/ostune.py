"""The optional OS switches of a real-time run, as one context manager the caller enters.

``realtime.sched_fifo_priority`` (SCHED_FIFO), ``realtime.cpu`` (CPU pinning) and
``realtime.gc_freeze`` (no garbage collection during the run) are process-wide: they belong to
whoever runs the loop, not to the loop itself, so :class:`~dad_hil.loop.controller.Controller`
never touches them. :func:`os_switches` applies them, yields the warnings of those that could
not be applied (each degrades to a warning: an unprivileged user gets SCHED_FIFO refused and
the run goes on at normal priority), and undoes every one of them on exit.
"""

from __future__ import annotations

import contextlib
import gc
import os
import sys
from collections.abc import Callable, Iterator
from typing import Final

from dad_hil.config import RealtimeConfig

__all__ = ["SHARED_GIL_SWITCH_INTERVAL_S", "os_switches"]

SHARED_GIL_SWITCH_INTERVAL_S: Final = 1e-4
"""Python's thread switch interval while another thread of the process must answer the loop
(the embedded emulator thread): the default 5 ms would hold its answers back for whole cycles."""


@contextlib.contextmanager
def os_switches(rt: RealtimeConfig, *, share_gil: bool = False) -> Iterator[list[str]]:
    """Apply the OS switches of ``rt`` for the ``with`` body; yield the warnings (one line each).

    - ``sched_fifo_priority > 0``: SCHED_FIFO at that priority (refused without CAP_SYS_NICE:
      a warning, and the run goes on under the normal scheduler);
    - ``cpu >= 0``: pin the process to that CPU (a warning when there is no such CPU);
    - ``gc_freeze``: one full collection now, then the collector frozen and disabled -- a
      collection takes tens of ms, longer than the drives' watchdog;
    - ``share_gil``: a short thread switch interval (:data:`SHARED_GIL_SWITCH_INTERVAL_S`).

    On exit the scheduler, the affinity, the collector and the switch interval are as before.
    """
    warnings: list[str] = []
    with contextlib.ExitStack() as undo:
        _sched_fifo(rt.sched_fifo_priority, warnings, undo)
        _pin_cpu(rt.cpu, warnings, undo)
        if rt.gc_freeze:
            gc.collect()
            gc.freeze()
            gc.disable()
            undo.callback(gc.unfreeze)
            undo.callback(gc.enable)
        if share_gil:
            undo.callback(sys.setswitchinterval, sys.getswitchinterval())
            sys.setswitchinterval(SHARED_GIL_SWITCH_INTERVAL_S)
        yield warnings


def _sched_fifo(priority: int, warnings: list[str], undo: contextlib.ExitStack) -> None:
    """SCHED_FIFO at ``priority`` (0: leave the scheduler alone), undone by ``undo``."""
    if priority <= 0:
        return
    try:
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError, AttributeError) as exc:
        warnings.append(f"SCHED_FIFO priority {priority} not applied ({exc}); running normal")
        return
    undo.callback(_suppressed, os.sched_setscheduler, 0, policy, param)


def _pin_cpu(cpu: int, warnings: list[str], undo: contextlib.ExitStack) -> None:
    """Pin the process to ``cpu`` (negative: leave the affinity alone), undone by ``undo``."""
    if cpu < 0:
        return
    try:
        before = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {cpu})
    except (OSError, ValueError, AttributeError) as exc:
        warnings.append(f"CPU pinning to {cpu} not applied ({exc})")
        return
    undo.callback(_suppressed, os.sched_setaffinity, 0, before)


def _suppressed(undo: Callable[..., object], *args: object) -> None:
    """Call ``undo(*args)``; an OS refusing to restore a setting must not mask the run's result."""
    with contextlib.suppress(OSError):
        undo(*args)
