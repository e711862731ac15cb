"""The console script's entry: as little as possible runs before Ctrl-C is handled.

``dad-hil`` imports this module, not :mod:`dad_hil.cli`: a Ctrl-C while the command line
module and its imports load (the first tens of milliseconds) is then caught here and ends the
process with the signal's exit code (130) instead of a ``KeyboardInterrupt`` traceback. From
then on :func:`dad_hil.cli.main` handles it.
"""

from __future__ import annotations

import sys
from typing import NoReturn

__all__ = ["run"]

EXIT_INTERRUPTED = 130
"""128 + SIGINT, the shell's convention for a process ended by Ctrl-C."""


def run() -> NoReturn:
    """Console-script shim: import the CLI, run it, exit with its code."""
    try:
        from dad_hil.cli import main
    except KeyboardInterrupt:
        print("dad-hil: interrupted", file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)
    sys.exit(main())
