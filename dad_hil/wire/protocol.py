"""The dad-hil wire protocol: build and parse the CAN frames of controller and drives.

This is the one place both sides of the bus use: the controller (:mod:`dad_hil`) and the
plant emulator (:mod:`firmware_model`) build and parse frames only through
:class:`Protocol`. The layouts themselves live in the CAN database ``config/dad_hil.dbc``
(shipped as package data ``dad_hil.data``), the single source of truth: start bits, lengths,
signedness, scales, offsets, ranges and enum tables are read from it when a
:class:`Protocol` is made, so users' own tools (``cantools decode``, ``candump |
cantools decode``, SavvyCAN) read our traffic with the same file.

Frames (classical CAN, 11-bit ids, all signals little-endian/Intel; ``n`` = drive node id)::

    kind           id         DLC  dir    signals (bit start:length)
    SYNC           0x080      1    C->D   counter u8 (0:8), +1 every cycle, wraps 255 -> 0
    DRIVE_COMMAND  0x010 + n  1    C->D   command u8 (0:8): 1 ENABLE, 2 DISABLE, 3 FAULT_CLEAR
    SETPOINT       0x200 + n  3    C->D   current_setpoint i16 (0:16) 1 mA/LSB, valid -10..10 A;
                                          cycle u4 (16:4) = SYNC counter mod 16; bits 20-23 reserved
    FEEDBACK       0x180 + n  8    D->C   load_position i16 (0:16) counts; motor_position i24 (16:24)
                                          counts; current_measured i16 (40:16) 1 mA/LSB;
                                          cycle u4 (56:4); state u4 (60:4) DriveState
    STATUS         0x700 + n  4    D->C   state u8 (0:8) DriveState; fault_code u8 (8:8) FaultCode;
                                          rx_errors u16 (16:16), wrapping count of bad frames

The cycle (docs/design.md §2): the controller sends SYNC; on SYNC each drive samples and sends
FEEDBACK and applies the setpoint received in the previous cycle; the controller then sends
one SETPOINT per drive. STATUS is the drive's heartbeat (every ``firmware.heartbeat_s`` and at
once on a state change).

The DBC ships the messages of the default nodes 1 and 2 (``SETPOINT_DRIVE1``,
``FEEDBACK_DRIVE2``, ...). Each message carries two custom attributes, ``DadKind`` (SYNC,
COMMAND, SETPOINT, FEEDBACK, STATUS) and ``DadNodeId``; the base id of a kind is
``frame_id - DadNodeId``, and frames for any other configured node id are ``base + n`` with the
same layout (:attr:`Protocol.database` gets derived ``<KIND>_NODE<n>`` messages for them).

How: the DBC is read once by the layout engine (:mod:`dad_hil.wire.layout`, shared with the log
decoder and the bus-load model), then checked against the protocol's contract, a message-kind
table (kind -> frame dataclass; signal -> field and builder argument; the builder's refusal
texts). Every kind is built and parsed by the same two loops over that table, compiled per kind
in :class:`Protocol` into tuples of precomputed shifts, masks, sign bits, scales and ranges.

Speed: the real-time loop has < 100 µs per cycle for decoding 2 feedback frames, the law,
encoding 2 setpoints and a SYNC. cantools' encode costs ~3-7 µs per frame (its decode is
cheaper, ~1-2 µs, but checks nothing), so the builders and :meth:`Protocol.parse` use plain
int bit operations (``int.from_bytes``, shifts, masks) on those precomputed constants, ~1 µs a
frame; the tests prove them byte-for-byte equal to cantools on the same DBC, and
``benchmarks/bench_protocol.py`` measures both.

Rules the receiver applies (:meth:`Protocol.parse`):

* a frame whose id is not one of ours returns ``None`` (foreign traffic is not an error);
* an error frame (``msg.is_error_frame``) is never decoded as data: :meth:`Protocol.parse`
  raises :class:`ErrorFrameError` (a :class:`ProtocolError`) for every error frame, whatever its
  id, so a caller that only catches :class:`ProtocolError` is safe and one that counts bus
  errors separately catches :class:`ErrorFrameError` first;
* a frame of one of our ids raises :class:`ProtocolError` (one-line reason) if it is a remote
  frame, has an extended (29-bit) id, is FD when classical is configured (or the reverse), has
  the wrong DLC, carries an enum value the DBC does not define, or a raw value outside the
  signal's DBC ``[min|max]`` (e.g. a setpoint beyond ±10 A);
* reserved bits are sent as 0 and ignored on receipt (room for later extensions).

Quantization is round-to-nearest of ``(value - offset) / scale`` with Python's ``round``
(ties to even), exactly what cantools does, so the offline simulator can apply the identical
quantization with :func:`quantize_current`. Positions are raw encoder counts that wrap
modulo 2^16 (load) and 2^24 (motor) on the wire; :class:`Unwrapper` turns them back into
multi-turn counts.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import inspect
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Final, TypeAlias

import can
import cantools
from cantools.database.can import Database, Node
from cantools.database.can import Message as DbcMessage

from dad_hil.config import shipped_file
from dad_hil.errors import DadHilError, UsageError
from dad_hil.wire.layout import DbcError, MessageLayout, SignalLayout

if TYPE_CHECKING:
    from dad_hil.config import Config

__all__ = [
    "CAN_STD_ID_MAX",
    "CURRENT_LSB_A",
    "SETPOINT_MAX_A",
    "SETPOINT_MIN_A",
    "Command",
    "CommandFrame",
    "DbcError",
    "DriveState",
    "ErrorFrameError",
    "FaultCode",
    "FeedbackFrame",
    "MessageKind",
    "Parsed",
    "Protocol",
    "ProtocolError",
    "SetpointFrame",
    "StatusFrame",
    "SyncFrame",
    "Unwrapper",
    "default_dbc_path",
    "quantize_current",
    "shipped_message_layouts",
]

CAN_STD_ID_MAX: Final = 0x7FF
"""Largest 11-bit (base format) CAN identifier."""
CLASSICAL_MAX_DLC: Final = 8
"""Largest classical CAN payload in bytes; all our frames fit one."""
NODE_ID_MIN: Final = 1
NODE_ID_MAX: Final = 127
SYNC_NODE: Final = 0
"""``.node`` of a SYNC frame: SYNC is a broadcast and belongs to no drive (as CANopen's node 0)."""


# --- enums (their values must match the DBC's VAL_ tables; checked at load) -------------------


class MessageKind(IntEnum):
    """The five frame kinds; the DBC's ``DadKind`` attribute names one per message."""

    SYNC = 1
    COMMAND = 2
    SETPOINT = 3
    FEEDBACK = 4
    STATUS = 5


class DriveState(IntEnum):
    """State of a drive's enable/fault state machine (FEEDBACK.state, STATUS.state)."""

    DISABLED = 0
    ENABLED = 1
    FAULT = 2


class FaultCode(IntEnum):
    """Why a drive is in FAULT (STATUS.fault_code); NONE when it is not."""

    NONE = 0
    WATCHDOG = 1
    """No valid setpoint within the watchdog time."""
    OVERCURRENT = 2
    UNDERVOLTAGE = 3
    INTERNAL = 4
    BUS_OFF = 5
    """The drive's CAN controller went bus-off: it zeroed its current at once."""


class Command(IntEnum):
    """State-machine command from the controller to one drive (DRIVE_COMMAND.command)."""

    ENABLE = 1
    DISABLE = 2
    FAULT_CLEAR = 3


# --- errors ----------------------------------------------------------------------------------


class ProtocolError(DadHilError, ValueError):
    """A frame with one of our ids is malformed; ``str(err)`` is a one-line reason."""


class ErrorFrameError(ProtocolError):
    """The frame is a CAN error frame (a bus event, never data); count it, do not decode it."""


# --- parsed frames ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SyncFrame:
    """A SYNC: the controller's cycle start."""

    kind: ClassVar[MessageKind] = MessageKind.SYNC
    node: int
    """Always :data:`SYNC_NODE` (0): SYNC is a broadcast."""
    counter: int


@dataclass(frozen=True, slots=True)
class CommandFrame:
    """A DRIVE_COMMAND to drive ``node``."""

    kind: ClassVar[MessageKind] = MessageKind.COMMAND
    node: int
    command: Command


@dataclass(frozen=True, slots=True)
class SetpointFrame:
    """A current SETPOINT for drive ``node``."""

    kind: ClassVar[MessageKind] = MessageKind.SETPOINT
    node: int
    current_a: float
    cycle: int
    """SYNC counter mod 16 of the cycle the setpoint answers."""


@dataclass(frozen=True, slots=True)
class FeedbackFrame:
    """A FEEDBACK sample of drive ``node``; positions are the wrapped wire values (see Unwrapper)."""

    kind: ClassVar[MessageKind] = MessageKind.FEEDBACK
    node: int
    load_counts: int
    motor_counts: int
    current_a: float
    cycle: int
    """SYNC counter mod 16 of the SYNC the sample answers."""
    state: DriveState


@dataclass(frozen=True, slots=True)
class StatusFrame:
    """A STATUS heartbeat of drive ``node``."""

    kind: ClassVar[MessageKind] = MessageKind.STATUS
    node: int
    state: DriveState
    fault: FaultCode
    rx_errors: int


Parsed: TypeAlias = SyncFrame | CommandFrame | SetpointFrame | FeedbackFrame | StatusFrame


# --- the message-kind table: which signal becomes which frame field ----------------------------


@dataclass(frozen=True)
class _FieldSpec:
    """One signal of a kind: the frame dataclass field (and builder argument) it becomes, and how
    the builder refuses a value it must not send."""

    signal: str
    attr: str
    refusal: str = ""
    """The builder's ValueError, a ``str.format`` template of ``node``, ``value``, ``lo``, ``hi``."""
    enum: type[IntEnum] | None = None
    """The Python enum of the signal's VAL_ table (sent as its int, parsed back to a member)."""
    wraps: bool = False
    """Any int is sent, wrapped to the signal's width (positions, counts): no range check."""
    non_negative: bool = False
    """With ``wraps``: a negative value is refused (a count of events)."""


@dataclass(frozen=True)
class _KindSpec:
    """One kind: its frame dataclass, how the receiver's value errors name it, and its fields."""

    frame: type[Any]
    label: str
    fields: tuple[_FieldSpec, ...]
    """In the order of the frame dataclass (after ``node``) and of the builder's arguments."""


# The code's contract with the DBC: which signals each kind has and what they mean. Their
# placement, size, scale and range come from the file.
_KINDS: Final[dict[MessageKind, _KindSpec]] = {
    MessageKind.SYNC: _KindSpec(
        SyncFrame, "SYNC", (_FieldSpec("counter", "counter", "SYNC counter must be {lo}..{hi}, got {value}"),)
    ),
    MessageKind.COMMAND: _KindSpec(
        CommandFrame,
        "DRIVE_COMMAND",
        (_FieldSpec("command", "command", "DRIVE_COMMAND: {value!r} is not a Command", Command),),
    ),
    MessageKind.SETPOINT: _KindSpec(
        SetpointFrame,
        "SETPOINT",
        (
            _FieldSpec(
                "current_setpoint",
                "current_a",
                "SETPOINT node {node}: {value} A is outside the DBC range {lo:g}..{hi:g} A",
            ),
            _FieldSpec("cycle", "cycle", "SETPOINT node {node}: cycle must be {lo}..{hi}, got {value}"),
        ),
    ),
    MessageKind.FEEDBACK: _KindSpec(
        FeedbackFrame,
        "FEEDBACK",
        (
            _FieldSpec("load_position", "load_counts", wraps=True),
            _FieldSpec("motor_position", "motor_counts", wraps=True),
            _FieldSpec(
                "current_measured",
                "current_a",
                "FEEDBACK node {node}: measured current {value} A is not representable",
            ),
            _FieldSpec("cycle", "cycle", "FEEDBACK node {node}: cycle must be {lo}..{hi}, got {value}"),
            _FieldSpec("state", "state", "FEEDBACK node {node}: {value!r} is not a DriveState", DriveState),
        ),
    ),
    MessageKind.STATUS: _KindSpec(
        StatusFrame,
        "STATUS",
        (
            _FieldSpec("state", "state", "STATUS node {node}: {value!r} is not a DriveState", DriveState),
            _FieldSpec("fault_code", "fault", "STATUS node {node}: {value!r} is not a FaultCode", FaultCode),
            _FieldSpec(
                "rx_errors",
                "rx_errors",
                "STATUS node {node}: rx_errors must be >= 0, got {value}",
                wraps=True,
                non_negative=True,
            ),
        ),
    ),
}
# Non-enum signals whose DBC range is narrower than their type and that the receiver checks;
# any other narrowed signal is refused at load, so the DBC never promises a check we skip.
_RANGE_CHECKED: Final = frozenset({(MessageKind.SETPOINT, "current_setpoint")})
_KIND_ATTR: Final = "DadKind"
_NODE_ATTR: Final = "DadNodeId"


def _slot_setters(spec: _KindSpec) -> tuple[Callable[[Any, Any], None], ...]:
    """The slot setters of ``spec.frame``'s fields, ``node`` first, for filling a frame in place.

    A frozen dataclass's ``__init__`` sets each field through ``object.__setattr__``, which is
    half the cost of parsing a frame; the parser fills the slots directly instead. That is only
    the same object if the class is a slotted dataclass whose fields are exactly ``node`` and the
    table's, with nothing run at init, so that is checked here, once, at import.
    """
    cls = spec.frame
    names = tuple(f.name for f in dataclasses.fields(cls))
    if names != ("node", *(f.attr for f in spec.fields)) or "__slots__" not in vars(cls):
        raise TypeError(f"{cls.__name__}: fields {names} do not match the message-kind table")
    if hasattr(cls, "__post_init__"):
        raise TypeError(f"{cls.__name__}: the parser fills slots directly and would skip __post_init__")
    return tuple(getattr(cls, n).__set__ for n in names)


_SETTERS: Final = {kind: _slot_setters(spec) for kind, spec in _KINDS.items()}


# --- the layout as read from the DBC ----------------------------------------------------------


@dataclass(frozen=True)
class _KindLayout:
    """One kind of frame: base id, the layout shared by its messages, and the DBC message read."""

    kind: MessageKind
    base_id: int
    message: MessageLayout
    """The layout of the lowest node's message (name and id are that message's)."""
    template: DbcMessage
    template_node: int
    shipped_nodes: frozenset[int]

    def signal(self, name: str) -> SignalLayout:
        """The layout of signal ``name``."""
        return self.message.signal(name)


def default_dbc_path() -> Path:
    """Path of the shipped CAN database (:func:`dad_hil.config.shipped_file`)."""
    return shipped_file("dad_hil.dbc")


def _attr(msg: DbcMessage, name: str, where: str) -> Any:
    attrs = msg.dbc.attributes if msg.dbc is not None else {}
    if name not in attrs:
        raise DbcError(f"{where}: message {msg.name} has no {name} attribute")
    return attrs[name].value


def _check_message(kind: MessageKind, node: int, msg: DbcMessage, where: str) -> MessageLayout:
    """One message against the protocol's contract; its layout."""
    w = f"{where}: message {msg.name}"
    if msg.is_extended_frame or msg.is_fd or msg.is_container:
        raise DbcError(f"{w}: must be a classical frame with an 11-bit id")
    if kind == MessageKind.SYNC and node != SYNC_NODE:
        raise DbcError(f"{w}: SYNC must have {_NODE_ATTR} {SYNC_NODE}")
    if kind != MessageKind.SYNC and not NODE_ID_MIN <= node <= NODE_ID_MAX:
        raise DbcError(f"{w}: {_NODE_ATTR} must be {NODE_ID_MIN}..{NODE_ID_MAX}, got {node}")
    expected = tuple(f.signal for f in _KINDS[kind].fields)
    names = tuple(s.name for s in msg.signals)
    if sorted(names) != sorted(expected):
        raise DbcError(f"{w}: signals must be {', '.join(expected)}; got {', '.join(names)}")
    for s in msg.signals:
        # The wire contract: all Intel (DBC comment, docs/design.md), whatever the layouts could do.
        if s.byte_order != "little_endian":
            raise DbcError(f"{w}: signal {s.name} must be little-endian (Intel)")
    layout = MessageLayout.from_message(msg, where)
    enums = {f.signal: f.enum for f in _KINDS[kind].fields}
    for f in layout.signals:
        enum = enums[f.name]
        if f.choices is None and not f.full_range and (kind, f.name) not in _RANGE_CHECKED:
            raise DbcError(f"{w}: signal {f.name}: a narrowed [min|max] is not supported here")
        if enum is not None and f.choices != frozenset(int(e) for e in enum):
            raise DbcError(f"{w}: signal {f.name} values {sorted(f.choices or ())} != {enum.__name__}")
    return layout


def _kind_layout(kind: MessageKind, members: list[tuple[int, DbcMessage]], where: str) -> _KindLayout:
    """The layout of ``kind`` from its messages, which must all share it."""
    if not members:
        raise DbcError(f"{where}: no message with {_KIND_ATTR} {kind.name}")
    node0, msg0 = min(members, key=lambda nm: nm[0])
    base = msg0.frame_id - node0
    expected = tuple(f.signal for f in _KINDS[kind].fields)
    ref: tuple[Any, ...] | None = None
    for node, msg in members:
        w = f"{where}: message {msg.name}"
        if msg.frame_id - node != base:
            raise DbcError(f"{w}: id 0x{msg.frame_id:03X} is not base 0x{base:03X} + node {node}")
        layout = _check_message(kind, node, msg, where)
        key = (layout.dlc, tuple(layout.signal(n) for n in expected))
        if ref is None:
            ref = key
        elif key != ref:
            raise DbcError(f"{w}: layout differs from the other {kind.name} messages")
    return _KindLayout(
        kind=kind,
        base_id=base,
        message=MessageLayout.from_message(msg0),
        template=msg0,
        template_node=node0,
        shipped_nodes=frozenset(n for n, _ in members),
    )


def _read_layouts(db: Database, where: str) -> dict[MessageKind, _KindLayout]:
    """Check the database against the protocol's contract and extract one layout per kind."""
    groups: dict[MessageKind, list[tuple[int, DbcMessage]]] = {k: [] for k in MessageKind}
    for msg in db.messages:
        kind_name = _attr(msg, _KIND_ATTR, where)
        try:
            kind = MessageKind[str(kind_name)]
        except KeyError:
            raise DbcError(f"{where}: message {msg.name}: unknown {_KIND_ATTR} {kind_name!r}") from None
        groups[kind].append((int(_attr(msg, _NODE_ATTR, where)), msg))
    return {kind: _kind_layout(kind, members, where) for kind, members in groups.items()}


def _load(dbc_path: Path) -> tuple[Database, dict[MessageKind, _KindLayout]]:
    try:
        db = cantools.database.load_file(str(dbc_path), database_format="dbc")
    except FileNotFoundError:
        raise DbcError(f"{dbc_path}: no such CAN database") from None
    except Exception as exc:  # cantools raises several parser error types; keep it one line
        raise DbcError(f"{dbc_path}: cannot load CAN database: {str(exc).splitlines()[0]}") from exc
    if not isinstance(db, Database):
        raise DbcError(f"{dbc_path}: not a CAN database")
    return db, _read_layouts(db, str(dbc_path))


@functools.cache
def _shipped_layouts() -> dict[MessageKind, _KindLayout]:
    return _load(default_dbc_path())[1]


def shipped_message_layouts() -> dict[MessageKind, MessageLayout]:
    """The layout of each kind in the shipped CAN database (the lowest node's message: the length
    and signals are every node's)."""
    return {kind: layout.message for kind, layout in _shipped_layouts().items()}


# --- wrapped positions -----------------------------------------------------------------------


class Unwrapper:
    """Turns a wrapping ``bits``-wide two's-complement position into a multi-turn count.

    Each :meth:`update` takes the wire value and returns the unwrapped count, assuming the
    position moved less than half the wrap range (2^(bits-1) counts) since the previous
    sample: at 1 kHz that is 32767 load counts (8 load revolutions at 4000 counts/rev) per ms.
    The first sample is placed at the value congruent to it that is nearest to ``reference``
    (default 0, i.e. the wire value itself: an incremental encoder knows no absolute turn).
    """

    __slots__ = ("_half", "_last", "_modulus", "_reference", "_value")

    def __init__(self, bits: int, reference: int = 0) -> None:
        if bits < 2:
            raise ValueError(f"Unwrapper needs at least 2 bits, got {bits}")
        self._modulus = 1 << bits
        self._half = 1 << (bits - 1)
        self._reference = reference
        self._last: int | None = None
        self._value = reference

    @property
    def bits(self) -> int:
        """Width of the wrapping wire value."""
        return self._modulus.bit_length() - 1

    @property
    def value(self) -> int | None:
        """The last unwrapped count, or None before the first sample."""
        return None if self._last is None else self._value

    def reset(self, reference: int | None = None) -> None:
        """Forget the history; the next sample is placed nearest ``reference`` (default: as built)."""
        if reference is not None:
            self._reference = reference
        self._last = None
        self._value = self._reference

    def update(self, raw: int) -> int:
        """Feed one wire value (signed or unsigned form); return the multi-turn count."""
        half, modulus = self._half, self._modulus
        last = self._last
        if last is None:
            # Nearest value to the reference that is congruent to raw modulo 2^bits.
            delta = (raw - self._reference + half) % modulus - half
            self._value = self._reference + delta
        else:
            self._value += (raw - last + half) % modulus - half
        self._last = raw
        return self._value


# --- the codecs compiled from the layouts ------------------------------------------------------

# What the builder does with a value (second item of a compiled sender field): send it wrapped,
# check it against the raw range, check the physical range and quantise, check it is an enum
# member, or refuse a negative count. The order matters to Protocol._build: 0 is no check, and
# the two range checks are the codes up to _SEND_SCALED.
_SEND_WRAP, _SEND_RANGE, _SEND_SCALED, _SEND_ENUM, _SEND_COUNT = range(5)
# What the parser makes of a raw value (fourth item of a compiled receiver field): keep it, look
# up its enum member, scale it, or range-check and then scale it.
_RECV_RAW, _RECV_ENUM, _RECV_SCALED, _RECV_CHECKED = range(4)

_new: Final = object.__new__

_MESSAGE_ARGS: Final = (
    "timestamp",
    "arbitration_id",
    "is_extended_id",
    "is_remote_frame",
    "is_error_frame",
    "channel",
    "dlc",
    "data",
    "is_fd",
    "is_rx",
    "bitrate_switch",
)
if tuple(inspect.signature(can.Message).parameters)[: len(_MESSAGE_ARGS)] != _MESSAGE_ARGS:
    # The builders pass these positionally (see Protocol._build); a python-can that reorders
    # them must not silently build wrong frames.
    raise ImportError(f"python-can {can.__version__}: can.Message's arguments are not {_MESSAGE_ARGS}")


def _sender_field(
    i: int, spec: _FieldSpec, sig: SignalLayout
) -> tuple[tuple[Any, ...], tuple[str, Any, Any]]:
    """``(i, op, lo, hi, offset, scale, mask, shift)`` of builder argument ``i``, and its refusal.

    ``sig.shift`` is its one run of bits: the contract admits only Intel signals.
    """
    lo: Any = None
    hi: Any = None
    shown: tuple[Any, Any] = (None, None)
    if spec.enum is not None:
        op, lo = _SEND_ENUM, {int(e): e for e in spec.enum}
    elif spec.wraps:
        op = _SEND_COUNT if spec.non_negative else _SEND_WRAP
    elif sig.scale != 1 or sig.offset != 0:
        op, lo, hi, shown = _SEND_SCALED, sig.phys_lo, sig.phys_hi, sig.physical_range
    else:
        op, lo, hi, shown = _SEND_RANGE, sig.raw_lo, sig.raw_hi, (sig.raw_lo, sig.raw_hi)
    return (i, op, lo, hi, sig.offset, sig.scale, sig.mask, sig.shift), (spec.refusal, *shown)


def _receiver_field(kind: MessageKind, spec: _FieldSpec, sig: SignalLayout, put: Any) -> tuple[Any, ...]:
    """``(shift, mask, sign_bit, conversion, scale, offset, enum_lookup, signal, setter)`` of one field."""
    if spec.enum is not None:
        conv = _RECV_ENUM
    elif (kind, sig.name) in _RANGE_CHECKED:
        conv = _RECV_CHECKED
    elif sig.scale != 1 or sig.offset != 0:
        conv = _RECV_SCALED
    else:
        conv = _RECV_RAW
    # A dict get is several times cheaper than IntEnum(value) in the hot path.
    lookup = {int(e): e for e in spec.enum} if spec.enum is not None else None
    return (sig.shift, sig.mask, sig.sign_bit, conv, sig.scale, sig.offset, lookup, sig, put)


def _refused(refusal: tuple[str, Any, Any], node: int, value: Any) -> ValueError:
    template, lo, hi = refusal
    return ValueError(template.format(node=node, value=value, lo=lo, hi=hi))


def _undefined(kind: MessageKind, node: int, sig: SignalLayout, raw: int) -> ProtocolError:
    if sig.choices is not None:
        return ProtocolError(f"{_KINDS[kind].label} node {node}: {sig.name} {raw} is not defined")
    lo, hi = sig.physical_range
    phys = sig.to_physical(raw)
    return ProtocolError(f"{_KINDS[kind].label} node {node}: {sig.name} {phys:g} out of range {lo:g}..{hi:g}")


def _frame_ids(
    layouts: dict[MessageKind, _KindLayout], ids: tuple[int, ...]
) -> dict[int, tuple[MessageKind, int]]:
    """``{frame id: (kind, node)}``; any two (kind, node) pairs sharing an id would make traffic ambiguous."""
    owner: dict[int, tuple[MessageKind, int]] = {}
    pairs = [(MessageKind.SYNC, SYNC_NODE)] + [
        (k, n) for k in MessageKind if k != MessageKind.SYNC for n in ids
    ]
    for kind, node in pairs:
        fid = layouts[kind].base_id + node
        if fid > CAN_STD_ID_MAX:
            raise UsageError(f"node {node}: {kind.name} id 0x{fid:X} exceeds the 11-bit range")
        if fid in owner:
            k2, n2 = owner[fid]
            raise UsageError(
                f"node ids {list(ids)}: {kind.name} of node {node} and {k2.name} of node {n2}"
                f" would share CAN id 0x{fid:03X}; choose other node ids"
            )
        owner[fid] = (kind, node)
    return owner


def _with_derived_messages(
    db: Database, layouts: dict[MessageKind, _KindLayout], nodes: tuple[int, ...]
) -> Database:
    """Add messages for configured node ids the DBC does not ship, so cantools decodes them."""
    added = False
    for kind, layout in layouts.items():
        if kind == MessageKind.SYNC:
            continue
        for node in nodes:
            if node in layout.shipped_nodes:
                continue
            tmpl = layout.template
            m = copy.deepcopy(tmpl)
            m.frame_id = layout.base_id + node
            m.name = f"{tmpl.name.rsplit('_', 1)[0]}_NODE{node}"
            if m.comment:
                m.comment = m.comment.replace(f"node {layout.template_node}", f"node {node}")
            if m.dbc is not None:
                m.dbc.attributes[_NODE_ATTR].value = node
            # Rename the template's drive (sender or receiver) to this node's name.
            drive = f"NODE{node}"
            tmpl_drive = f"DRIVE{layout.template_node}"
            m.senders[:] = [drive if s == tmpl_drive else s for s in m.senders]
            for s in m.signals:
                s.receivers[:] = [drive if r == tmpl_drive else r for r in s.receivers]
            if all(n.name != drive for n in db.nodes):
                db.nodes.append(Node(drive))
            db.messages.append(m)
            added = True
    if added:
        db.refresh()
    return db


# --- the protocol ----------------------------------------------------------------------------


class Protocol:
    """Frame builders and the parser for a set of drive node ids, from one CAN database.

    ``node_ids`` are the configured drives (``cfg.drives[*].node_id``); every frame id is
    ``base + node id`` with the bases read from the DBC. ``fd=True`` makes the builders emit
    CAN FD frames (bit-rate switch on, same payloads) and the parser expect FD frames; by
    default everything is classical CAN. Builders are pure: each call returns a fresh
    :class:`can.Message` (``is_extended_id=False``) and raises :class:`ValueError` for a value
    the receiver would reject, so we never send a frame the other side drops.
    """

    def __init__(self, node_ids: Sequence[int], dbc_path: Path | None = None, *, fd: bool = False) -> None:
        self.dbc_path: Path = Path(dbc_path) if dbc_path is not None else default_dbc_path()
        db, layouts = _load(self.dbc_path)
        self._layouts = layouts
        self.fd: bool = fd
        ids = tuple(int(n) for n in node_ids)
        for n in ids:
            if not NODE_ID_MIN <= n <= NODE_ID_MAX:
                raise UsageError(f"drive node id must be {NODE_ID_MIN}..{NODE_ID_MAX}, got {n}")
        if len(set(ids)) != len(ids):
            raise UsageError(f"drive node ids must differ, got {list(ids)}")
        self.node_ids: tuple[int, ...] = ids
        owner = _frame_ids(layouts, ids)
        self._ids: dict[MessageKind, dict[int, int]] = {k: {} for k in MessageKind}
        for fid, (kind, node) in owner.items():
            self._ids[kind][node] = fid
        self.database: Database = _with_derived_messages(db, layouts, ids)
        """The cantools database (shipped messages plus ``<KIND>_NODE<n>`` for other node ids)."""
        self._messages = {
            fid: dataclasses.replace(
                layouts[kind].message, name=self.database.get_message_by_frame_id(fid).name, frame_id=fid
            )
            for fid, (kind, _) in owner.items()
        }

        # Per kind, compiled once: the builder's (ids, dlc, fields, kind) and the parser's fields.
        tx, rx = {}, {}
        for kind, spec in _KINDS.items():
            sigs = [layouts[kind].signal(f.signal) for f in spec.fields]
            send, refusals = zip(*map(_sender_field, range(len(sigs)), spec.fields, sigs), strict=True)
            tx[kind] = (self._ids[kind], layouts[kind].message.dlc, send, kind, refusals)
            set_node, *puts = _SETTERS[kind]
            fields = tuple(
                _receiver_field(kind, f, s, p) for f, s, p in zip(spec.fields, sigs, puts, strict=True)
            )
            rx[kind] = (set_node, spec.frame, fields)
        self._tx_sync, self._tx_command, self._tx_setpoint, self._tx_feedback, self._tx_status = tx.values()
        self._rx = {fid: (kind, node, tx[kind][1], *rx[kind]) for fid, (kind, node) in owner.items()}
        self._sp_current = layouts[MessageKind.SETPOINT].signal("current_setpoint")

    @classmethod
    def from_config(cls, cfg: Config, dbc_path: Path | None = None) -> Protocol:
        """The protocol for a loaded configuration: its drives' node ids and bus format.

        Raises :class:`~dad_hil.config.ConfigError` naming the file when the config's node ids do
        not fit the protocol (e.g. a DRIVE_COMMAND id landing on SYNC's), which the config's own
        validation, knowing no CAN ids, lets through.
        """
        from dad_hil.config import ConfigError  # here: at module level this file needs Config only for types

        ids = [d.node_id for d in cfg.drives]
        if str(cfg.profile) == "odrive":
            # The DBC protocol never goes on the wire for ODrive axes (dad_hil.loop.odrive builds
            # the frames); the loop keeps one for its current LSB only, and node id 0 is valid there.
            ids = [n + 1 for n in ids]
        try:
            return cls(ids, dbc_path, fd=cfg.bus.fd)
        except UsageError as exc:
            raise ConfigError(f"{cfg.source}: drives: {exc}") from exc

    # --- introspection ---------------------------------------------------------------------

    def frame_id(self, kind: MessageKind, node: int = SYNC_NODE) -> int:
        """CAN id of ``kind`` for ``node`` (SYNC takes no node)."""
        try:
            return self._ids[kind][node]
        except KeyError:
            raise ValueError(f"node {node} is not a configured drive ({list(self.node_ids)})") from None

    def base_id(self, kind: MessageKind) -> int:
        """Base CAN id of ``kind`` (frame id = base + node id; SYNC: the id itself)."""
        return self._layouts[kind].base_id

    def dlc(self, kind: MessageKind) -> int:
        """Payload length in bytes of ``kind``."""
        return self._layouts[kind].message.dlc

    def message_layout(self, kind: MessageKind, node: int = SYNC_NODE) -> MessageLayout:
        """The bit layout of ``kind`` for ``node``: its :attr:`database` name and id, the DBC's signals."""
        return self._messages[self.frame_id(kind, node)]

    def kind_of(self, arbitration_id: int) -> tuple[MessageKind, int] | None:
        """``(kind, node)`` for one of our ids, None for a foreign id (format flags not checked)."""
        entry = self._rx.get(arbitration_id)
        return None if entry is None else (entry[0], entry[1])

    @property
    def current_lsb_a(self) -> float:
        """Setpoint current resolution in A per LSB (DBC scale)."""
        return float(self._sp_current.scale)

    @property
    def setpoint_range_a(self) -> tuple[float, float]:
        """The setpoint currents a drive accepts, [min, max] in A (DBC range)."""
        return self._sp_current.physical_range

    @property
    def load_position_bits(self) -> int:
        """Width of the wrapping load position on the wire."""
        return self._layouts[MessageKind.FEEDBACK].signal("load_position").length

    @property
    def motor_position_bits(self) -> int:
        """Width of the wrapping motor position on the wire."""
        return self._layouts[MessageKind.FEEDBACK].signal("motor_position").length

    def load_unwrapper(self, reference: int = 0) -> Unwrapper:
        """A fresh :class:`Unwrapper` for FEEDBACK load positions."""
        return Unwrapper(self.load_position_bits, reference)

    def motor_unwrapper(self, reference: int = 0) -> Unwrapper:
        """A fresh :class:`Unwrapper` for FEEDBACK motor positions."""
        return Unwrapper(self.motor_position_bits, reference)

    def quantize_current(self, current_a: float) -> float:
        """The setpoint current the drive will apply for ``current_a`` (no range check)."""
        return self._sp_current.to_physical(self._sp_current.to_raw(current_a))

    # --- builders --------------------------------------------------------------------------

    def sync(self, counter: int) -> can.Message:
        """SYNC with the cycle ``counter`` (0..255; the caller wraps it)."""
        return self._build(self._tx_sync, SYNC_NODE, (counter,))

    def command(self, node: int, command: Command) -> can.Message:
        """DRIVE_COMMAND ``command`` to drive ``node``."""
        return self._build(self._tx_command, node, (command,))

    def setpoint(self, node: int, current_a: float, cycle: int) -> can.Message:
        """SETPOINT of ``current_a`` amperes for drive ``node``, answering SYNC ``cycle`` (0..15).

        ``current_a`` is rounded to the nearest LSB; outside the DBC range (±10 A) it raises
        :class:`ValueError` (the controller clamps to the rig's limit before).
        """
        return self._build(self._tx_setpoint, node, (current_a, cycle))

    def feedback(
        self,
        node: int,
        load_counts: int,
        motor_counts: int,
        current_a: float,
        cycle: int,
        state: DriveState,
    ) -> can.Message:
        """FEEDBACK of drive ``node``: encoder counts (any int; they wrap on the wire), the
        measured current (A, rounded to the LSB; outside the signal range raises ValueError),
        the SYNC ``cycle`` (0..15) it answers and the drive ``state``."""
        return self._build(self._tx_feedback, node, (load_counts, motor_counts, current_a, cycle, state))

    def status(self, node: int, state: DriveState, fault: FaultCode, rx_errors: int) -> can.Message:
        """STATUS heartbeat of drive ``node``; ``rx_errors`` (>= 0) wraps on the wire."""
        return self._build(self._tx_status, node, (state, fault, rx_errors))

    def _build(self, tx: tuple[Any, ...], node: int, values: tuple[Any, ...]) -> can.Message:
        """The frame of one kind: check each value as the receiver would, then pack the word."""
        ids, dlc, fields, kind, refusals = tx
        fid = ids.get(node)
        if fid is None:
            raise ValueError(f"{kind.name}: node {node} is not a configured drive ({sorted(ids)})")
        word = 0
        # Each field knows its argument's index: pairing them with zip() costs more than the
        # rest of the loop (creating a zip object is slow on CPython 3.11).
        for i, op, lo, hi, offset, scale, mask, shift in fields:
            value = values[i]
            if op:  # ordered so that the common cases take the fewest comparisons
                if op <= _SEND_SCALED:
                    if not lo <= value <= hi:  # also refuses NaN
                        raise _refused(refusals[i], node, value)
                elif op == _SEND_ENUM:
                    if value not in lo:
                        raise _refused(refusals[i], node, value)
                elif value < 0:
                    raise _refused(refusals[i], node, value)
            # SignalLayout.to_raw inlined (a scaled signal has a float scale): one call less a field
            raw = round((value - offset) / scale) if op == _SEND_SCALED else int(value)
            word |= (raw & mask) << shift  # SignalLayout.put inlined
        fd = self.fd  # read per frame, as the parser does: it is a public attribute
        # Positional: binding six keywords costs python-can's constructor ~0.2 µs (a third of it).
        # (timestamp, arbitration_id, is_extended_id, is_remote_frame, is_error_frame, channel,
        # dlc, data, is_fd, is_rx, bitrate_switch), checked against python-can at import.
        return can.Message(
            0.0, fid, False, False, False, None, dlc, word.to_bytes(dlc, "little"), fd, True, fd
        )

    # --- parser ----------------------------------------------------------------------------

    def parse(self, msg: can.Message) -> Parsed | None:
        """Decode one received frame.

        Returns the kind's frozen dataclass, or None for a frame whose id is not ours. Raises
        :class:`ErrorFrameError` for any error frame and :class:`ProtocolError` for a malformed
        frame of one of our ids (see the module docstring for the rules).
        """
        if msg.is_error_frame:
            raise ErrorFrameError(f"error frame (0x{msg.arbitration_id:08X}) is a bus event, not data")
        fid = msg.arbitration_id
        entry = self._rx.get(fid)
        if entry is None:
            return None
        kind, node, dlc, set_node, frame_cls, fields = entry
        if msg.is_extended_id:
            raise ProtocolError(f"extended id 0x{fid:08X} collides with our 11-bit {kind.name} id")
        if msg.is_remote_frame:
            raise ProtocolError(f"remote frame on {kind.name} id 0x{fid:03X}")
        if msg.is_fd != self.fd:
            got, want = ("FD", "classical CAN") if msg.is_fd else ("classical", "CAN FD")
            raise ProtocolError(f"{kind.name} id 0x{fid:03X}: {got} frame where {want} is expected")
        data = msg.data
        if msg.dlc != dlc or len(data) != dlc:
            raise ProtocolError(f"{kind.name} id 0x{fid:03X}: DLC {msg.dlc} ({len(data)} bytes), want {dlc}")
        word = int.from_bytes(data, "little")
        frame = _new(frame_cls)  # filled slot by slot: see _slot_setters
        set_node(frame, node)
        # Inline SignalLayout.get (sign extension included) for every field of the kind.
        for shift, mask, sign, conv, scale, offset, lookup, sig, put in fields:
            raw = (word >> shift) & mask
            if raw & sign:
                raw -= sign << 1
            if conv == _RECV_RAW:
                put(frame, raw)
            elif conv == _RECV_ENUM:
                value = lookup.get(raw)
                if value is None:
                    raise _undefined(kind, node, sig, raw)
                put(frame, value)
            else:
                if conv == _RECV_CHECKED and not sig.raw_lo <= raw <= sig.raw_hi:
                    raise _undefined(kind, node, sig, raw)
                put(frame, raw * scale + offset)
        return frame


# --- module-level quantization of the shipped database ---------------------------------------

_SP: Final = _shipped_layouts()[MessageKind.SETPOINT].signal("current_setpoint")
CURRENT_LSB_A: Final[float] = float(_SP.scale)
"""Setpoint current resolution of the shipped DBC, A per LSB (0.001)."""
SETPOINT_MIN_A: Final[float] = _SP.physical_range[0]
"""Smallest setpoint a drive accepts (shipped DBC), A."""
SETPOINT_MAX_A: Final[float] = _SP.physical_range[1]
"""Largest setpoint a drive accepts (shipped DBC), A."""


def quantize_current(a: float) -> float:
    """The current a drive applies for setpoint ``a`` A under the shipped DBC: round to the LSB.

    Same arithmetic as the SETPOINT encoder and cantools (ties to even); no range check, so
    the offline simulator clamps first, as the controller does.
    """
    return _SP.to_physical(_SP.to_raw(a))
