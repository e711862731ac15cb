"""ODrive "CAN Simple" frames (firmware 0.5.x), both directions: ids, payloads, error names, DBC.

ODrive's own CAN protocol is not CANopen: every frame of an axis has the 11-bit id
``node_id << 5 | cmd_id`` (node ids 0..63), all payloads are little-endian and 8 bytes long in
ODrive's published database (``odrive-cansimple.dbc`` of firmware 0.5.6). The commands this
project uses, with the layouts of that protocol description:

======  ======================  =========  ==================================================
cmd     name                    direction  payload (byte offset: type)
======  ======================  =========  ==================================================
0x01    Heartbeat               axis ->    0: axis_error u32, 4: axis_state u8, 5: motor error
                                           flag u8, 6: encoder error flag u8, 7: controller
                                           error flag (bit 0) / trajectory done (bit 7) u8
0x03    Get_Motor_Error         axis ->    0: motor_error u64 (asked by an RTR frame)
0x04    Get_Encoder_Error       axis ->    0: encoder_error u32 (asked by an RTR frame)
0x07    Set_Axis_State          -> axis    0: requested axis state u32
0x09    Get_Encoder_Estimates   axis ->    0: pos_estimate f32 [turns], 4: vel_estimate f32
                                           [turns/s] (cyclic at encoder_rate_ms, or by RTR)
0x0B    Set_Controller_Mode     -> axis    0: control_mode i32, 4: input_mode i32
0x0E    Set_Input_Torque        -> axis    0: input_torque f32 [N·m at the motor]
0x14    Get_Iq                  axis ->    0: iq_setpoint f32 [A], 4: iq_measured f32 [A] (RTR)
0x18    Clear_Errors            -> axis    (no data)
======  ======================  =========  ==================================================

:func:`odrive_database` builds the same layouts as a cantools database (``config/odrive.dbc``
is its text for axes 0 and 1; a test holds the file equal to it and cross-checks encode and
decode against the struct packing here), so the controller, the emulator, the shipped DBC and
the log reader share one definition.

Quantisation (what ``simulate`` applies for ``profile: odrive``, :func:`wire_current`): the
setpoint is a float32 torque at the motor, so the current an axis applies is
``float32(i·K_t) / K_t``; the positions are float32 turns of the motor encoder, read back as
whole counts ``round(turns · cpr)`` (exact below 2^23 counts); Iq is a float32.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Final

import numpy as np

if TYPE_CHECKING:
    from cantools.database.can import Database

__all__ = [
    "AXIS_ERRORS",
    "CLEAR_ERRORS",
    "ENCODER_ERRORS",
    "ENCODER_ESTIMATES",
    "GET_ENCODER_ERROR",
    "GET_IQ",
    "GET_MOTOR_ERROR",
    "HEARTBEAT",
    "IQ_POLL_CYCLES",
    "MAX_NODE_ID",
    "MOTOR_ERRORS",
    "SET_AXIS_STATE",
    "SET_CONTROLLER_MODE",
    "SET_INPUT_TORQUE",
    "USED_COMMANDS",
    "AxisState",
    "ControlMode",
    "Heartbeat",
    "InputMode",
    "error_names",
    "frame_id",
    "load_counts_from_motor",
    "odrive_database",
    "split_id",
    "wire_current",
]

HEARTBEAT: Final = 0x01
GET_MOTOR_ERROR: Final = 0x03
GET_ENCODER_ERROR: Final = 0x04
SET_AXIS_STATE: Final = 0x07
ENCODER_ESTIMATES: Final = 0x09
SET_CONTROLLER_MODE: Final = 0x0B
SET_INPUT_TORQUE: Final = 0x0E
GET_IQ: Final = 0x14
CLEAR_ERRORS: Final = 0x18
IQ_POLL_CYCLES: Final = 10
"""The controller asks each axis for Get_Iq (an RTR) every this many cycles, in the cycle's
first slot: Iq is not cyclic in firmware 0.5.x, and asking every cycle would take about 38 % of
a 1 Mbit/s bus at 1 kHz. The law does not read it (the measured current is for the record)."""
USED_COMMANDS: Final = (
    HEARTBEAT,
    GET_MOTOR_ERROR,
    GET_ENCODER_ERROR,
    SET_AXIS_STATE,
    ENCODER_ESTIMATES,
    SET_CONTROLLER_MODE,
    SET_INPUT_TORQUE,
    GET_IQ,
    CLEAR_ERRORS,
)
"""The commands dad-hil sends or reads (their ids must not be another node's on a mixed bus)."""
MAX_NODE_ID: Final = 0x3F
"""Six bits of node id above the five of the command id."""
DLC: Final = 8
"""Every message of ODrive's published database is 8 bytes long (Clear_Errors: 0)."""

_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_I32X2 = struct.Struct("<ii")
_F32 = struct.Struct("<f4x")
_F32X2 = struct.Struct("<ff")
_HEARTBEAT = struct.Struct("<IBBBB")


class AxisState(enum.IntEnum):
    """ODrive ``AxisState`` (Heartbeat byte 4, Set_Axis_State)."""

    UNDEFINED = 0
    IDLE = 1
    STARTUP_SEQUENCE = 2
    FULL_CALIBRATION_SEQUENCE = 3
    MOTOR_CALIBRATION = 4
    ENCODER_INDEX_SEARCH = 6
    ENCODER_OFFSET_CALIBRATION = 7
    CLOSED_LOOP_CONTROL = 8
    LOCKIN_SPIN = 9
    ENCODER_DIR_FIND = 10
    HOMING = 11


class ControlMode(enum.IntEnum):
    """ODrive ``ControlMode`` (Set_Controller_Mode bytes 0-3)."""

    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(enum.IntEnum):
    """ODrive ``InputMode`` (Set_Controller_Mode bytes 4-7)."""

    INACTIVE = 0
    PASSTHROUGH = 1
    VEL_RAMP = 2
    POS_FILTER = 3
    TORQUE_RAMP = 6


AXIS_ERRORS: Final[Mapping[int, str]] = {
    0x1: "INVALID_STATE",
    0x40: "MOTOR_FAILED",
    0x80: "SENSORLESS_ESTIMATOR_FAILED",
    0x100: "ENCODER_FAILED",
    0x200: "CONTROLLER_FAILED",
    0x800: "WATCHDOG_TIMER_EXPIRED",
    0x1000: "MIN_ENDSTOP_PRESSED",
    0x2000: "MAX_ENDSTOP_PRESSED",
    0x4000: "ESTOP_REQUESTED",
    0x20000: "HOMING_WITHOUT_ENDSTOP",
    0x40000: "OVER_TEMP",
    0x80000: "UNKNOWN_POSITION",
}
"""Axis error bits of firmware 0.5.x."""
MOTOR_ERRORS: Final[Mapping[int, str]] = {
    0x1: "PHASE_RESISTANCE_OUT_OF_RANGE",
    0x2: "PHASE_INDUCTANCE_OUT_OF_RANGE",
    0x8: "DRV_FAULT",
    0x10: "CONTROL_DEADLINE_MISSED",
    0x80: "MODULATION_MAGNITUDE",
    0x400: "CURRENT_SENSE_SATURATION",
    0x1000: "CURRENT_LIMIT_VIOLATION",
    0x20000: "MOTOR_THERMISTOR_OVER_TEMP",
    0x40000: "FET_THERMISTOR_OVER_TEMP",
    0x80000: "TIMER_UPDATE_MISSED",
    0x100000: "CURRENT_MEASUREMENT_UNAVAILABLE",
    0x200000: "CONTROLLER_FAILED",
    0x400000: "I_BUS_OUT_OF_RANGE",
    0x800000: "BRAKE_RESISTOR_DISARMED",
    0x1000000: "SYSTEM_LEVEL",
    0x2000000: "BAD_TIMING",
}
"""Motor error bits of firmware 0.5.x (the u64's low bits that exist)."""
ENCODER_ERRORS: Final[Mapping[int, str]] = {
    0x1: "UNSTABLE_GAIN",
    0x2: "CPR_POLEPAIRS_MISMATCH",
    0x4: "NO_RESPONSE",
    0x8: "UNSUPPORTED_ENCODER_MODE",
    0x10: "ILLEGAL_HALL_STATE",
    0x20: "INDEX_NOT_FOUND_YET",
    0x40: "ABS_SPI_TIMEOUT",
    0x80: "ABS_SPI_COM_FAIL",
    0x100: "ABS_SPI_NOT_READY",
    0x200: "HALL_NOT_CALIBRATED_YET",
}
"""Encoder error bits of firmware 0.5.x."""


def error_names(bits: int, table: Mapping[int, str]) -> str:
    """``bits`` as ``NAME|NAME`` (unknown bits as hex; ``NONE`` for 0), e.g. for a refusal line."""
    if not bits:
        return "NONE"
    names = [name for bit, name in table.items() if bits & bit]
    rest = bits & ~sum(b for b in table if bits & b)
    if rest:
        names.append(f"0x{rest:X}")
    return "|".join(names)


def frame_id(node: int, cmd: int) -> int:
    """The 11-bit id of command ``cmd`` of axis ``node`` (``node << 5 | cmd``)."""
    return (node & MAX_NODE_ID) << 5 | (cmd & 0x1F)


def split_id(arbitration_id: int) -> tuple[int, int]:
    """(node id, command id) of an 11-bit CAN Simple id."""
    return arbitration_id >> 5, arbitration_id & 0x1F


def wire_current(current_a: float, kt_nm_per_a: float) -> float:
    """The current an axis applies for a setpoint of ``current_a``: the float32 torque at the
    motor ``float32(i·K_t)`` divided by ``K_t`` again (what the emulated axis computes)."""
    return float(np.float32(current_a * kt_nm_per_a)) / kt_nm_per_a


def load_counts_from_motor(motor_counts: int, load_cpr: int, motor_cpr: int, ratio: float) -> int:
    """The load angle in load-encoder counts from motor 1's counts through the gear, for a rig
    with no load encoder: floor(m · cpr_L / (cpr_M · N)), in this order of float64 operations
    (the simulator's kernel computes the same). An approximation: it holds only while motor 1's
    mesh is loaded (D-AD's preload keeps it so) and is off by the half gap α then."""
    return math.floor(float(motor_counts) * float(load_cpr) / (float(motor_cpr) * float(ratio)))


# --- payloads ----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """An axis's Heartbeat (cmd 0x01)."""

    axis_error: int
    axis_state: int
    motor_error_flag: bool = False
    encoder_error_flag: bool = False
    controller_error_flag: bool = False
    trajectory_done: bool = False

    def pack(self) -> bytes:
        """The 8 data bytes."""
        last = (1 if self.controller_error_flag else 0) | (0x80 if self.trajectory_done else 0)
        return _HEARTBEAT.pack(
            self.axis_error, self.axis_state, int(self.motor_error_flag), int(self.encoder_error_flag), last
        )

    @classmethod
    def unpack(cls, data: bytes | bytearray) -> Heartbeat:
        """From 8 data bytes (``struct.error`` when shorter)."""
        err, state, motor, encoder, last = _HEARTBEAT.unpack_from(data)
        return cls(err, state, bool(motor & 1), bool(encoder & 1), bool(last & 1), bool(last & 0x80))

    @property
    def state_name(self) -> str:
        """The axis state's name (its number when unknown)."""
        try:
            return AxisState(self.axis_state).name
        except ValueError:
            return f"state {self.axis_state}"


def pack_u32(value: int) -> bytes:
    """Set_Axis_State / Get_Encoder_Error: one u32, padded to 8 bytes."""
    return _U32.pack(value) + bytes(4)


def unpack_u32(data: bytes | bytearray) -> int:
    """The u32 at byte 0."""
    return int(_U32.unpack_from(data)[0])


def pack_u64(value: int) -> bytes:
    """Get_Motor_Error: one u64."""
    return _U64.pack(value)


def unpack_u64(data: bytes | bytearray) -> int:
    """The u64 at byte 0."""
    return int(_U64.unpack_from(data)[0])


def pack_controller_mode(control_mode: int, input_mode: int) -> bytes:
    """Set_Controller_Mode: control mode, input mode (i32 each)."""
    return _I32X2.pack(control_mode, input_mode)


def unpack_controller_mode(data: bytes | bytearray) -> tuple[int, int]:
    """(control mode, input mode)."""
    cm, im = _I32X2.unpack_from(data)
    return int(cm), int(im)


def pack_torque(torque_nm: float) -> bytes:
    """Set_Input_Torque: the float32 torque at the motor, padded to 8 bytes."""
    return _F32.pack(torque_nm)


def unpack_torque(data: bytes | bytearray) -> float:
    """The float32 torque at byte 0."""
    return float(_F32.unpack_from(data)[0])


def pack_f32_pair(a: float, b: float) -> bytes:
    """Get_Encoder_Estimates (position, velocity) / Get_Iq (setpoint, measured)."""
    return _F32X2.pack(a, b)


def unpack_f32_pair(data: bytes | bytearray) -> tuple[float, float]:
    """The two float32 of an 8-byte answer."""
    a, b = _F32X2.unpack_from(data)
    return float(a), float(b)


# --- the CAN database --------------------------------------------------------------------------

_MSG_NAMES: Final = {
    HEARTBEAT: "Heartbeat",
    GET_MOTOR_ERROR: "Get_Motor_Error",
    GET_ENCODER_ERROR: "Get_Encoder_Error",
    SET_AXIS_STATE: "Set_Axis_State",
    ENCODER_ESTIMATES: "Get_Encoder_Estimates",
    SET_CONTROLLER_MODE: "Set_Controller_Mode",
    SET_INPUT_TORQUE: "Set_Input_Torque",
    GET_IQ: "Get_Iq",
    CLEAR_ERRORS: "Clear_Errors",
}
_FROM_AXIS: Final = frozenset({HEARTBEAT, GET_MOTOR_ERROR, GET_ENCODER_ERROR, ENCODER_ESTIMATES, GET_IQ})
# (name, start bit, length, signed, float, unit, choices)
_SIGNALS: Final[dict[int, tuple[tuple[str, int, int, bool, bool, str, Mapping[int, str] | None], ...]]] = {
    HEARTBEAT: (
        ("Axis_Error", 0, 32, False, False, "", AXIS_ERRORS),
        ("Axis_State", 32, 8, False, False, "", {s.value: s.name for s in AxisState}),
        ("Motor_Error_Flag", 40, 1, False, False, "", None),
        ("Encoder_Error_Flag", 48, 1, False, False, "", None),
        ("Controller_Error_Flag", 56, 1, False, False, "", None),
        ("Trajectory_Done_Flag", 63, 1, False, False, "", None),
    ),
    GET_MOTOR_ERROR: (("Motor_Error", 0, 64, False, False, "", None),),
    GET_ENCODER_ERROR: (("Encoder_Error", 0, 32, False, False, "", None),),
    SET_AXIS_STATE: (
        ("Axis_Requested_State", 0, 32, False, False, "", {s.value: s.name for s in AxisState}),
    ),
    ENCODER_ESTIMATES: (
        ("Pos_Estimate", 0, 32, True, True, "rev", None),
        ("Vel_Estimate", 32, 32, True, True, "rev/s", None),
    ),
    SET_CONTROLLER_MODE: (
        ("Control_Mode", 0, 32, True, False, "", {m.value: m.name for m in ControlMode}),
        ("Input_Mode", 32, 32, True, False, "", {m.value: m.name for m in InputMode}),
    ),
    SET_INPUT_TORQUE: (("Input_Torque", 0, 32, True, True, "Nm", None),),
    GET_IQ: (
        ("Iq_Setpoint", 0, 32, True, True, "A", None),
        ("Iq_Measured", 32, 32, True, True, "A", None),
    ),
    CLEAR_ERRORS: (),
}


def _choices(choices: Mapping[int, str] | None) -> Any:
    """cantools' value table of a signal (an ``OrderedDict``), or None."""
    from collections import OrderedDict

    return OrderedDict(choices) if choices else None


def message_name(node: int, cmd: int) -> str:
    """The DBC message name of ``cmd`` of axis ``node`` (``Axis<node>_<name>``)."""
    return f"Axis{node}_{_MSG_NAMES[cmd]}"


def odrive_database(nodes: Iterable[int], master: str = "master", encoder: int | None = None) -> Database:
    """A cantools ``Database`` of the CAN Simple messages above for each axis in ``nodes`` and,
    with ``encoder`` (a node id), the CiA 406 load encoder's cyclic traffic: the mixed schedule."""
    from cantools.database.can import Database, Message, Node, Signal
    from cantools.database.conversion import BaseConversion

    nodes = list(nodes)
    messages = []
    for n in nodes:
        axis = f"ODrive_Axis{n}"
        for cmd, sigs in _SIGNALS.items():
            sender, receiver = (axis, master) if cmd in _FROM_AXIS else (master, axis)
            signals = [
                Signal(
                    name,
                    start,
                    length,
                    byte_order="little_endian",
                    is_signed=signed,
                    conversion=BaseConversion.factory(
                        scale=1, offset=0, choices=_choices(choices), is_float=is_float
                    ),
                    unit=unit or None,
                    receivers=[receiver],
                )
                for name, start, length, signed, is_float, unit, choices in sigs
            ]
            messages.append(
                Message(
                    frame_id=frame_id(n, cmd),
                    name=message_name(n, cmd),
                    length=0 if cmd == CLEAR_ERRORS else DLC,
                    signals=signals,
                    senders=[sender],
                )
            )
    bus_nodes = [Node(master)] + [Node(f"ODrive_Axis{n}") for n in nodes]
    if encoder is not None:
        messages += encoder_messages(encoder, master)
        bus_nodes.append(Node(f"CiA406_Encoder{encoder}"))
    return Database(messages=messages, nodes=bus_nodes)


def encoder_messages(node: int, master: str, *, sync: bool = True) -> list[Any]:
    """The CiA 406 load encoder's traffic of a mixed schedule: NMT, SYNC (unless ``sync`` is
    False: the native DBC has its own), its TPDO1 (0x6004 position value, UNSIGNED32), EMCY and
    heartbeat, and its SDO start-up's request and response (ODrive and native exports)."""
    from cantools.database.can import Message, Signal

    from dad_hil.wire.dbc_export import sdo_messages

    enc = f"CiA406_Encoder{node}"

    def sig(
        name: str, start: int, length: int, unit: str = "", choices: Mapping[int, str] | None = None
    ) -> Any:
        from cantools.database.conversion import BaseConversion

        conv = BaseConversion.factory(scale=1, offset=0, choices=_choices(choices), is_float=False)
        return Signal(name, start, length, "little_endian", False, conversion=conv, unit=unit or None)

    nmt = {0x05: "operational", 0x7F: "pre_operational", 0x04: "stopped", 0x00: "boot_up"}
    return [
        Message(
            frame_id=0x000,
            name="NMT",
            length=2,
            signals=[sig("NMT_Command", 0, 8), sig("NMT_Node", 8, 8)],
            senders=[master],
        ),
        *([Message(frame_id=0x080, name="SYNC", length=0, signals=[], senders=[master])] if sync else []),
        Message(
            frame_id=0x180 + node,
            name=f"Encoder{node}_TPDO1",
            length=4,
            signals=[sig("Position_Value", 0, 32, "counts")],
            senders=[enc],
        ),
        Message(
            frame_id=0x080 + node,
            name=f"Encoder{node}_EMCY",
            length=8,
            signals=[sig("Error_Code", 0, 16), sig("Error_Register", 16, 8)],
            senders=[enc],
        ),
        Message(
            frame_id=0x700 + node,
            name=f"Encoder{node}_Heartbeat",
            length=1,
            signals=[sig("NMT_State", 0, 8, "", nmt)],
            senders=[enc],
        ),
        *sdo_messages(f"Encoder{node}", node, enc, master),
    ]
