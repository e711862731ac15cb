"""CiA 402 on the wire, as the controller uses it: object numbers, units, PDO layouts, codes.

The controller's side of the CiA 402 profile (:mod:`dad_hil.loop.cia402`) configures the drives
with ``canopen`` but packs and unpacks the cyclic PDOs itself, with one precomputed
:class:`struct.Struct` per PDO (:class:`PdoLayout`, built from the mapping the master wrote):
canopen's per-message path (``PdoMap.on_message`` decoding each variable through the object
dictionary, ``PdoVariable.raw`` setters, ``PdoMap.transmit``) costs tens of microseconds per
frame in Python, a struct call about one (``benchmarks/bench_loop.py --profile cia402``).

Units. Target torque 0x6071 and torque actual 0x6077 are INTEGER16 in per mille of the motor
rated torque 0x6076 (mN·m), at the motor shaft. The law works in motor current, so one per mille
is :func:`amps_per_permille` amperes: ``rated_mnm / 1e6 / K_t``. The emulated drive, the master
and the offline simulator compute that constant with this one function and convert with one
multiplication (``permille * lsb``), so a lockstep run over the bus equals ``simulate`` bit for
bit (:func:`current_lsb_a`).

Codes. :func:`emcy_text` and :func:`sdo_abort_text` give the CiA 301 / 402 meaning of an EMCY
error code and of an SDO abort code, for the one-line messages of a safe stop or a refused
start-up.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Final

if TYPE_CHECKING:
    from dad_hil.config import Config

__all__ = [
    "ADDITIONAL_POSITION",
    "CONTROLWORD",
    "MASTER_HEARTBEAT_COB_ID",
    "MODE_CST",
    "POSITION_ACTUAL",
    "RPDO1_OBJECTS",
    "STATUSWORD",
    "TARGET_TORQUE",
    "TORQUE_ACTUAL",
    "TPDO1_OBJECTS",
    "TPDO2_OBJECTS",
    "DrivePdos",
    "PdoLayout",
    "amps_per_permille",
    "current_lsb_a",
    "emcy_codes",
    "emcy_text",
    "emulated_rated_torque_mnm",
    "encoder_tpdo",
    "object_label",
    "planned_pdos",
    "sdo_abort_text",
    "state_name",
]

# --- objects (CiA 301 / CiA 402) ---------------------------------------------------------------
DEVICE_TYPE: Final = 0x1000
COMM_CYCLE_PERIOD: Final = 0x1006
CONSUMER_HEARTBEAT: Final = 0x1016
PRODUCER_HEARTBEAT: Final = 0x1017
ABORT_CONNECTION_OPTION: Final = 0x6007
ERROR_CODE: Final = 0x603F
CONTROLWORD: Final = 0x6040
STATUSWORD: Final = 0x6041
MODES_OF_OPERATION: Final = 0x6060
MODES_DISPLAY: Final = 0x6061
POSITION_ACTUAL: Final = 0x6064
TARGET_TORQUE: Final = 0x6071
MOTOR_RATED_TORQUE: Final = 0x6076
TORQUE_ACTUAL: Final = 0x6077
ADDITIONAL_POSITION: Final = 0x60E4
ENCODER_POSITION_VALUE: Final = 0x6004
"""CiA 406 position value (UNSIGNED32): the load angle of a CiA 406 load encoder."""
SUPPORTED_MODES: Final = 0x6502

DRIVE_PROFILE_402: Final = 402
"""0x1000 bits 0-15 of a CiA 402 drive."""
MODE_CST: Final = 10
CST_SUPPORTED_BIT: Final = 1 << 9
"""0x6502 bit 9: cyclic synchronous torque supported."""

SYNC_COB_ID: Final = 0x080
EMCY_BASE: Final = 0x080
TPDO1_BASE: Final = 0x180
TPDO2_BASE: Final = 0x280
RPDO1_BASE: Final = 0x200
HEARTBEAT_BASE: Final = 0x700
SDO_TX_BASE: Final = 0x580
SDO_RX_BASE: Final = 0x600
NMT_OPERATIONAL_STATE: Final = 0x05
MASTER_NODE_ID: Final = 0x7F
"""The master's own node id: its heartbeat is 0x700 + this (what the drives' 0x1016 consume)."""
MASTER_HEARTBEAT_COB_ID: Final = HEARTBEAT_BASE + MASTER_NODE_ID
"""0x77F: the master's heartbeat (1 byte, NMT state), sent from the cycle."""
HEARTBEAT_TIMEOUT_PERIODS: Final = 3
"""A heartbeat consumer's timeout, in producer periods."""

