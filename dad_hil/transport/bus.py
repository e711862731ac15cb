"""Choosing and opening the CAN bus, the same way for every command that touches one.

:func:`resolve_bus` turns the config's ``bus`` section and the command line's ``--bus`` /
``--interface`` into a :class:`BusSpec`; :func:`open_bus` opens it with python-can and turns
every way that can fail (unknown interface, missing vendor driver, no such network device,
no permission, a kernel without SocketCAN) into one :class:`~dad_hil.errors.BusOpenError`
whose message is one line naming the interface and channel.

``--bus CHANNEL`` alone means SocketCAN (``--bus vcan0`` is the usual emulated bus);
``--interface NAME`` picks any other python-can interface. The pseudo-interface ``embedded``
(:data:`EMBEDDED_INTERFACE`) is not opened here: it means "run the emulator inside this
process" and is handled by the caller (``dad-hil run``).
"""

from __future__ import annotations

import contextlib
import errno
import logging
import sys
from collections.abc import Iterator, Mapping
from typing import Any, Final, NamedTuple

import can

from dad_hil.config import Config
from dad_hil.errors import BusOpenError

__all__ = [
    "AUTO_INTERFACE",
    "DEFAULT_CHANNEL_INTERFACE",
    "EMBEDDED_INTERFACE",
    "BusSpec",
    "open_bus",
    "resolve_bus",
]

EMBEDDED_INTERFACE: Final = "embedded"
"""``bus.interface`` value that runs the emulator in-process on a python-can virtual bus."""
AUTO_INTERFACE: Final = "auto"
"""``bus.interface`` value that lets python-can's own configuration choose the interface."""
DEFAULT_CHANNEL_INTERFACE: Final = "socketcan"
"""Interface assumed when only ``--bus CHANNEL`` is given."""

# Keys open_bus passes itself; the same key in bus.options would be ambiguous.
_RESERVED_OPTIONS: Final = frozenset({"interface", "bustype", "channel", "bitrate", "fd", "data_bitrate"})

_HINTS: Final[dict[int, str]] = {
    errno.ENODEV: "no such network interface (a virtual one: sudo ip link add dev vcan0 type vcan"
    " && sudo ip link set up vcan0)",
    errno.EAFNOSUPPORT: "this kernel has no SocketCAN support (AF_CAN); use bus.interface: embedded"
    " or a kernel with the can/vcan modules",
    errno.EPERM: "permission denied",
    errno.EACCES: "permission denied",
}


class BusSpec(NamedTuple):
    """Everything needed to open one bus; ``open_bus(*spec)`` opens it."""

    interface: str
    channel: str
    bitrate: int
    fd: bool
    options: Mapping[str, Any]
    data_bitrate: int

    def describe(self) -> str:
        """``interface <name> channel <channel>`` for messages."""
        return f"interface {self.interface} channel {self.channel}"


def resolve_bus(cfg: Config, bus_arg: str | None = None, interface_arg: str | None = None) -> BusSpec:
    """The bus to use: ``--bus``/``--interface`` when given, else ``cfg.bus``.

    ``bus_arg`` is a channel name; with no ``interface_arg`` it means SocketCAN. The config's
    ``bus.options`` apply only when the resulting interface is the config's own (options are
    interface-specific). Bit rates and FD always come from the config.
    """
    b = cfg.bus
    if bus_arg is not None and not bus_arg.strip():
        raise BusOpenError("--bus needs a channel name, e.g. --bus vcan0")
    if bus_arg is not None:
        interface = interface_arg or DEFAULT_CHANNEL_INTERFACE
        channel = bus_arg
    else:
        interface = interface_arg or b.interface
        channel = b.channel
    if interface == AUTO_INTERFACE:
        # python-can's own configuration (CAN_INTERFACE / CAN_CHANNEL / CAN_BITRATE, ~/.canrc,
        # can.ini) decides what the dad-hil config and command line leave open.
        pc: Mapping[str, Any]
        try:
            pc = can.util.load_config()
        except (can.CanInterfaceNotImplementedError, ValueError) as exc:
            pc = {}
            if "None" not in str(exc):  # "Unknown interface type None" = nothing configured
                raise BusOpenError(f"interface auto: python-can's configuration is unusable: {exc}") from exc
        interface = str(pc.get("interface") or "")
        if not interface:
            raise BusOpenError(
                "interface auto: python-can's configuration names no interface"
                " (set CAN_INTERFACE or write ~/.canrc, or name one in the config's bus section)"
            )
        if bus_arg is None and pc.get("channel") is not None:
            channel = str(pc["channel"])
        if pc.get("bitrate"):
            return BusSpec(interface, channel, int(pc["bitrate"]), b.fd, {}, b.data_bitrate)
        return BusSpec(interface, channel, b.bitrate, b.fd, {}, b.data_bitrate)
    options = dict(b.options) if interface == b.interface else {}
    return BusSpec(interface, channel, b.bitrate, b.fd, options, b.data_bitrate)


