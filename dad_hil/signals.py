"""Stopping on SIGINT and SIGTERM: cleanly, with whatever was recorded kept.

Two regimes. Outside a control loop, SIGTERM is turned into an exception (:class:`Terminated`,
installed by the console script through :func:`terminate_as_exception`) so that it unwinds the
program like Ctrl-C's ``KeyboardInterrupt`` does: every ``with`` block closes (a log file is
finished and flushed, a bus shut down) and the CLI ends with one line and exit code 128 + 15.
Python's default would kill the process on the spot. Inside a loop that must stop at a safe
point (zero the currents, disable the drives), :func:`stop_on_signals` records the signals
instead of raising them, and the loop polls the record.
"""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator
from typing import Any

__all__ = ["Terminated", "stop_on_signals", "terminate_as_exception"]


class Terminated(BaseException):
    """SIGTERM, raised where the program was (a BaseException, as KeyboardInterrupt is)."""


def _raise_terminated(_signum: int, _frame: Any) -> None:
    raise Terminated


def terminate_as_exception() -> None:
    """From now on SIGTERM raises :class:`Terminated` (the main thread only, as for any handler)."""
    signal.signal(signal.SIGTERM, _raise_terminated)


@contextlib.contextmanager
def stop_on_signals() -> Iterator[list[int]]:
    """SIGINT/SIGTERM are recorded (not raised) so a loop can stop cleanly at a safe point.

    Yields the list the received signal numbers are appended to; the old handlers come back
    at exit.
    """
    got: list[int] = []

    def handler(signum: int, _frame: Any) -> None:
        got.append(signum)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield got
    finally:
        for s, h in old.items():
            signal.signal(s, h)
