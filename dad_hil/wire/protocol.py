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

The cycle (DESIGN.md §3): the controller sends SYNC; on SYNC each drive samples and sends
FEEDBACK and applies the setpoint received in the previous cycle; the controller then sends
one SETPOINT per drive. STATUS is the drive's heartbeat (every ``firmware.heartbeat_s`` and at
once on a state change).

The DBC ships the messages of the default nodes 1 and 2 (``SETPOINT_DRIVE1``,
``FEEDBACK_DRIVE2``, ...). Each message carries two custom attributes, ``DadKind`` (SYNC,
COMMAND, SETPOINT, FEEDBACK, STATUS) and ``DadNodeId``; the base id of a kind is
``frame_id - DadNodeId``, and frames for any other configured node id are ``base + n`` with the
same layout (:attr:`Protocol.database` gets derived ``<KIND>_NODE<n>`` messages for them).

Speed: the real-time loop has < 100 µs per cycle for decoding 2 feedback frames, the law,
encoding 2 setpoints and a SYNC. cantools' encode costs ~8-15 µs per frame (its decode is
cheaper, ~3-4 µs, but checks nothing), so the builders and :meth:`Protocol.parse` use a fast
path of plain int bit operations (``int.from_bytes``, shifts, masks) whose shifts, masks and
scales are precomputed from the DBC; the tests prove it byte-for-byte equal to cantools on the
same DBC, and ``benchmarks/bench_protocol.py`` measures both.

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
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Final, TypeAlias

import can
import cantools
from cantools.database.can import Database, Node
from cantools.database.can import Message as DbcMessage
from cantools.database.can.signal import Signal

from dad_hil.errors import DadHilError, UsageError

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
]

CAN_STD_ID_MAX: Final = 0x7FF
"""Largest 11-bit (base format) CAN identifier."""
CLASSICAL_MAX_DLC: Final = 8
"""Largest classical CAN payload in bytes; all our frames fit one."""
NODE_ID_MIN: Final = 1
NODE_ID_MAX: Final = 127
SYNC_NODE: Final = 0
"""``.node`` of a SYNC frame: SYNC is a broadcast and belongs to no drive (as CANopen's node 0)."""

# cantools accepts a physical value this many LSBs beyond [min, max] when encoding (float
# slack); the fast path uses the same tolerance so both agree on what is "in range".
_RANGE_TOLERANCE_LSB: Final = 1e-6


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


class DbcError(DadHilError, ValueError):
    """The CAN database does not describe the dad-hil protocol (missing/odd message or signal)."""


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


# --- the layout as read from the DBC ----------------------------------------------------------

# The code's contract with the DBC: which signals each kind has. Their placement, size, scale
# and range come from the file.
_SIGNALS: Final[dict[MessageKind, tuple[str, ...]]] = {
    MessageKind.SYNC: ("counter",),
    MessageKind.COMMAND: ("command",),
    MessageKind.SETPOINT: ("current_setpoint", "cycle"),
    MessageKind.FEEDBACK: ("load_position", "motor_position", "current_measured", "cycle", "state"),
    MessageKind.STATUS: ("state", "fault_code", "rx_errors"),
}
_ENUMS: Final[dict[tuple[MessageKind, str], type[IntEnum]]] = {
    (MessageKind.COMMAND, "command"): Command,
    (MessageKind.FEEDBACK, "state"): DriveState,
    (MessageKind.STATUS, "state"): DriveState,
    (MessageKind.STATUS, "fault_code"): FaultCode,
}
# Non-enum signals whose DBC range is narrower than their type and that the receiver checks;
# any other narrowed signal is refused at load, so the DBC never promises a check we skip.
_RANGE_CHECKED: Final = frozenset({(MessageKind.SETPOINT, "current_setpoint")})
_KIND_ATTR: Final = "DadKind"
_NODE_ATTR: Final = "DadNodeId"


