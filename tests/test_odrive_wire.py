"""The ODrive CAN Simple wire layer against the shipped ``config/odrive.dbc`` (decoded by cantools)."""

from __future__ import annotations

import struct

import cantools
import numpy as np
import pytest

from dad_hil.config import shipped_file
from dad_hil.wire import odrive as o


@pytest.fixture(scope="module")
def dbc() -> cantools.database.can.Database:
    return cantools.database.load_file(str(shipped_file("odrive.dbc")))


def test_the_shipped_dbc_is_the_one_the_wire_layer_builds(dbc: cantools.database.can.Database) -> None:
    text = shipped_file("odrive.dbc").read_text(encoding="utf-8")
    assert text == o.odrive_database([0, 1]).as_dbc_string().replace("\r\n", "\n")
    assert {m.frame_id for m in dbc.messages} == {
        o.frame_id(n, c) for n in (0, 1) for c in (1, 3, 4, 7, 9, 0x0B, 0x0E, 0x14, 0x18)
    }


def test_ids_are_node_shifted_by_five_with_the_command_below() -> None:
    assert o.frame_id(0, o.SET_INPUT_TORQUE) == 0x00E
    assert o.frame_id(1, o.ENCODER_ESTIMATES) == 0x029
    assert o.frame_id(63, o.HEARTBEAT) == 0x7E1
    assert o.split_id(0x7E1) == (63, 1)


def test_heartbeat_encodes_and_decodes_as_cantools_does(dbc: cantools.database.can.Database) -> None:
    hb = o.Heartbeat(0x800, o.AxisState.IDLE, motor_error_flag=True, trajectory_done=True)
    decoded = dbc.decode_message(o.frame_id(1, o.HEARTBEAT), hb.pack(), decode_choices=False)
    assert decoded["Axis_Error"] == 0x800 and decoded["Axis_State"] == 1
    assert decoded["Motor_Error_Flag"] == 1 and decoded["Trajectory_Done_Flag"] == 1
    assert decoded["Encoder_Error_Flag"] == 0 and decoded["Controller_Error_Flag"] == 0
    again = dbc.encode_message(o.frame_id(1, o.HEARTBEAT), decoded)
    assert o.Heartbeat.unpack(again) == hb


@pytest.mark.parametrize(
    ("cmd", "payload", "fields"),
    [
        (o.SET_INPUT_TORQUE, o.pack_torque(-0.0123), {"Input_Torque": np.float32(-0.0123)}),
        (o.ENCODER_ESTIMATES, o.pack_f32_pair(12.5, -3.25), {"Pos_Estimate": 12.5, "Vel_Estimate": -3.25}),
        (o.GET_IQ, o.pack_f32_pair(1.5, 1.25), {"Iq_Setpoint": 1.5, "Iq_Measured": 1.25}),
        (o.SET_AXIS_STATE, o.pack_u32(8), {"Axis_Requested_State": 8}),
        (o.SET_CONTROLLER_MODE, o.pack_controller_mode(1, 1), {"Control_Mode": 1, "Input_Mode": 1}),
        (o.GET_MOTOR_ERROR, o.pack_u64(1 << 40 | 0x1000), {"Motor_Error": 1 << 40 | 0x1000}),
        (o.GET_ENCODER_ERROR, o.pack_u32(0x4), {"Encoder_Error": 0x4}),
    ],
)
def test_payloads_match_the_dbc_both_ways(
    dbc: cantools.database.can.Database, cmd: int, payload: bytes, fields: dict[str, float]
) -> None:
    fid = o.frame_id(0, cmd)
    assert len(payload) == 8
    decoded = dbc.decode_message(fid, payload, decode_choices=False)
    for name, value in fields.items():
        assert decoded[name] == pytest.approx(float(value), rel=0, abs=0), name
    assert dbc.encode_message(fid, decoded) == payload


def test_torque_is_float32_and_the_applied_current_is_its_quotient() -> None:
    kt = 0.0234
    i = 1.2345678901
    torque = o.unpack_torque(o.pack_torque(i * kt))
    assert torque == float(np.float32(i * kt)) != i * kt
    assert o.wire_current(i, kt) == torque / kt
    # What the controller sends for a quantised current is the same float32 again.
    assert o.pack_torque(o.wire_current(i, kt) * kt) == o.pack_torque(i * kt)


def test_error_names_name_each_bit_and_the_unknown_rest() -> None:
    assert o.error_names(0, o.AXIS_ERRORS) == "NONE"
    assert o.error_names(0x800 | 0x40, o.AXIS_ERRORS) == "MOTOR_FAILED|WATCHDOG_TIMER_EXPIRED"
    assert o.error_names(0x4 | 1 << 30, o.ENCODER_ERRORS) == "NO_RESPONSE|0x40000000"


def test_short_payloads_raise_struct_errors() -> None:
    with pytest.raises(struct.error):
        o.Heartbeat.unpack(b"\x00\x00")
