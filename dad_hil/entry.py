"""The console script's entry: as little as possible runs before Ctrl-C is handled.

``dad-hil`` imports this module, not :mod:`dad_hil.cli`: a Ctrl-C while the command line
module and its imports load (the first tens of milliseconds) is then caught here and ends the
process with the signal's exit code (130) instead of a ``KeyboardInterrupt`` traceback; SIGTERM
likewise (143, :mod:`dad_hil.signals`). From then on :func:`dad_hil.cli.main` handles both.
"""

from __future__ import annotations

import sys
from typing import NoReturn

__all__ = ["EXIT_INTERRUPTED", "EXIT_TERMINATED", "run"]

EXIT_INTERRUPTED = 130
"""128 + SIGINT, the shell's convention for a process ended by Ctrl-C."""


EXIT_TERMINATED = 143
"""128 + SIGTERM."""


def run() -> NoReturn:
    """Console-script shim: SIGTERM as an exception, import the CLI, run it, exit with its code."""
    try:
        from dad_hil.signals import Terminated, terminate_as_exception
    except KeyboardInterrupt:
        _stopped("interrupted", EXIT_INTERRUPTED)
    try:
        terminate_as_exception()
        from dad_hil.cli import main
    except KeyboardInterrupt:
        _stopped("interrupted", EXIT_INTERRUPTED)
    except Terminated:
        _stopped("terminated", EXIT_TERMINATED)
    code = main()
    if code in (EXIT_INTERRUPTED, EXIT_TERMINATED):
        # Stopped by a signal, everything is closed (the with-blocks ran). Skip the interpreter's
        # finalisation: a numba compilation interrupted half-way leaves LLVM objects whose
        # destructors can crash at exit (seen as SIGSEGV after "interrupted").
        _hard_exit(code)
    sys.exit(code)


def _stopped(how: str, code: int) -> NoReturn:
    print(f"dad-hil: {how}", file=sys.stderr)
    _hard_exit(code)


def _hard_exit(code: int) -> NoReturn:
    import contextlib
    import os

    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):
            stream.flush()
    os._exit(code)