@dataclass(frozen=True)
class _Field:
    """One signal's placement and scaling, precomputed for the int bit-operation fast path."""

    name: str
    start: int
    length: int
    signed: bool
    scale: float
    offset: float
    raw_lo: int
    """Smallest raw value the receiver accepts (the DBC minimum, or the type's when none)."""
    raw_hi: int
    phys_lo: float
    """Smallest physical value the sender accepts (DBC minimum less cantools' tolerance)."""
    phys_hi: float
    values: frozenset[int] | None
    """Raw values that have a VAL_ entry, when the signal is an enum."""
    full_range: bool = True
    """The DBC range admits every raw value of the signal's type."""
    # Derived from start/length once, because the hot path reads them every frame.
    mask: int = 0
    modulus: int = 0
    sign_bit: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "mask", (1 << self.length) - 1)
        object.__setattr__(self, "modulus", 1 << self.length)
        object.__setattr__(self, "sign_bit", 1 << (self.length - 1) if self.signed else 0)

    def layout_key(self) -> tuple[Any, ...]:
        return (self.start, self.length, self.signed, self.scale, self.offset, self.raw_lo, self.raw_hi)

    @classmethod
    def from_signal(cls, sig: Signal, where: str) -> _Field:
        if sig.byte_order != "little_endian":
            raise DbcError(f"{where}: signal {sig.name} must be little-endian (Intel)")
        if sig.is_float or sig.conversion.is_float:
            raise DbcError(f"{where}: signal {sig.name} must be an integer signal")
        if sig.multiplexer_ids or sig.is_multiplexer:
            raise DbcError(f"{where}: signal {sig.name} must not be multiplexed")
        scale, offset = sig.scale, sig.offset
        if scale == 0:
            raise DbcError(f"{where}: signal {sig.name} has scale 0")
        type_lo = -(1 << (sig.length - 1)) if sig.is_signed else 0
        type_hi = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
        tol = abs(scale) * _RANGE_TOLERANCE_LSB
        phys_lo = sig.minimum - tol if sig.minimum is not None else -math.inf
        phys_hi = sig.maximum + tol if sig.maximum is not None else math.inf
        # The raw values whose physical value raw*scale+offset lies in [phys_lo, phys_hi].
        a, b = (phys_lo - offset) / scale, (phys_hi - offset) / scale
        lo_f, hi_f = min(a, b), max(a, b)
        raw_lo = type_lo if math.isinf(lo_f) else max(type_lo, math.ceil(lo_f))
        raw_hi = type_hi if math.isinf(hi_f) else min(type_hi, math.floor(hi_f))
        values = frozenset(int(v) for v in sig.choices) if sig.choices else None
        return cls(
            name=sig.name,
            start=sig.start,
            length=sig.length,
            signed=sig.is_signed,
            scale=scale,
            offset=offset,
            raw_lo=raw_lo,
            raw_hi=raw_hi,
            phys_lo=phys_lo,
            phys_hi=phys_hi,
            values=values,
            full_range=(raw_lo, raw_hi) == (type_lo, type_hi),
        )


@dataclass(frozen=True)
class _Layout:
    """One kind of frame: base id, length, fields, and the DBC message it was read from."""

    kind: MessageKind
    base_id: int
    dlc: int
    fields: dict[str, _Field]
    template: DbcMessage
    template_node: int
    shipped_nodes: frozenset[int]


def default_dbc_path() -> Path:
    """Path of the shipped CAN database (package data when installed, else ./config)."""
    try:
        p = Path(str(resources.files("dad_hil.data").joinpath("dad_hil.dbc")))
        if p.is_file():
            return p
    except ModuleNotFoundError:
        pass
    return Path(__file__).resolve().parents[2] / "config" / "dad_hil.dbc"


def _attr(msg: DbcMessage, name: str, where: str) -> Any:
    attrs = msg.dbc.attributes if msg.dbc is not None else {}
    if name not in attrs:
        raise DbcError(f"{where}: message {msg.name} has no {name} attribute")
    return attrs[name].value


