"""The exception tree of dad-hil: everything a user can cause derives from :class:`DadHilError`.

::

    DadHilError                          raised on purpose; str(err) is one line for the user
     ├── UsageError (ValueError)         a command-line value or a library argument is invalid  (here)
     ├── ConfigError (ValueError)        a config file or value is invalid               (dad_hil.config)
     ├── ProtocolError (ValueError)      a frame with one of our ids is malformed        (dad_hil.wire.protocol)
     │    └── ErrorFrameError            the frame is a CAN error frame, never data      (dad_hil.wire.protocol)
     ├── DbcError (ValueError)           the CAN database does not describe the protocol (dad_hil.wire.protocol)
     ├── BusLoadError (ValueError)       the schedule does not fit the bus's bit rate    (dad_hil.wire.busload)
     ├── BusOpenError                    a CAN bus could not be opened                   (here)
     ├── SafetyStop                      the real-time loop stopped the rig safely       (here)
     └── LogError (ValueError)           a log file is unusable / does not match the DBC (here)
          └── LogFormatError             a log file is truncated or corrupt              (dad_hil.logs.chunk)

A bus that fails during a run (link down, frames refused) is a plain ``DadHilError`` naming the bus.
``ValueError`` is a second base where callers (and the tests) have always caught ``ValueError``,
as python-can's ``CanTimeoutError(CanError, TimeoutError)`` keeps ``TimeoutError``.

The CLI (:mod:`dad_hil.cli`) turns a ``DadHilError`` into ``dad-hil: error: <message>`` and a
non-zero exit (``--debug`` adds the traceback). Any other exception reaching it is a bug in
dad-hil and is reported as ``dad-hil: internal error: ...``. So: raise a ``DadHilError`` subclass
wherever a user's input (the command line, a config, a log file, the bus) can be wrong, and let
plain ``ValueError``/``TypeError``/... mean "dad-hil called itself wrongly".

This module imports only :mod:`contextlib`: the CLI imports it at start-up.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

__all__ = ["BusOpenError", "DadHilError", "LogError", "SafetyStop", "UsageError", "writing"]


class DadHilError(Exception):
    """Base class of errors dad-hil raises on purpose; ``str(err)`` is one line for the user."""


class UsageError(DadHilError, ValueError):
    """A value given on the command line, or passed to a library function, is invalid."""


class BusOpenError(DadHilError):
    """A CAN bus could not be opened (no such interface, permission, missing driver)."""


class SafetyStop(DadHilError):
    """The controller stopped the rig (currents zero, drives disabled) because something failed."""


class LogError(DadHilError, ValueError):
    """A log file cannot be read, or its contents do not match the CAN database."""


@contextlib.contextmanager
def writing(path: str | os.PathLike[str]) -> Iterator[None]:
    """Turn an ``OSError`` while writing ``path`` (full disk, read-only folder, ...) into one line.

    Such a failure is the environment's, not a bug: it becomes ``DadHilError("<path>: cannot
    write: <reason>")``.
    """
    try:
        yield
    except OSError as exc:
        raise DadHilError(f"{os.fspath(path)}: cannot write: {exc.strerror or exc}") from exc
