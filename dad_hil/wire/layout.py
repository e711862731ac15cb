"""The one reading of a CAN database's bit layout: where each signal sits in a frame and how it scales.

Every piece of dad-hil that packs or unpacks frame payloads works from the layouts made here: the
real-time :class:`~dad_hil.wire.protocol.Protocol` (one frame at a time), the log decoder
:class:`~dad_hil.logs.decode.VectorDecoder` (millions of frames per numpy pass) and the bus-load
model (frame lengths). A :class:`SignalLayout` is built once from a cantools signal and holds, for
that signal, its placement (start bit, length, byte order), signedness, scale and offset and the
range a receiver accepts; a :class:`MessageLayout` holds a message's id, length and signals.

Everything works on the payload read as **one little-endian 64-bit word** (byte 0 in bits 0-7;
bytes past the frame's length are 0), so a classical frame is one Python int or one ``uint64``:

* scalar, for the real-time path: :meth:`SignalLayout.get` / :meth:`SignalLayout.put` and
  :meth:`MessageLayout.unpack` / :meth:`MessageLayout.pack` -- plain int shifts and masks that were
  precomputed here (``shift``, ``mask``, ``sign_bit``), so a caller with a hotter loop of its own
  can read them directly;
* vectorised, for log decode: :meth:`SignalLayout.raw`, :meth:`SignalLayout.valid` and
  :meth:`SignalLayout.physical` over arrays of words.

A little-endian (Intel) signal is one run of bits in that word. A big-endian (Motorola) signal is
not: its bytes run the other way, so it is kept as a few *pieces* (one per byte it touches), each a
``(word shift, mask, value shift)``; both paths assemble the pieces. Quantisation and the range
test follow cantools (``round`` of ``(value - offset) / scale``, ties to even; a physical value is
accepted within 1e-6 LSB of ``[min|max]``), so a frame we build is the frame cantools builds and
the tests check both paths against cantools' ``encode_message`` / ``decode_message``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
from cantools.database.can import Message as DbcMessage
from cantools.database.can.signal import Signal
from numpy.typing import NDArray

from dad_hil.errors import DadHilError

__all__ = [
    "RANGE_TOLERANCE_LSB",
    "WORD_BYTES",
    "DbcError",
    "MessageLayout",
    "SignalLayout",
]

WORD_BYTES: Final = 8
"""A payload word is 8 bytes: every layout here fits a classical CAN frame."""
RANGE_TOLERANCE_LSB: Final = 1e-6
"""cantools accepts a physical value this many LSBs beyond [min, max] when encoding (float slack);
the layouts use the same tolerance for sending and receiving, so all agree on what is in range."""

_WORD_BITS: Final = 8 * WORD_BYTES


class DbcError(DadHilError, ValueError):
    """The CAN database does not describe the dad-hil protocol (missing/odd message or signal)."""


def _pieces(sig: Signal) -> tuple[tuple[int, int, int], ...]:
    """``(word shift, mask, value shift)`` runs placing ``sig``'s bits in the little-endian word.

    cantools numbers a bit ``8 * byte + bit`` (bit 0 = least significant of its byte), the same
    as its position in the word. An Intel signal's value bit ``i`` is at ``start + i``; a Motorola
    signal's ``start`` is its most significant bit and lower bits continue down the byte, then at
    the top of the next byte.
    """
    if sig.byte_order == "little_endian":
        at = [sig.start + i for i in range(sig.length)]
    else:
        at = []
        pos = sig.start
        for _ in range(sig.length):
            at.append(pos)
            pos = pos - 1 if pos % 8 else pos + 15  # next lower bit, or the MSB of the next byte
        at.reverse()  # at[i] = word bit of value bit i (LSB first)
    runs: list[tuple[int, int, int]] = []
    first = 0
    for i in range(1, sig.length + 1):
        if i == sig.length or at[i] != at[i - 1] + 1:
            runs.append((at[first], (1 << (i - first)) - 1, first))
            first = i
    return tuple(runs)


@dataclass(frozen=True)
class SignalLayout:
    """One signal's placement, scaling and receiver range, read once from a cantools signal."""

    name: str
    start: int
    """The DBC start bit (cantools numbering: Intel the LSB, Motorola the MSB)."""
    length: int
    byte_order: str
    """``"little_endian"`` (Intel) or ``"big_endian"`` (Motorola), as cantools names them."""
    signed: bool
    scale: float
    """As cantools gives it: an int for an integer scale, so physical values stay ints (as cantools')."""
    offset: float
    raw_lo: int
    """Smallest raw value the receiver accepts (the DBC minimum, or the type's when none)."""
    raw_hi: int
    phys_lo: float
    """Smallest physical value the sender accepts (DBC minimum less the float tolerance)."""
    phys_hi: float
    choices: frozenset[int] | None
    """Raw values with a VAL_ entry when the signal is an enum (others are rejected)."""
    pieces: tuple[tuple[int, int, int], ...]
    """``(word shift, mask, value shift)`` runs of the signal's bits in the payload word."""
    # Derived once, because the hot paths read them every frame.
    mask: int = field(init=False, repr=False, compare=False)
    """``2**length - 1``: the raw value's bits."""
    sign_bit: int = field(init=False, repr=False, compare=False)
    """The raw value's top bit if signed, else 0 (``raw & sign_bit`` tells a negative value)."""
    shift: int = field(init=False, repr=False, compare=False)
    """Where the raw value starts in the word: ``(word >> shift) & mask`` is it, for an Intel
    signal (one piece). -1 for a Motorola signal that spans bytes (use :meth:`get`)."""
    _choices_array: NDArray[np.int64] | None = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "mask", (1 << self.length) - 1)
        object.__setattr__(self, "sign_bit", 1 << (self.length - 1) if self.signed else 0)
        single = len(self.pieces) == 1 and self.pieces[0][2] == 0
        object.__setattr__(self, "shift", self.pieces[0][0] if single else -1)
        arr = None if self.choices is None else np.array(sorted(self.choices), np.int64)
        object.__setattr__(self, "_choices_array", arr)

    @classmethod
    def from_signal(cls, sig: Signal, where: str = "") -> SignalLayout:
        """Read a cantools signal; :class:`DbcError` (prefixed ``where``) if it is not a plain
        integer signal within the 8-byte word."""
        w = f"{where}: " if where else ""
        if sig.is_float or sig.conversion.is_float:
            raise DbcError(f"{w}signal {sig.name} must be an integer signal")
        if sig.multiplexer_ids or sig.is_multiplexer:
            raise DbcError(f"{w}signal {sig.name} must not be multiplexed")
        scale, offset = sig.scale, sig.offset
        if scale == 0:
            raise DbcError(f"{w}signal {sig.name} has scale 0")
        pieces = _pieces(sig)
        if any(not 0 <= s < _WORD_BITS or s + m.bit_length() > _WORD_BITS for s, m, _ in pieces):
            raise DbcError(f"{w}signal {sig.name} does not fit in {WORD_BYTES} bytes")
        type_lo = -(1 << (sig.length - 1)) if sig.is_signed else 0
        type_hi = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
        tol = abs(scale) * RANGE_TOLERANCE_LSB
        phys_lo = sig.minimum - tol if sig.minimum is not None else -math.inf
        phys_hi = sig.maximum + tol if sig.maximum is not None else math.inf
        # The raw values whose physical value raw*scale+offset lies in [phys_lo, phys_hi].
        a, b = (phys_lo - offset) / scale, (phys_hi - offset) / scale
        lo_f, hi_f = min(a, b), max(a, b)
        raw_lo = type_lo if math.isinf(lo_f) else max(type_lo, math.ceil(lo_f))
        raw_hi = type_hi if math.isinf(hi_f) else min(type_hi, math.floor(hi_f))
        return cls(
            name=sig.name,
            start=sig.start,
            length=sig.length,
            byte_order=sig.byte_order,
            signed=sig.is_signed,
            scale=scale,
            offset=offset,
            raw_lo=raw_lo,
            raw_hi=raw_hi,
            phys_lo=phys_lo,
            phys_hi=phys_hi,
            choices=frozenset(int(v) for v in sig.choices) if sig.choices else None,
            pieces=pieces,
        )

    # --- what the receiver accepts ------------------------------------------------------------

    @property
    def type_range(self) -> tuple[int, int]:
        """Smallest and largest raw value of the signal's type (``length`` bits, signed or not)."""
        if self.signed:
            return -(1 << (self.length - 1)), (1 << (self.length - 1)) - 1
        return 0, (1 << self.length) - 1

    @property
    def full_range(self) -> bool:
        """Whether the DBC range admits every raw value of the signal's type."""
        return (self.raw_lo, self.raw_hi) == self.type_range

    @property
    def checked(self) -> bool:
        """Whether some raw value of the signal's type is rejected (so decoding must check)."""
        return self.choices is not None or not self.full_range

    @property
    def physical_range(self) -> tuple[float, float]:
        """The physical values of the accepted raw range, ``(lowest, highest)``."""
        a, b = self.to_physical(self.raw_lo), self.to_physical(self.raw_hi)
        return (min(a, b), max(a, b))

    def accepts(self, raw: int) -> bool:
        """Whether the receiver accepts raw value ``raw`` (DBC range and enum table)."""
        return self.raw_lo <= raw <= self.raw_hi and (self.choices is None or raw in self.choices)

    # --- scalar: one frame ------------------------------------------------------------------

    def get(self, word: int) -> int:
        """The raw (sign-extended) value of this signal in the payload word ``word``."""
        if self.shift >= 0:
            raw = (word >> self.shift) & self.mask
        else:
            raw = 0
            for shift, mask, at in self.pieces:
                raw |= ((word >> shift) & mask) << at
        return raw - (self.sign_bit << 1) if raw & self.sign_bit else raw

    def put(self, raw: int) -> int:
        """The word bits of raw value ``raw`` (two's complement, wrapped to ``length`` bits), to OR in."""
        raw &= self.mask
        if self.shift >= 0:
            return raw << self.shift
        bits = 0
        for shift, mask, at in self.pieces:
            bits |= ((raw >> at) & mask) << shift
        return bits

    def to_physical(self, raw: int) -> float:
        """``raw * scale + offset``: cantools' decode (an int when scale and offset are)."""
        return raw * self.scale + self.offset

    def to_raw(self, value: float) -> int:
        """The raw value for physical ``value``, rounded to nearest (ties to even) as cantools does."""
        delta = value - self.offset
        if isinstance(delta, int) and isinstance(self.scale, int):
            # cantools divides exactly when it can, so a large integer keeps every bit.
            quotient, remainder = divmod(delta, self.scale)
            if remainder == 0:
                return quotient
        return round(delta / self.scale)

    # --- vectorised: many frames --------------------------------------------------------------

    def raw(self, words: NDArray[np.uint64]) -> NDArray[np.int64]:
        """The raw (integer) values of this signal in each 64-bit little-endian payload word."""
        if self.shift >= 0:
            raw = ((words >> np.uint64(self.shift)) & np.uint64(self.mask)).astype(np.int64)
        else:
            raw = np.zeros(len(words), np.int64)
            for shift, mask, at in self.pieces:
                part = ((words >> np.uint64(shift)) & np.uint64(mask)).astype(np.int64)
                raw |= part << np.int64(at)
        if self.signed:
            sign = np.int64(self.sign_bit)
            # two's complement: subtract 2^length where the sign bit is set, without a branch
            raw -= (raw & sign) << np.int64(1)
        return raw

    def physical(self, raw: NDArray[np.signedinteger[Any]]) -> NDArray[np.float64]:
        """``raw·scale + offset``, the same float arithmetic as cantools' decode."""
        return np.asarray(raw * float(self.scale) + float(self.offset), dtype=np.float64)

    def valid(self, raw: NDArray[np.int64]) -> NDArray[np.bool_]:
        """Which raw values the receiver accepts (DBC range and enum table)."""
        ok = (raw >= self.raw_lo) & (raw <= self.raw_hi)
        if self._choices_array is not None:
            ok &= np.isin(raw, self._choices_array)
        return ok