# --- controlword commands and statusword states ------------------------------------------------
CW_DISABLE_VOLTAGE: Final = 0x0000
CW_SHUTDOWN: Final = 0x0006
CW_SWITCH_ON: Final = 0x0007
CW_ENABLE_OPERATION: Final = 0x000F
CW_FAULT_RESET: Final = 0x0080

SW_STATE_MASK: Final = 0x006F
SW_FAULT: Final = 0x0008
SW_WARNING: Final = 0x0080
_STATES: Final = (
    # (mask, value, name) in CiA 402-2's order of the statusword table
    (0x4F, 0x00, "NOT READY TO SWITCH ON"),
    (0x4F, 0x40, "SWITCH ON DISABLED"),
    (0x6F, 0x21, "READY TO SWITCH ON"),
    (0x6F, 0x23, "SWITCHED ON"),
    (0x6F, 0x27, "OPERATION ENABLED"),
    (0x6F, 0x07, "QUICK STOP ACTIVE"),
    (0x4F, 0x0F, "FAULT REACTION ACTIVE"),
    (0x4F, 0x08, "FAULT"),
)
SW_OPERATION_ENABLED: Final = 0x27


def state_name(statusword: int) -> str:
    """The CiA 402 state a statusword shows ('OPERATION ENABLED', 'FAULT', ...)."""
    for mask, value, name in _STATES:
        if statusword & mask == value:
            return name
    return f"unknown state (statusword 0x{statusword:04X})"


# --- units -------------------------------------------------------------------------------------


def amps_per_permille(rated_torque_mnm: int, torque_constant_nm_per_a: float) -> float:
    """Motor current of one per mille of the rated torque 0x6076 (mN·m): ``rated / 1e6 / K_t``.

    Everyone converts with ``permille * amps_per_permille(...)`` and this very expression, so the
    floating-point result is the same on the drive, in the master and in the simulator.
    """
    return rated_torque_mnm / 1.0e6 / torque_constant_nm_per_a


def emulated_rated_torque_mnm(torque_constant_nm_per_a: float, current_limit_a: float) -> int:
    """0x6076 of the emulated drive: the torque of the current limit, in whole mN·m (>= 1)."""
    return max(1, round(torque_constant_nm_per_a * current_limit_a * 1000.0))


def current_lsb_a(cfg: Config) -> float:
    """The current setpoint resolution a run of ``cfg`` has on the wire, in A.

    native: the DBC's 1 mA; odrive: 0.0, meaning a float32 torque at the motor (the law and the
    simulator then quantise as :func:`dad_hil.wire.odrive.wire_current`); cia402: one per mille of the emulated drive's rated torque (the
    simulator models the emulated drive; a vendor drive's 0x6076 is read at start-up instead).
    """
    from dad_hil.config import DriveProfile  # config imports nothing of the wire: no cycle
    from dad_hil.wire.protocol import CURRENT_LSB_A

    if cfg.profile is DriveProfile.ODRIVE:
        return 0.0  # a float32 torque, no fixed LSB (dad_hil.wire.odrive.wire_current)
    if cfg.profile is not DriveProfile.CIA402:
        return CURRENT_LSB_A
    motor = cfg.rig.motor
    rated = emulated_rated_torque_mnm(motor.torque_constant_nm_per_a, cfg.rig.drive.current_limit_a)
    return amps_per_permille(rated, motor.torque_constant_nm_per_a)


# --- PDO layouts -------------------------------------------------------------------------------

_STRUCT_CODES: Final = {
    # CiA 301 data type -> struct code (only whole, byte-aligned objects are mapped)
    0x0001: "?",
    0x0002: "b",
    0x0003: "h",
    0x0004: "i",
    0x0005: "B",
    0x0006: "H",
    0x0007: "I",
    0x0015: "q",
    0x001B: "Q",
}