def _read_layouts(db: Database, where: str) -> dict[MessageKind, _Layout]:
    """Check the database against the protocol's contract and extract one layout per kind."""
    groups: dict[MessageKind, list[tuple[int, DbcMessage]]] = {k: [] for k in MessageKind}
    for msg in db.messages:
        kind_name = _attr(msg, _KIND_ATTR, where)
        try:
            kind = MessageKind[str(kind_name)]
        except KeyError:
            raise DbcError(f"{where}: message {msg.name}: unknown {_KIND_ATTR} {kind_name!r}") from None
        groups[kind].append((int(_attr(msg, _NODE_ATTR, where)), msg))
    layouts: dict[MessageKind, _Layout] = {}
    for kind, members in groups.items():
        if not members:
            raise DbcError(f"{where}: no message with {_KIND_ATTR} {kind.name}")
        node0, msg0 = min(members, key=lambda nm: nm[0])
        base = msg0.frame_id - node0
        expected = _SIGNALS[kind]
        ref: tuple[Any, ...] | None = None
        fields: dict[str, _Field] = {}
        for node, msg in members:
            w = f"{where}: message {msg.name}"
            if msg.is_extended_frame or msg.is_fd or msg.is_container:
                raise DbcError(f"{w}: must be a classical frame with an 11-bit id")
            if kind == MessageKind.SYNC and node != SYNC_NODE:
                raise DbcError(f"{w}: SYNC must have {_NODE_ATTR} {SYNC_NODE}")
            if kind != MessageKind.SYNC and not NODE_ID_MIN <= node <= NODE_ID_MAX:
                raise DbcError(f"{w}: {_NODE_ATTR} must be {NODE_ID_MIN}..{NODE_ID_MAX}, got {node}")
            if msg.frame_id - node != base:
                raise DbcError(f"{w}: id 0x{msg.frame_id:03X} is not base 0x{base:03X} + node {node}")
            if msg.length > CLASSICAL_MAX_DLC:
                raise DbcError(f"{w}: length {msg.length} exceeds {CLASSICAL_MAX_DLC} bytes")
            names = tuple(s.name for s in msg.signals)
            if sorted(names) != sorted(expected):
                raise DbcError(f"{w}: signals must be {', '.join(expected)}; got {', '.join(names)}")
            fs = {s.name: _Field.from_signal(s, w) for s in msg.signals}
            for f in fs.values():
                if f.start + f.length > 8 * msg.length:
                    raise DbcError(f"{w}: signal {f.name} does not fit in {msg.length} bytes")
                if f.values is None and not f.full_range and (kind, f.name) not in _RANGE_CHECKED:
                    raise DbcError(f"{w}: signal {f.name}: a narrowed [min|max] is not supported here")
                enum = _ENUMS.get((kind, f.name))
                if enum is not None and f.values != frozenset(int(e) for e in enum):
                    raise DbcError(f"{w}: signal {f.name} values {sorted(f.values or ())} != {enum.__name__}")
            key = (msg.length, tuple(fs[n].layout_key() for n in expected))
            if ref is None:
                ref, fields = key, fs
            elif key != ref:
                raise DbcError(f"{w}: layout differs from the other {kind.name} messages")
        layouts[kind] = _Layout(
            kind=kind,
            base_id=base,
            dlc=msg0.length,
            fields=fields,
            template=msg0,
            template_node=node0,
            shipped_nodes=frozenset(n for n, _ in members),
        )
    return layouts


def _load(dbc_path: Path) -> tuple[Database, dict[MessageKind, _Layout]]:
    try:
        db = cantools.database.load_file(str(dbc_path), database_format="dbc")
    except FileNotFoundError:
        raise DbcError(f"{dbc_path}: no such CAN database") from None
    except Exception as exc:  # cantools raises several parser error types; keep it one line
        raise DbcError(f"{dbc_path}: cannot load CAN database: {str(exc).splitlines()[0]}") from exc
    if not isinstance(db, Database):
        raise DbcError(f"{dbc_path}: not a CAN database")
    return db, _read_layouts(db, str(dbc_path))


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