@dataclass(frozen=True)
class MessageLayout:
    """One message: its name, CAN id, payload length and signal layouts."""

    name: str
    frame_id: int
    dlc: int
    """Payload length in bytes."""
    signals: tuple[SignalLayout, ...]

    @classmethod
    def from_message(cls, msg: DbcMessage, where: str = "") -> MessageLayout:
        """Read a cantools message; :class:`DbcError` if a signal is not plain or leaves the frame."""
        w = f"{where}: message {msg.name}" if where else f"message {msg.name}"
        if msg.length > WORD_BYTES:
            raise DbcError(f"{w}: length {msg.length} exceeds {WORD_BYTES} bytes")
        signals = tuple(SignalLayout.from_signal(s, w) for s in msg.signals)
        for s in signals:
            if any(sh + m.bit_length() > 8 * msg.length for sh, m, _ in s.pieces):
                raise DbcError(f"{w}: signal {s.name} does not fit in {msg.length} bytes")
        return cls(msg.name, msg.frame_id, msg.length, signals)

    def signal(self, name: str) -> SignalLayout:
        """The signal called ``name``."""
        for s in self.signals:
            if s.name == name:
                return s
        raise KeyError(f"{self.name} has no signal {name}")

    @staticmethod
    def word(data: bytes | bytearray) -> int:
        """The payload as the little-endian word the layouts address."""
        return int.from_bytes(data, "little")

    def payload(self, word: int) -> bytes:
        """The ``dlc`` payload bytes of ``word``."""
        return word.to_bytes(self.dlc, "little")

    def unpack(self, word: int) -> dict[str, int]:
        """Every signal's raw value in ``word``, by name."""
        return {s.name: s.get(word) for s in self.signals}

    def pack(self, raw: Mapping[str, int] | Sequence[int]) -> int:
        """The word carrying raw values ``raw`` (by name, or one per signal in order); others 0."""
        if isinstance(raw, Mapping):
            return _or(s.put(raw[s.name]) for s in self.signals if s.name in raw)
        return _or(s.put(r) for s, r in zip(self.signals, raw, strict=True))


def _or(parts: Any) -> int:
    word = 0
    for p in parts:
        word |= p
    return word