@dataclass(frozen=True)
class PdoLayout:
    """One PDO's data as a precomputed little-endian struct: which objects, in which order."""

    cob_id: int
    objects: tuple[tuple[int, int], ...]
    """(index, subindex) of each mapped object, in mapping order."""
    codec: struct.Struct

    @classmethod
    def from_mapping(cls, cob_id: int, entries: Sequence[tuple[int, int, int, int]]) -> PdoLayout:
        """The layout of ``entries`` = (index, subindex, bits, CiA 301 data type) in order.

        ValueError for an object that is not whole bytes of a fixed-size integer type.
        """
        codes = []
        for index, sub, bits, dtype in entries:
            code = _STRUCT_CODES.get(dtype)
            if code is None or struct.calcsize("<" + code) * 8 != bits:
                raise ValueError(
                    f"0x{index:04X}:{sub}: {bits} bits of data type 0x{dtype:04X} cannot be packed"
                )
            codes.append(code)
        return cls(cob_id, tuple((i, s) for i, s, _b, _t in entries), struct.Struct("<" + "".join(codes)))

    @property
    def size(self) -> int:
        """Bytes of data."""
        return self.codec.size

    def fields(self) -> list[tuple[int, int, bool]]:
        """(byte offset, size in bytes, signed) of each mapped object, in mapping order."""
        out, offset = [], 0
        for code in self.codec.format.lstrip("<"):
            size = struct.calcsize("<" + code)
            out.append((offset, size, code.islower() and code != "?"))
            offset += size
        return out

    def position(self, index: int, subindex: int = 0) -> int:
        """Where object (index, subindex) sits in :meth:`struct.Struct.unpack`'s tuple."""
        return self.objects.index((index, subindex))


# --- the mapping the master configures ------------------------------------------------------------

RPDO1_OBJECTS: Final = ((CONTROLWORD, 0), (TARGET_TORQUE, 0))
"""RPDO1 (0x200 + node) of every drive: controlword, target torque, in this order."""
TPDO1_OBJECTS: Final = ((STATUSWORD, 0), (POSITION_ACTUAL, 0), (TORQUE_ACTUAL, 0))
"""TPDO1 (0x180 + node) of every drive: statusword, position actual, torque actual."""
TPDO2_OBJECTS: Final = ((ADDITIONAL_POSITION, 1),)
"""TPDO2 (0x280 + node) of the first drive only: the load angle (both drives latch one encoder)."""


@dataclass(frozen=True)
class DrivePdos:
    """The PDO layouts the master configures on one drive (what its DBC export and the log reader use)."""

    node_id: int
    name: str
    rpdo1: PdoLayout
    tpdo1: PdoLayout
    tpdo2: PdoLayout | None
    """The load angle: the first drive only."""


def _od_entry(od: object, index: int, sub: int) -> tuple[int, int, int, int]:
    """(index, sub, bits, data type) of object ``index:sub`` in a canopen object dictionary."""
    import canopen

    try:
        entry = od[index]  # type: ignore[index]
        var = entry if isinstance(entry, canopen.objectdictionary.ODVariable) else entry[sub]
    except KeyError:
        raise KeyError(f"0x{index:04X}:{sub}") from None
    return (index, sub, len(var), int(var.data_type or 0))  # 0: no type, refused by from_mapping


def planned_pdos(cfg: Config) -> list[DrivePdos]:
    """Per drive of ``cfg`` (config order), the layouts of the PDOs the master maps, with the data
    types of the drive's EDS: the same objects (:data:`RPDO1_OBJECTS` ...), COB-IDs and struct
    layouts the master computes from the mapping it writes. KeyError names an object the EDS
    lacks; ValueError one that cannot be packed (:meth:`PdoLayout.from_mapping`).
    """
    import canopen

    out = []
    for i, d in enumerate(cfg.drives):
        od = canopen.import_od(str(d.eds_path), d.node_id)
        n = d.node_id

        def layout(cob: int, objects: tuple[tuple[int, int], ...], od: object = od, d: Any = d) -> PdoLayout:
            try:
                return PdoLayout.from_mapping(cob, [_od_entry(od, x, s) for x, s in objects])
            except KeyError as exc:
                raise KeyError(f"{d.name}: its EDS {d.eds_path} has no object {exc.args[0]}") from None
            except ValueError as exc:
                raise ValueError(f"{d.name}: its EDS {d.eds_path}: {exc}") from None

        # The load angle: drive 1's 0x60E4:1, unless a CiA 406 encoder sends it (encoder_tpdo()).
        tpdo2 = layout(TPDO2_BASE + n, TPDO2_OBJECTS) if i == 0 and not cfg.load_encoder.present else None
        out.append(
            DrivePdos(
                n, d.name, layout(RPDO1_BASE + n, RPDO1_OBJECTS), layout(TPDO1_BASE + n, TPDO1_OBJECTS), tpdo2
            )
        )
    return out


