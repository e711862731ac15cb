"""The slave side of the PDOs: mapping validation, TPDO packing and RPDO unpacking.

canopen's ``LocalNode`` stores whatever a master writes to 0x1400-0x1BFF but does nothing with
it (its ``tpdo``/``rpdo`` objects are the *master's* view of a map), so the slave's PDO engine
is ours. :class:`PdoTable` is one direction (receive or transmit) of one node:

* :meth:`PdoTable.check_write` is called for every SDO write to its communication or mapping
  parameters *before* the value is stored, and refuses what CiA 301 forbids with the standard
  abort code: a new COB-ID while the PDO is valid or a 29-bit one (0x06090030), an unsupported
  transmission type (0x06090030), changing a mapping while the PDO is valid or while sub 0 is
  not 0 (0x06010000), an object that does not exist, is not mappable or is not readable (TPDO) /
  writable (RPDO) (0x06040041), a length other than the object's (0x06040043), more than 64 bits
  (0x06040042). So a master uses the CiA 301 procedure -- exactly what canopen's
  ``PdoMap.save()`` does: invalidate (COB-ID bit 31), sub 0 = 0, entries, sub 0 = n, validate.
* :meth:`PdoTable.reload` re-reads the stored configuration after such a write.
* Transmission types: TPDO 1-240 (sent on every n-th SYNC); RPDO 0-240 (synchronous: applied at
  the next SYNC) and 254/255 (asynchronous: applied on reception).

Only whole, byte-aligned objects are mapped (every mappable object here is 8, 16 or 32 bits), so
a PDO is the concatenation of its objects' little-endian encodings.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Final

from canopen import LocalNode, objectdictionary
from canopen.sdo import SdoAbortedError

from dad_hil.wire.cia402 import PdoLayout
from firmware_model.cia402 import objects as obj

__all__ = ["PdoChannel", "PdoEntry", "PdoTable"]

PDO_INVALID: Final = 1 << 31
COB_EXTENDED: Final = 1 << 29
TPDO_TRANS_TYPES: Final = frozenset(range(1, 241))
RPDO_TRANS_TYPES: Final = frozenset(range(241)) | {254, 255}


@dataclass(frozen=True)
class PdoEntry:
    """One mapped object: index, sub-index, length in bits."""

    index: int
    subindex: int
    bits: int


@dataclass
class PdoChannel:
    """One PDO as configured now."""

    number: int
    """1-based (RPDO1 = 0x1400 / 0x1600)."""
    cob_id: int
    valid: bool
    trans_type: int
    event_timer_ms: int
    entries: list[PdoEntry] = field(default_factory=list)

    @property
    def length(self) -> int:
        """Bytes of mapped data."""
        return sum(e.bits for e in self.entries) // 8

    @property
    def synchronous(self) -> bool:
        """True for transmission types 0-240 (tied to SYNC)."""
        return self.trans_type <= 240


class PdoTable:
    """The RPDOs or the TPDOs of one :class:`canopen.LocalNode` (see the module docstring)."""

    def __init__(
        self, node: LocalNode, *, receive: bool, live: dict[tuple[int, int], Callable[[], int]] | None = None
    ) -> None:
        self.node: LocalNode = node
        self.receive: bool = receive
        self.live = live or {}
        """Objects the node answers from the drive: a TPDO of only these packs with one struct."""
        self._packers: dict[int, tuple[struct.Struct, list[Callable[[], int]]] | None] = {}
        self.comm_base: int = obj.RPDO_COMM if receive else obj.TPDO_COMM
        self.map_base: int = obj.RPDO_MAP if receive else obj.TPDO_MAP
        self.channels: list[PdoChannel] = []
        self.reload()

    def owns(self, index: int) -> bool:
        """True if ``index`` is one of this table's communication or mapping parameters."""
        return any(0 <= index - base < obj.N_PDO for base in (self.comm_base, self.map_base))

    def reload(self) -> None:
        """Re-read every channel from the node's stored values."""
        self.channels = [self._read_channel(n) for n in range(1, obj.N_PDO + 1)]
        self._packers.clear()

    def pack(self, ch: PdoChannel) -> bytes:
        """A TPDO's data: its objects' present values, read through the node (live values).

        A TPDO of live objects only (the default and the master's mappings) is packed with one
        precomputed struct from the drive's values -- the same bytes as through canopen's
        ``LocalNode.get_data`` per object, at a fraction of the cost in the SYNC handler."""
        if ch.number not in self._packers:
            self._packers[ch.number] = self._packer(ch)
        fast = self._packers[ch.number]
        if fast is not None:
            codec, getters = fast
            return codec.pack(*(g() for g in getters))
        return b"".join(self.node.get_data(e.index, e.subindex) for e in ch.entries)

    def _packer(self, ch: PdoChannel) -> tuple[struct.Struct, list[Callable[[], int]]] | None:
        keys = [(e.index, e.subindex) for e in ch.entries]
        if not keys or any(k not in self.live for k in keys):
            return None
        od = self.node.object_dictionary
        types = []
        for index, sub in keys:
            var = od[index]
            var = var if isinstance(var, objectdictionary.ODVariable) else var[sub]
            types.append(int(var.data_type or 0))
        mapping = [(e.index, e.subindex, e.bits, t) for e, t in zip(ch.entries, types, strict=True)]
        try:
            codec = PdoLayout.from_mapping(ch.cob_id, mapping).codec
        except ValueError:
            return None  # not a whole-byte integer: the general path
        return codec, [self.live[k] for k in keys]

    def unpack(self, ch: PdoChannel, data: bytes) -> list[tuple[PdoEntry, bytes]]:
        """An RPDO's data split per mapped object; ValueError if it is shorter than its mapping."""
        if len(data) < ch.length:
            raise ValueError(f"RPDO{ch.number}: {len(data)} bytes, mapping needs {ch.length}")
        out = []
        offset = 0
        for e in ch.entries:
            n = e.bits // 8
            out.append((e, bytes(data[offset : offset + n])))
            offset += n
        return out

    # --- validation of SDO writes ------------------------------------------------------------

    def check_write(self, index: int, subindex: int, value: int) -> None:
        """Refuse (SdoAbortedError) a write CiA 301 forbids; see the module docstring."""
        if 0 <= index - self.comm_base < obj.N_PDO:
            self._check_comm(self.channels[index - self.comm_base], subindex, value)
        elif 0 <= index - self.map_base < obj.N_PDO:
            self._check_map(self.channels[index - self.map_base], subindex, value)

    def _check_comm(self, ch: PdoChannel, subindex: int, value: int) -> None:
        if subindex == 1:
            new_valid = not value & PDO_INVALID
            if value & COB_EXTENDED or (ch.valid and new_valid and (value & 0x7FF) != ch.cob_id):
                raise SdoAbortedError(obj.ABORT_VALUE_RANGE)
        elif subindex == 2:
            allowed = RPDO_TRANS_TYPES if self.receive else TPDO_TRANS_TYPES
            if value not in allowed:
                raise SdoAbortedError(obj.ABORT_VALUE_RANGE)

    def _check_map(self, ch: PdoChannel, subindex: int, value: int) -> None:
        if ch.valid:
            raise SdoAbortedError(obj.ABORT_UNSUPPORTED_ACCESS)
        if subindex == 0:
            if value > obj.MAX_MAPPED:
                raise SdoAbortedError(obj.ABORT_MAP_LENGTH)
            stored = [self._raw(self.map_base + ch.number - 1, s) for s in range(1, value + 1)]
            entries = [self._resolve(v) for v in stored]
            if sum(e.bits for e in entries) > 64:
                raise SdoAbortedError(obj.ABORT_MAP_LENGTH)
            return
        if self._count(ch):
            raise SdoAbortedError(obj.ABORT_UNSUPPORTED_ACCESS)
        if value:
            self._resolve(value)

    def _resolve(self, value: int) -> PdoEntry:
        """A mapping entry (index << 16 | sub << 8 | bits) checked against the dictionary."""
        entry = PdoEntry(value >> 16, (value >> 8) & 0xFF, value & 0xFF)
        od = self.node.object_dictionary
        if entry.index not in od:
            raise SdoAbortedError(obj.ABORT_NOT_MAPPABLE)
        var = od[entry.index]
        if not isinstance(var, objectdictionary.ODVariable):
            if entry.subindex not in var:
                raise SdoAbortedError(obj.ABORT_NOT_MAPPABLE)
            var = var[entry.subindex]
        usable = var.writable if self.receive else var.readable
        if not (var.pdo_mappable and usable):
            raise SdoAbortedError(obj.ABORT_NOT_MAPPABLE)
        if entry.bits != len(var):
            raise SdoAbortedError(obj.ABORT_GENERAL_PARAMETER)
        return entry

    # --- reading the stored configuration ----------------------------------------------------

    def _raw(self, index: int, subindex: int) -> int:
        return int.from_bytes(self.node.get_data(index, subindex), "little")

    def _count(self, ch: PdoChannel) -> int:
        return self._raw(self.map_base + ch.number - 1, 0)

    def _read_channel(self, number: int) -> PdoChannel:
        comm = self.comm_base + number - 1
        cob = self._raw(comm, 1)
        ch = PdoChannel(
            number=number,
            cob_id=cob & 0x7FF,
            valid=not cob & PDO_INVALID,
            trans_type=self._raw(comm, 2),
            event_timer_ms=self._raw(comm, 5),
        )
        mapping = self.map_base + number - 1
        for s in range(1, self._raw(mapping, 0) + 1):
            v = self._raw(mapping, s)
            if v:
                ch.entries.append(PdoEntry(v >> 16, (v >> 8) & 0xFF, v & 0xFF))
        return ch
