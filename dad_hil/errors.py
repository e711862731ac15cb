"""The exception tree of dad-hil. Every error a user can cause ends up as one line on stderr.

::

    DadHilError                       base of everything raised on purpose
     ├── ConfigError (ValueError)     a config file or value is invalid      (dad_hil.config)
     ├── SafetyStop                   the real-time loop stopped the rig safely (dad_hil.realtime)
     ├── BusOpenError                 a CAN bus could not be opened
     └── LogError (ValueError)        a log file is unreadable / does not match the DBC

The protocol and bus-load modules raise ``ProtocolError`` / ``BusLoadError``, both ValueErrors.
The CLI turns any of these into ``dad-hil: error: <message>`` and a non-zero exit; ``--debug``
shows the traceback.
"""

from __future__ import annotations


class DadHilError(Exception):
    """Base class of errors dad-hil raises on purpose; ``str(err)`` is one line for the user."""


class BusOpenError(DadHilError):
    """A CAN bus could not be opened (no such interface, permission, missing driver)."""


class SafetyStop(DadHilError):
    """The controller stopped the rig (currents zero, drives disabled) because something failed."""


class LogError(DadHilError, ValueError):
    """A log file cannot be read, or its contents do not match the CAN database."""