def object_label(what: str, index: int, sub: int) -> str:
    """How a refusal names an object: ``"statusword 0x6041"``, ``"TPDO1 mapping 0x1A00:1"``."""
    return f"{what} 0x{index:04X}" + (f":{sub}" if sub else "")


def encoder_tpdo(cfg: Config) -> PdoLayout | None:
    """The CiA 406 load encoder's TPDO1 as its start-up maps it (0x6004 position value, the type
    of its EDS: UNSIGNED32), or None without one. KeyError / ValueError as :func:`planned_pdos`."""
    import canopen

    enc = cfg.load_encoder
    if not enc.present:
        return None
    od = canopen.import_od(str(enc.eds_path), enc.node_id)
    try:
        return PdoLayout.from_mapping(TPDO1_BASE + enc.node_id, [_od_entry(od, ENCODER_POSITION_VALUE, 0)])
    except KeyError as exc:
        raise KeyError(f"load_encoder: its EDS {enc.eds_path} has no object {exc.args[0]}") from None


# --- codes -------------------------------------------------------------------------------------

# The EMCY codes the emulated drive raises (firmware_model.cia402.objects re-exports these, so
# the drive and the master's one-line messages name them from this one table).
EMCY_SYNC_TIMEOUT: Final = 0x8100
"""Communication, generic: no SYNC within 1.5 x 0x1006 (the code CANopenNode uses for it)."""
EMCY_HEARTBEAT: Final = 0x8130
"""Life guard or heartbeat error: a node of 0x1016 fell silent."""
EMCY_RPDO_LENGTH: Final = 0x8210
"""PDO not processed due to length error (an RPDO shorter than its mapping)."""
EMCY_RPDO_TIMEOUT: Final = 0x8250
"""RPDO timeout: the RPDO's event timer (0x14xx sub 5, deadline monitoring) expired."""

_EMCY: Final = {
    0x0000: "error reset / no error",
    0x1000: "generic error",
    0x2310: "continuous over-current",
    0x2320: "short circuit at the outputs",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x4210: "excess temperature of the device",
    0x4310: "excess temperature of the drive",
    0x5530: "data storage error",
    0x6100: "internal software error",
    0x7121: "motor blocked",
    0x7300: "sensor error",
    0x7305: "incremental sensor 1 fault",
    EMCY_SYNC_TIMEOUT: "communication error (SYNC lost)",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    EMCY_HEARTBEAT: "life guard or heartbeat error",
    0x8140: "recovered from bus off",
    EMCY_RPDO_LENGTH: "PDO not processed due to length error",
    0x8220: "PDO length exceeded",
    EMCY_RPDO_TIMEOUT: "RPDO timeout",
    0x8400: "velocity speed controller (following error)",
    0x8611: "following error",
    0x9000: "external error",
    0xFF00: "device specific",
}


def emcy_codes() -> dict[int, str]:
    """The EMCY error codes this module names, code -> meaning (a DBC value table)."""
    return dict(_EMCY)


def emcy_text(code: int) -> str:
    """The meaning of EMCY error code ``code`` (CiA 301 / CiA 402; canopen's class as fallback)."""
    exact = _EMCY.get(code)
    if exact is not None:
        return exact
    from canopen.emcy import EmcyError

    return EmcyError(code, 0, b"", 0.0).get_desc().lower() or "unknown error code"


def sdo_abort_text(code: int) -> str:
    """The meaning of SDO abort code ``code`` (canopen's CiA 301 table)."""
    from canopen.sdo.exceptions import SdoAbortedError

    return SdoAbortedError.CODES.get(code, "unknown abort code")