def open_bus(
    interface: str,
    channel: str,
    bitrate: int,
    fd: bool = False,
    options: Mapping[str, Any] | None = None,
    data_bitrate: int | None = None,
) -> can.BusABC:
    """Open a python-can bus; any failure raises :class:`BusOpenError` (one line, names the bus).

    ``options`` are passed to the interface as keyword arguments (``bus.options`` in the config).
    """
    where = f"interface {interface} channel {channel}"
    if interface == EMBEDDED_INTERFACE:
        raise BusOpenError(
            f"cannot open CAN bus {where}: 'embedded' runs the emulator in-process, it is not a bus"
        )
    opts = dict(options or {})
    clash = sorted(_RESERVED_OPTIONS & opts.keys())
    if clash:
        raise BusOpenError(f"cannot open CAN bus {where}: bus.options must not set {', '.join(clash)}")
    kwargs: dict[str, Any] = {"bitrate": bitrate, **opts}
    if fd:
        kwargs["fd"] = True
        if data_bitrate is not None:
            kwargs["data_bitrate"] = data_bitrate
    with _python_can_notes() as notes:
        try:
            return can.Bus(interface=interface, channel=channel, **kwargs)
        except (can.CanError, OSError, ImportError, ValueError, TypeError) as exc:
            # TypeError/ValueError: an option the interface does not take, or a bad value for one.
            raise BusOpenError(f"cannot open CAN bus {where}: {_reason(exc)}{_noted(notes)}") from exc
        except Exception as exc:
            # A vendor interface whose driver library is missing can fail in any way (python-can's
            # kvaser module raises NameError for the canlib functions it could not load). That is
            # the machine's set-up, not a bug here: say which interface failed and how.
            raise BusOpenError(
                f"cannot open CAN bus {where}: python-can's {interface} interface failed "
                f"({type(exc).__name__}: {_reason(exc)}){_noted(notes)}; is its driver library installed?"
            ) from exc


class _Notes(logging.Handler):
    """Collects what python-can logs while an interface loads, instead of letting it reach stderr."""

    def __init__(self) -> None:
        super().__init__(level=logging.WARNING)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(" ".join(record.getMessage().split()))


@contextlib.contextmanager
def _python_can_notes() -> Iterator[list[str]]:
    """What python-can warns about while a bus opens (e.g. "Kvaser canlib is unavailable.").

    Without a handler those warnings reach stderr through logging's last resort, as a bare
    line before our own. They are collected here: a failed open quotes them in its one line,
    and a successful one repeats them as ``dad-hil: warning:`` lines.
    """
    handler = _Notes()
    logger = logging.getLogger("can")
    logger.addHandler(handler)
    opened = False
    try:
        yield handler.lines
        opened = True
    finally:
        logger.removeHandler(handler)
        if opened:
            for line in handler.lines:
                print(f"dad-hil: warning: python-can: {line}", file=sys.stderr)


def _noted(notes: list[str]) -> str:
    return f" (python-can: {'; '.join(notes)})" if notes else ""


def _reason(exc: BaseException) -> str:
    """One line: the hint for a known errno (here or in the cause), else the exception's text."""
    for e in (exc, exc.__cause__, exc.__context__):
        code = getattr(e, "errno", None)
        if isinstance(code, int) and code in _HINTS:
            return _HINTS[code]
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text