# --- the protocol ----------------------------------------------------------------------------

_Decoder: TypeAlias = Callable[[int, bytes | bytearray], Parsed]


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

        # Frame id table; any two (kind, node) pairs sharing an id would make traffic ambiguous.
        self._ids: dict[MessageKind, dict[int, int]] = {k: {} for k in MessageKind}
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
            self._ids[kind][node] = fid
        self._sync_id = self._ids[MessageKind.SYNC][SYNC_NODE]
        self._command_ids = self._ids[MessageKind.COMMAND]
        self._setpoint_ids = self._ids[MessageKind.SETPOINT]
        self._feedback_ids = self._ids[MessageKind.FEEDBACK]
        self._status_ids = self._ids[MessageKind.STATUS]

        f = {k: layouts[k].fields for k in MessageKind}
        self._f_counter = f[MessageKind.SYNC]["counter"]
        self._f_command = f[MessageKind.COMMAND]["command"]
        self._f_sp_current = f[MessageKind.SETPOINT]["current_setpoint"]
        self._f_sp_cycle = f[MessageKind.SETPOINT]["cycle"]
        self._f_fb_load = f[MessageKind.FEEDBACK]["load_position"]
        self._f_fb_motor = f[MessageKind.FEEDBACK]["motor_position"]
        self._f_fb_current = f[MessageKind.FEEDBACK]["current_measured"]
        self._f_fb_cycle = f[MessageKind.FEEDBACK]["cycle"]
        self._f_fb_state = f[MessageKind.FEEDBACK]["state"]
        self._f_st_state = f[MessageKind.STATUS]["state"]
        self._f_st_fault = f[MessageKind.STATUS]["fault_code"]
        self._f_st_rx = f[MessageKind.STATUS]["rx_errors"]
        self._dlc = {k: layouts[k].dlc for k in MessageKind}

        # Enum lookups: a dict get is several times cheaper than IntEnum(value) in the hot path.
        self._commands = {int(c): c for c in Command}
        self._states = {int(s): s for s in DriveState}
        self._faults = {int(c): c for c in FaultCode}

        decoders: dict[MessageKind, _Decoder] = {
            MessageKind.SYNC: self._decode_sync,
            MessageKind.COMMAND: self._decode_command,
            MessageKind.SETPOINT: self._decode_setpoint,
            MessageKind.FEEDBACK: self._decode_feedback,
            MessageKind.STATUS: self._decode_status,
        }
        self._rx: dict[int, tuple[_Decoder, int, int, MessageKind]] = {
            fid: (decoders[kind], node, self._dlc[kind], kind) for fid, (kind, node) in owner.items()
        }
        self.database: Database = self._with_derived_messages(db)
        """The cantools database (shipped messages plus ``<KIND>_NODE<n>`` for other node ids)."""

    @classmethod
    def from_config(cls, cfg: Config, dbc_path: Path | None = None) -> Protocol:
        """The protocol for a loaded configuration: its drives' node ids and bus format.

        Raises :class:`~dad_hil.config.ConfigError` naming the file when the config's node ids do
        not fit the protocol (e.g. a DRIVE_COMMAND id landing on SYNC's), which the config's own
        validation, knowing no CAN ids, lets through.
        """
        from dad_hil.config import ConfigError  # here: at module level this file needs Config only for types

        try:
            return cls([d.node_id for d in cfg.drives], dbc_path, fd=cfg.bus.fd)
        except UsageError as exc:
            raise ConfigError(f"{cfg.source}: drives: {exc}") from exc

    def _with_derived_messages(self, db: Database) -> Database:
        """Add messages for configured node ids the DBC does not ship, so cantools decodes them."""
        added = False
        for kind, layout in self._layouts.items():
            if kind == MessageKind.SYNC:
                continue
            for node in self.node_ids:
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
        return self._dlc[kind]

    def kind_of(self, arbitration_id: int) -> tuple[MessageKind, int] | None:
        """``(kind, node)`` for one of our ids, None for a foreign id (format flags not checked)."""
        entry = self._rx.get(arbitration_id)
        return None if entry is None else (entry[3], entry[1])

    @property
    def current_lsb_a(self) -> float:
        """Setpoint current resolution in A per LSB (DBC scale)."""
        return float(self._f_sp_current.scale)

    @property
    def setpoint_range_a(self) -> tuple[float, float]:
        """The setpoint currents a drive accepts, [min, max] in A (DBC range)."""
        f = self._f_sp_current
        return (f.raw_lo * f.scale + f.offset, f.raw_hi * f.scale + f.offset)

    @property
    def load_position_bits(self) -> int:
        """Width of the wrapping load position on the wire."""
        return self._f_fb_load.length

    @property
    def motor_position_bits(self) -> int:
        """Width of the wrapping motor position on the wire."""
        return self._f_fb_motor.length

    def load_unwrapper(self, reference: int = 0) -> Unwrapper:
        """A fresh :class:`Unwrapper` for FEEDBACK load positions."""
        return Unwrapper(self._f_fb_load.length, reference)

    def motor_unwrapper(self, reference: int = 0) -> Unwrapper:
        """A fresh :class:`Unwrapper` for FEEDBACK motor positions."""
        return Unwrapper(self._f_fb_motor.length, reference)

    def quantize_current(self, current_a: float) -> float:
        """The setpoint current the drive will apply for ``current_a`` (no range check)."""
        f = self._f_sp_current
        return round((current_a - f.offset) / f.scale) * f.scale + f.offset

    # --- builders (fast path) --------------------------------------------------------------

    def _message(self, fid: int, value: int, dlc: int) -> can.Message:
        fd = self.fd
        return can.Message(
            arbitration_id=fid,
            is_extended_id=False,
            data=value.to_bytes(dlc, "little"),
            is_fd=fd,
            bitrate_switch=fd,
        )

    @staticmethod
    def _bad_node(kind: MessageKind, node: int, ids: dict[int, int]) -> ValueError:
        return ValueError(f"{kind.name}: node {node} is not a configured drive ({sorted(ids)})")

    def sync(self, counter: int) -> can.Message:
        """SYNC with the cycle ``counter`` (0..255; the caller wraps it)."""
        f = self._f_counter
        if not f.raw_lo <= counter <= f.raw_hi:
            raise ValueError(f"SYNC counter must be {f.raw_lo}..{f.raw_hi}, got {counter}")
        return self._message(self._sync_id, (int(counter) & f.mask) << f.start, self._dlc[MessageKind.SYNC])

    def command(self, node: int, command: Command) -> can.Message:
        """DRIVE_COMMAND ``command`` to drive ``node``."""
        try:
            fid = self._command_ids[node]
        except KeyError:
            raise self._bad_node(MessageKind.COMMAND, node, self._command_ids) from None
        f = self._f_command
        if command not in self._commands:
            raise ValueError(f"DRIVE_COMMAND: {command!r} is not a Command")
        return self._message(fid, (int(command) & f.mask) << f.start, self._dlc[MessageKind.COMMAND])

    def setpoint(self, node: int, current_a: float, cycle: int) -> can.Message:
        """SETPOINT of ``current_a`` amperes for drive ``node``, answering SYNC ``cycle`` (0..15).

        ``current_a`` is rounded to the nearest LSB; outside the DBC range (±10 A) it raises
        :class:`ValueError` (the controller clamps to the rig's limit before).
        """
        try:
            fid = self._setpoint_ids[node]
        except KeyError:
            raise self._bad_node(MessageKind.SETPOINT, node, self._setpoint_ids) from None
        fc, fy = self._f_sp_current, self._f_sp_cycle
        if not fc.phys_lo <= current_a <= fc.phys_hi:  # also refuses NaN
            lo, hi = self.setpoint_range_a
            raise ValueError(f"SETPOINT node {node}: {current_a} A is outside the DBC range {lo:g}..{hi:g} A")
        if not fy.raw_lo <= cycle <= fy.raw_hi:
            raise ValueError(f"SETPOINT node {node}: cycle must be {fy.raw_lo}..{fy.raw_hi}, got {cycle}")
        raw = round((current_a - fc.offset) / fc.scale)
        value = ((raw & fc.mask) << fc.start) | ((int(cycle) & fy.mask) << fy.start)
        return self._message(fid, value, self._dlc[MessageKind.SETPOINT])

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
        try:
            fid = self._feedback_ids[node]
        except KeyError:
            raise self._bad_node(MessageKind.FEEDBACK, node, self._feedback_ids) from None
        fl, fm, fc, fy, fs = (
            self._f_fb_load,
            self._f_fb_motor,
            self._f_fb_current,
            self._f_fb_cycle,
            self._f_fb_state,
        )
        if not fc.phys_lo <= current_a <= fc.phys_hi:
            raise ValueError(f"FEEDBACK node {node}: measured current {current_a} A is not representable")
        if not fy.raw_lo <= cycle <= fy.raw_hi:
            raise ValueError(f"FEEDBACK node {node}: cycle must be {fy.raw_lo}..{fy.raw_hi}, got {cycle}")
        if state not in self._states:
            raise ValueError(f"FEEDBACK node {node}: {state!r} is not a DriveState")
        raw_c = round((current_a - fc.offset) / fc.scale)
        value = (
            ((int(load_counts) & fl.mask) << fl.start)
            | ((int(motor_counts) & fm.mask) << fm.start)
            | ((raw_c & fc.mask) << fc.start)
            | ((int(cycle) & fy.mask) << fy.start)
            | ((int(state) & fs.mask) << fs.start)
        )
        return self._message(fid, value, self._dlc[MessageKind.FEEDBACK])

    def status(self, node: int, state: DriveState, fault: FaultCode, rx_errors: int) -> can.Message:
        """STATUS heartbeat of drive ``node``; ``rx_errors`` (>= 0) wraps on the wire."""
        try:
            fid = self._status_ids[node]
        except KeyError:
            raise self._bad_node(MessageKind.STATUS, node, self._status_ids) from None
        fs, ff, fr = self._f_st_state, self._f_st_fault, self._f_st_rx
        if state not in self._states:
            raise ValueError(f"STATUS node {node}: {state!r} is not a DriveState")
        if fault not in self._faults:
            raise ValueError(f"STATUS node {node}: {fault!r} is not a FaultCode")
        if rx_errors < 0:
            raise ValueError(f"STATUS node {node}: rx_errors must be >= 0, got {rx_errors}")
        value = (
            ((int(state) & fs.mask) << fs.start)
            | ((int(fault) & ff.mask) << ff.start)
            | ((int(rx_errors) & fr.mask) << fr.start)
        )
        return self._message(fid, value, self._dlc[MessageKind.STATUS])

    # --- parser (fast path) ----------------------------------------------------------------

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
        decoder, node, dlc, kind = entry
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
        return decoder(node, data)

    @staticmethod
    def _raw(value: int, f: _Field) -> int:
        raw = (value >> f.start) & f.mask
        if raw & f.sign_bit:
            raw -= f.modulus
        return raw

    @staticmethod
    def _out_of_range(kind: str, node: int, f: _Field, raw: int) -> ProtocolError:
        phys = raw * f.scale + f.offset
        lo, hi = f.raw_lo * f.scale + f.offset, f.raw_hi * f.scale + f.offset
        return ProtocolError(f"{kind} node {node}: {f.name} {phys:g} out of range {lo:g}..{hi:g}")

    def _decode_sync(self, node: int, data: bytes | bytearray) -> SyncFrame:
        return SyncFrame(node, self._raw(int.from_bytes(data, "little"), self._f_counter))

    def _decode_command(self, node: int, data: bytes | bytearray) -> CommandFrame:
        raw = self._raw(int.from_bytes(data, "little"), self._f_command)
        cmd = self._commands.get(raw)
        if cmd is None:
            raise ProtocolError(f"DRIVE_COMMAND node {node}: command {raw} is not defined")
        return CommandFrame(node, cmd)

    def _decode_setpoint(self, node: int, data: bytes | bytearray) -> SetpointFrame:
        v = int.from_bytes(data, "little")
        fc, fy = self._f_sp_current, self._f_sp_cycle
        raw = (v >> fc.start) & fc.mask
        if raw & fc.sign_bit:
            raw -= fc.modulus
        if not fc.raw_lo <= raw <= fc.raw_hi:
            raise self._out_of_range("SETPOINT", node, fc, raw)
        return SetpointFrame(node, raw * fc.scale + fc.offset, (v >> fy.start) & fy.mask)

    def _decode_feedback(self, node: int, data: bytes | bytearray) -> FeedbackFrame:
        v = int.from_bytes(data, "little")
        fl, fm, fc, fy, fs = (
            self._f_fb_load,
            self._f_fb_motor,
            self._f_fb_current,
            self._f_fb_cycle,
            self._f_fb_state,
        )
        load = (v >> fl.start) & fl.mask
        if load & fl.sign_bit:
            load -= fl.modulus
        motor = (v >> fm.start) & fm.mask
        if motor & fm.sign_bit:
            motor -= fm.modulus
        cur = (v >> fc.start) & fc.mask
        if cur & fc.sign_bit:
            cur -= fc.modulus
        state = self._states.get((v >> fs.start) & fs.mask)
        if state is None:
            raise ProtocolError(f"FEEDBACK node {node}: state {(v >> fs.start) & fs.mask} is not defined")
        return FeedbackFrame(node, load, motor, cur * fc.scale + fc.offset, (v >> fy.start) & fy.mask, state)

    def _decode_status(self, node: int, data: bytes | bytearray) -> StatusFrame:
        v = int.from_bytes(data, "little")
        fs, ff, fr = self._f_st_state, self._f_st_fault, self._f_st_rx
        state = self._states.get((v >> fs.start) & fs.mask)
        if state is None:
            raise ProtocolError(f"STATUS node {node}: state {(v >> fs.start) & fs.mask} is not defined")
        fault = self._faults.get((v >> ff.start) & ff.mask)
        if fault is None:
            raise ProtocolError(f"STATUS node {node}: fault_code {(v >> ff.start) & ff.mask} is not defined")
        return StatusFrame(node, state, fault, (v >> fr.start) & fr.mask)


# --- module-level quantization of the shipped database ---------------------------------------


def _shipped_setpoint_field() -> _Field:
    _, layouts = _load(default_dbc_path())
    return layouts[MessageKind.SETPOINT].fields["current_setpoint"]


_SP: Final = _shipped_setpoint_field()
CURRENT_LSB_A: Final[float] = float(_SP.scale)
"""Setpoint current resolution of the shipped DBC, A per LSB (0.001)."""
SETPOINT_MIN_A: Final[float] = _SP.raw_lo * _SP.scale + _SP.offset
"""Smallest setpoint a drive accepts (shipped DBC), A."""
SETPOINT_MAX_A: Final[float] = _SP.raw_hi * _SP.scale + _SP.offset
"""Largest setpoint a drive accepts (shipped DBC), A."""


def quantize_current(a: float) -> float:
    """The current a drive applies for setpoint ``a`` A under the shipped DBC: round to the LSB.

    Same arithmetic as the SETPOINT encoder and cantools (ties to even); no range check, so
    the offline simulator clamps first, as the controller does.
    """
    return round((a - _SP.offset) / _SP.scale) * _SP.scale + _SP.offset
