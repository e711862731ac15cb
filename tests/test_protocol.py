"""Tests of the wire protocol: the DBC, the fast path against cantools, the receiver's rules,
unwrapping, and a round trip over a real python-can virtual bus."""

from __future__ import annotations

import dataclasses
import itertools
import math
import random
import subprocess
import sys
import uuid
from pathlib import Path
from typing import Any

import can
import cantools
import pytest
from cantools.database.can import Database

from dad_hil.config import load_config
from dad_hil.wire.protocol import (
    CURRENT_LSB_A,
    SETPOINT_MAX_A,
    SETPOINT_MIN_A,
    Command,
    CommandFrame,
    DbcError,
    DriveState,
    ErrorFrameError,
    FaultCode,
    FeedbackFrame,
    MessageKind,
    Protocol,
    ProtocolError,
    SetpointFrame,
    StatusFrame,
    SyncFrame,
    Unwrapper,
    default_dbc_path,
    quantize_current,
)

SEED = 20240611
N_SWEEP = 3000


@pytest.fixture(scope="module")
def proto() -> Protocol:
    return Protocol([1, 2])


@pytest.fixture(scope="module")
def db() -> cantools.database.can.Database:
    """The shipped DBC loaded by cantools independently of the protocol module."""
    loaded = cantools.database.load_file(str(default_dbc_path()))
    assert isinstance(loaded, cantools.database.can.Database)
    return loaded


def _ct_decode(db: Database, frame: int | str, data: bytes | bytearray) -> dict[str, Any]:
    """cantools' own decoding of a payload: raw enum numbers, physical values."""
    return dict(db.decode_message(frame, bytes(data), decode_choices=False))  # type: ignore[arg-type]


def _data_frame(fid: int, data: bytes, **kw: object) -> can.Message:
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False, **kw)  # type: ignore[arg-type]


# --- the database itself ---------------------------------------------------------------------

# The decided frame table, written out independently of the DBC:
# (name, id, dlc, {signal: (start, length, signed)}).
FRAME_TABLE = [
    ("SYNC", 0x080, 1, {"counter": (0, 8, False)}),
    ("DRIVE_COMMAND_DRIVE1", 0x011, 1, {"command": (0, 8, False)}),
    ("DRIVE_COMMAND_DRIVE2", 0x012, 1, {"command": (0, 8, False)}),
    ("SETPOINT_DRIVE1", 0x201, 3, {"current_setpoint": (0, 16, True), "cycle": (16, 4, False)}),
    ("SETPOINT_DRIVE2", 0x202, 3, {"current_setpoint": (0, 16, True), "cycle": (16, 4, False)}),
    *[
        (
            f"FEEDBACK_DRIVE{n}",
            0x180 + n,
            8,
            {
                "load_position": (0, 16, True),
                "motor_position": (16, 24, True),
                "current_measured": (40, 16, True),
                "cycle": (56, 4, False),
                "state": (60, 4, False),
            },
        )
        for n in (1, 2)
    ],
    *[
        (
            f"STATUS_DRIVE{n}",
            0x700 + n,
            4,
            {"state": (0, 8, False), "fault_code": (8, 8, False), "rx_errors": (16, 16, False)},
        )
        for n in (1, 2)
    ],
]


def test_dbc_matches_the_frame_table(db: cantools.database.can.Database) -> None:
    assert sorted(m.name for m in db.messages) == sorted(row[0] for row in FRAME_TABLE)
    for name, fid, dlc, signals in FRAME_TABLE:
        m = db.get_message_by_name(name)
        assert (m.frame_id, m.length, m.is_extended_frame, m.is_fd) == (fid, dlc, False, False), name
        got = {s.name: (s.start, s.length, s.is_signed) for s in m.signals}
        assert got == signals, name
        assert all(s.byte_order == "little_endian" for s in m.signals), name
        assert m.comment, f"{name} has no comment"
    sp = db.get_message_by_name("SETPOINT_DRIVE1").get_signal_by_name("current_setpoint")
    assert (sp.scale, sp.minimum, sp.maximum, sp.unit) == (0.001, -10, 10, "A")
    fb = db.get_message_by_name("FEEDBACK_DRIVE2")
    assert fb.get_signal_by_name("current_measured").scale == 0.001
    assert fb.get_signal_by_name("load_position").unit == "counts"


def test_dbc_enums_match_the_python_enums(db: cantools.database.can.Database) -> None:
    def choices(msg: str, sig: str) -> dict[int, str]:
        c = db.get_message_by_name(msg).get_signal_by_name(sig).choices
        assert c is not None
        return {int(k): str(v) for k, v in c.items()}

    def members(enum: type[Command] | type[DriveState] | type[FaultCode]) -> dict[int, str]:
        return {int(e): e.name for e in enum}

    for n in (1, 2):
        assert choices(f"DRIVE_COMMAND_DRIVE{n}", "command") == members(Command)
        assert choices(f"FEEDBACK_DRIVE{n}", "state") == members(DriveState)
        assert choices(f"STATUS_DRIVE{n}", "state") == members(DriveState)
        assert choices(f"STATUS_DRIVE{n}", "fault_code") == members(FaultCode)


def test_protocol_reads_ids_and_lengths_from_the_dbc(proto: Protocol) -> None:
    assert proto.frame_id(MessageKind.SYNC) == 0x080
    assert [proto.frame_id(MessageKind.COMMAND, n) for n in (1, 2)] == [0x011, 0x012]
    assert [proto.frame_id(MessageKind.SETPOINT, n) for n in (1, 2)] == [0x201, 0x202]
    assert [proto.frame_id(MessageKind.FEEDBACK, n) for n in (1, 2)] == [0x181, 0x182]
    assert [proto.frame_id(MessageKind.STATUS, n) for n in (1, 2)] == [0x701, 0x702]
    assert {k: proto.dlc(k) for k in MessageKind} == {
        MessageKind.SYNC: 1,
        MessageKind.COMMAND: 1,
        MessageKind.SETPOINT: 3,
        MessageKind.FEEDBACK: 8,
        MessageKind.STATUS: 4,
    }
    assert proto.kind_of(0x182) == (MessageKind.FEEDBACK, 2)
    assert proto.kind_of(0x183) is None
    assert CURRENT_LSB_A == proto.current_lsb_a == 0.001
    assert (SETPOINT_MIN_A, SETPOINT_MAX_A) == proto.setpoint_range_a == (-10.0, 10.0)
    assert (proto.load_position_bits, proto.motor_position_bits) == (16, 24)


def test_from_config_uses_the_configured_drives() -> None:
    cfg = load_config()
    p = Protocol.from_config(cfg)
    assert p.node_ids == tuple(d.node_id for d in cfg.drives)
    assert p.fd == cfg.bus.fd


def test_an_edited_dbc_that_breaks_the_contract_is_refused(tmp_path: Path) -> None:
    text = default_dbc_path().read_text()
    cases = {
        "big_endian": (
            text.replace("current_setpoint : 0|16@1-", "current_setpoint : 7|16@0-"),
            "must be little-endian",
        ),
        "missing_signal": (
            text.replace(' SG_ cycle : 16|4@1+ (1,0) [0|15] "" DRIVE2\n', ""),
            "signals must be current_setpoint, cycle",
        ),
        "enum_mismatch": (
            text.replace('VAL_ 1794 state 2 "FAULT" 1', 'VAL_ 1794 state 3 "OTHER" 2 "FAULT" 1'),
            "!= DriveState",
        ),
        "id_not_base_plus_node": (
            text.replace("BO_ 514 SETPOINT_DRIVE2", "BO_ 515 SETPOINT_DRIVE2").replace(" 514 ", " 515 "),
            "is not base 0x200 + node 2",
        ),
        "no_kind_attribute": (
            text.replace('BA_ "DadKind" BO_ 128 "SYNC";\n', "").replace('BA_DEF_DEF_ "DadKind" "";\n', ""),
            "SYNC has no DadKind attribute",
        ),
        "narrowed_range": (
            text.replace("SG_ cycle : 56|4@1+ (1,0) [0|15]", "SG_ cycle : 56|4@1+ (1,0) [0|9]"),
            "narrowed [min|max] is not supported",
        ),
    }
    for name, (bad, reason) in cases.items():
        assert bad != text, name
        p = tmp_path / f"{name}.dbc"
        p.write_text(bad)
        with pytest.raises(DbcError) as err:
            Protocol([1, 2], p)
        assert reason in str(err.value), (name, str(err.value))
        assert "\n" not in str(err.value), name
    with pytest.raises(DbcError, match="no such CAN database"):
        Protocol([1, 2], tmp_path / "missing.dbc")


# --- node ids ---------------------------------------------------------------------------------


def test_other_node_ids_derive_from_the_same_layout(db: cantools.database.can.Database) -> None:
    p = Protocol([3, 127])
    assert p.frame_id(MessageKind.SETPOINT, 3) == 0x203
    assert p.frame_id(MessageKind.FEEDBACK, 127) == 0x1FF
    assert p.frame_id(MessageKind.STATUS, 127) == 0x77F
    assert p.frame_id(MessageKind.COMMAND, 3) == 0x013
    msg = p.feedback(127, -123, 4567, -1.5, 9, DriveState.ENABLED)
    assert msg.arbitration_id == 0x1FF
    # The derived message decodes in cantools exactly like its node-1 template does.
    derived = _ct_decode(p.database, 0x1FF, msg.data)
    template = _ct_decode(db, "FEEDBACK_DRIVE1", msg.data)
    assert derived == template
    assert p.database.get_message_by_frame_id(0x1FF).name == "FEEDBACK_NODE127"
    assert p.parse(msg) == FeedbackFrame(127, -123, 4567, -1.5, 9, DriveState.ENABLED)
    # A node id the protocol was not built for is foreign traffic on receive, an error on send.
    assert p.parse(Protocol([1, 2]).setpoint(1, 0.5, 0)) is None
    with pytest.raises(ValueError, match="not a configured drive"):
        p.setpoint(1, 0.5, 0)


def test_node_ids_that_collide_or_do_not_exist_are_refused() -> None:
    with pytest.raises(ValueError, match="share CAN id 0x080"):
        Protocol([112, 1])  # DRIVE_COMMAND 0x010 + 112 = SYNC 0x080
    with pytest.raises(ValueError, match="must differ"):
        Protocol([2, 2])
    for bad in (0, 128, -1):
        with pytest.raises(ValueError, match=r"1\.\.127"):
            Protocol([1, bad])


# --- fast path == cantools ------------------------------------------------------------------


def _currents(rng: random.Random, lo: float, hi: float, n: int) -> list[float]:
    special = [lo, hi, 0.0, -0.0, 0.0005, -0.0005, 0.0015, -0.0025, 1e-9, hi - 1e-12, lo + 1e-12]
    lsb_multiples = [rng.randint(round(lo * 1000), round(hi * 1000)) * 0.001 for _ in range(n // 3)]
    ties = [(rng.randint(round(lo * 1000), round(hi * 1000) - 1) + 0.5) * 0.001 for _ in range(n // 6)]
    uniform = [rng.uniform(lo, hi) for _ in range(n - len(lsb_multiples) - len(ties))]
    return [c for c in special + lsb_multiples + ties + uniform if lo <= c <= hi]


def test_builders_equal_cantools_encode(proto: Protocol, db: cantools.database.can.Database) -> None:
    rng = random.Random(SEED)
    for counter in range(256):
        assert proto.sync(counter).data == db.encode_message("SYNC", {"counter": counter})
    for node, cmd in itertools.product((1, 2), Command):
        want = db.encode_message(f"DRIVE_COMMAND_DRIVE{node}", {"command": int(cmd)})
        assert proto.command(node, cmd).data == want
    for i, current in enumerate(_currents(rng, -10.0, 10.0, N_SWEEP)):
        node, cycle = 1 + i % 2, rng.randrange(16)
        msg = proto.setpoint(node, current, cycle)
        want = db.encode_message(f"SETPOINT_DRIVE{node}", {"current_setpoint": current, "cycle": cycle})
        assert (msg.arbitration_id, bytes(msg.data)) == (0x200 + node, want), current
    for i, current in enumerate(_currents(rng, -32.768, 32.767, N_SWEEP)):
        node = 1 + i % 2
        load = rng.choice([-(2**15), 2**15 - 1, 0, -1, rng.randint(-(2**15), 2**15 - 1)])
        motor = rng.choice([-(2**23), 2**23 - 1, 0, -1, rng.randint(-(2**23), 2**23 - 1)])
        cycle, state = rng.randrange(16), rng.choice(list(DriveState))
        msg = proto.feedback(node, load, motor, current, cycle, state)
        want = db.encode_message(
            f"FEEDBACK_DRIVE{node}",
            {
                "load_position": load,
                "motor_position": motor,
                "current_measured": current,
                "cycle": cycle,
                "state": int(state),
            },
        )
        assert (msg.arbitration_id, bytes(msg.data)) == (0x180 + node, want), (load, motor, current)
    for i in range(N_SWEEP):
        node = 1 + i % 2
        state, fault = rng.choice(list(DriveState)), rng.choice(list(FaultCode))
        rx = rng.choice([0, 65535, rng.randrange(65536)])
        want = db.encode_message(
            f"STATUS_DRIVE{node}", {"state": int(state), "fault_code": int(fault), "rx_errors": rx}
        )
        assert proto.status(node, state, fault, rx).data == want


def test_parse_equals_cantools_decode(proto: Protocol, db: cantools.database.can.Database) -> None:
    """Random payloads (reserved bits included) decode to the same values as cantools."""
    rng = random.Random(SEED + 1)
    for counter in range(256):
        parsed = proto.parse(_data_frame(0x080, bytes([counter])))
        assert parsed == SyncFrame(0, _ct_decode(db, 0x080, bytes([counter]))["counter"])
    checked = {MessageKind.SETPOINT: 0, MessageKind.FEEDBACK: 0, MessageKind.STATUS: 0}
    for _ in range(N_SWEEP):
        node = rng.choice((1, 2))
        # SETPOINT: any payload; in-range ones must agree with cantools, the rest are rejected.
        data = rng.randbytes(3)
        ref = _ct_decode(db, 0x200 + node, data)
        if -10.0 <= ref["current_setpoint"] <= 10.0:
            assert proto.parse(_data_frame(0x200 + node, data)) == SetpointFrame(
                node, ref["current_setpoint"], ref["cycle"]
            )
            checked[MessageKind.SETPOINT] += 1
        else:
            with pytest.raises(ProtocolError, match="out of range"):
                proto.parse(_data_frame(0x200 + node, data))
        # FEEDBACK: random payload with a defined state in the top nibble.
        raw = bytearray(rng.randbytes(8))
        raw[7] = (raw[7] & 0x0F) | (rng.choice(list(DriveState)) << 4)
        data = bytes(raw)
        ref = _ct_decode(db, 0x180 + node, data)
        assert proto.parse(_data_frame(0x180 + node, data)) == FeedbackFrame(
            node,
            ref["load_position"],
            ref["motor_position"],
            ref["current_measured"],
            ref["cycle"],
            DriveState(ref["state"]),
        )
        checked[MessageKind.FEEDBACK] += 1
        data = bytes([rng.choice(list(DriveState)), rng.choice(list(FaultCode))]) + rng.randbytes(2)
        ref = _ct_decode(db, 0x700 + node, data)
        assert proto.parse(_data_frame(0x700 + node, data)) == StatusFrame(
            node, DriveState(ref["state"]), FaultCode(ref["fault_code"]), ref["rx_errors"]
        )
        checked[MessageKind.STATUS] += 1
    # The payloads that do decode are many, and include the extremes.
    assert min(checked.values()) > N_SWEEP // 4
    for raw_sp in (-10000, 10000, 0, -1):
        data = raw_sp.to_bytes(2, "little", signed=True) + b"\x0f"
        assert proto.parse(_data_frame(0x201, data)) == SetpointFrame(1, raw_sp * 0.001, 15)


def test_round_trip_build_then_parse(proto: Protocol) -> None:
    rng = random.Random(SEED + 2)
    for current in _currents(rng, -10.0, 10.0, 500):
        frame = proto.parse(proto.setpoint(2, current, 5))
        assert isinstance(frame, SetpointFrame)
        assert frame.current_a == quantize_current(current) == proto.quantize_current(current)
        assert abs(frame.current_a - current) <= CURRENT_LSB_A / 2 + 1e-12
    for cmd in Command:
        assert proto.parse(proto.command(1, cmd)) == CommandFrame(1, cmd)


def test_quantization_rounds_to_nearest_with_ties_to_even() -> None:
    assert quantize_current(0.0004) == 0.0
    assert quantize_current(0.0006) == 0.001
    assert quantize_current(-1.2344) == -1.234
    assert quantize_current(-1.2346) == -1.235
    assert quantize_current(2.0) == 2.0
    # The same tie rule as cantools' round(); which way a printed tie such as 0.0025 goes
    # depends on its binary value, so compare against the arithmetic instead of guessing.
    for v in (0.0005, 0.0015, 0.0025, -0.0035):
        assert quantize_current(v) == round(v / 0.001) * 0.001


def test_positions_wrap_on_the_wire(proto: Protocol) -> None:
    msg = proto.feedback(1, 2**15 + 5, -(2**23) - 1, 0.0, 0, DriveState.DISABLED)
    frame = proto.parse(msg)
    assert isinstance(frame, FeedbackFrame)
    assert (frame.load_counts, frame.motor_counts) == (-(2**15) + 5, 2**23 - 1)


def test_rx_errors_wrap(proto: Protocol) -> None:
    frame = proto.parse(proto.status(2, DriveState.FAULT, FaultCode.WATCHDOG, 65536 + 7))
    assert frame == StatusFrame(2, DriveState.FAULT, FaultCode.WATCHDOG, 7)


def test_parsed_frames_are_frozen(proto: Protocol) -> None:
    frame = proto.parse(proto.sync(1))
    assert isinstance(frame, SyncFrame)
    with pytest.raises(dataclasses.FrozenInstanceError):
        frame.counter = 2  # type: ignore[misc]
    assert frame.kind is MessageKind.SYNC


# --- sender refuses what the receiver would reject -------------------------------------------


def test_builders_refuse_out_of_range_values(proto: Protocol) -> None:
    for bad in (10.001, -10.0011, 11.0, math.nan, math.inf, -math.inf):
        with pytest.raises(ValueError, match="outside the DBC range"):
            proto.setpoint(1, bad, 0)
    assert proto.parse(proto.setpoint(1, 10.0 + 1e-9, 0)) == SetpointFrame(1, 10.0, 0)
    for bad_cycle in (-1, 16):
        with pytest.raises(ValueError, match="cycle"):
            proto.setpoint(1, 0.0, bad_cycle)
        with pytest.raises(ValueError, match="cycle"):
            proto.feedback(1, 0, 0, 0.0, bad_cycle, DriveState.ENABLED)
    for bad_counter in (-1, 256):
        with pytest.raises(ValueError, match="counter"):
            proto.sync(bad_counter)
    with pytest.raises(ValueError, match="not a configured drive"):
        proto.setpoint(3, 0.0, 0)
    with pytest.raises(ValueError, match="not representable"):
        proto.feedback(1, 0, 0, 33.0, 0, DriveState.ENABLED)
    with pytest.raises(ValueError, match="not a DriveState"):
        proto.feedback(1, 0, 0, 0.0, 0, 7)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="not a Command"):
        proto.command(1, 9)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="not a FaultCode"):
        proto.status(1, DriveState.FAULT, 9, 0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=">= 0"):
        proto.status(1, DriveState.FAULT, FaultCode.NONE, -1)


# --- receiver rules ---------------------------------------------------------------------------


def _assert_rejected(proto: Protocol, msg: can.Message, match: str) -> None:
    with pytest.raises(ProtocolError, match=match) as err:
        proto.parse(msg)
    assert "\n" not in str(err.value)


def test_malformed_frames_of_our_ids_are_rejected(proto: Protocol) -> None:
    good = proto.setpoint(1, 1.0, 3)
    _assert_rejected(proto, _data_frame(0x201, bytes(good.data) + b"\x00"), "DLC 4")
    _assert_rejected(proto, _data_frame(0x181, bytes(7)), "DLC 7")
    _assert_rejected(proto, _data_frame(0x080, b""), "DLC 0")
    _assert_rejected(
        proto, can.Message(arbitration_id=0x201, is_remote_frame=True, dlc=3, is_extended_id=False), "remote"
    )
    extended = can.Message(arbitration_id=0x201, data=good.data, is_extended_id=True)
    _assert_rejected(proto, extended, "extended")
    _assert_rejected(proto, _data_frame(0x201, bytes(good.data), is_fd=True), "FD frame")
    _assert_rejected(proto, _data_frame(0x011, b"\x00"), "command 0 is not defined")
    _assert_rejected(proto, _data_frame(0x012, b"\x04"), "command 4 is not defined")
    _assert_rejected(proto, _data_frame(0x181, bytes(7) + b"\x30"), "state 3 is not defined")
    _assert_rejected(proto, _data_frame(0x701, b"\x03\x00\x00\x00"), "state 3 is not defined")
    _assert_rejected(proto, _data_frame(0x702, b"\x00\x06\x00\x00"), "fault_code 6 is not defined")
    for raw in (10001, -10001, 32767, -32768):
        data = raw.to_bytes(2, "little", signed=True) + b"\x00"
        _assert_rejected(proto, _data_frame(0x202, data), "out of range")


def test_error_frames_are_never_data(proto: Protocol) -> None:
    for fid in (0x201, 0x181, 0x080, 0x20000004, 0x123):
        err = can.Message(arbitration_id=fid, is_error_frame=True, dlc=8, data=bytes(8), is_extended_id=False)
        with pytest.raises(ErrorFrameError):
            proto.parse(err)
    assert issubclass(ErrorFrameError, ProtocolError)
    assert issubclass(ProtocolError, ValueError)


def test_foreign_frames_are_not_ours(proto: Protocol) -> None:
    assert proto.parse(_data_frame(0x123, b"\x01\x02")) is None
    assert proto.parse(_data_frame(0x183, bytes(8))) is None  # a third drive we were not told about
    assert proto.parse(can.Message(arbitration_id=0x1234567, data=b"\x00", is_extended_id=True)) is None
    assert proto.parse(can.Message(arbitration_id=0x7FF, is_remote_frame=True, is_extended_id=False)) is None


def test_reserved_setpoint_bits_are_sent_zero_and_ignored(proto: Protocol) -> None:
    msg = proto.setpoint(1, -2.5, 15)
    assert msg.data[2] >> 4 == 0
    noisy = bytes(msg.data[:2]) + bytes([msg.data[2] | 0xF0])
    assert proto.parse(_data_frame(0x201, noisy)) == SetpointFrame(1, -2.5, 15)


def test_fd_mode_sends_and_expects_fd_frames() -> None:
    fd = Protocol([1, 2], fd=True)
    msg = fd.feedback(1, 1, 2, 0.5, 3, DriveState.ENABLED)
    assert msg.is_fd and msg.bitrate_switch and not msg.is_extended_id
    assert fd.parse(msg) == FeedbackFrame(1, 1, 2, 0.5, 3, DriveState.ENABLED)
    with pytest.raises(ProtocolError, match="classical frame where CAN FD is expected"):
        fd.parse(Protocol([1, 2]).feedback(1, 1, 2, 0.5, 3, DriveState.ENABLED))


# --- unwrapping -------------------------------------------------------------------------------


@pytest.mark.parametrize("bits", [16, 24])
def test_unwrapper_recovers_multi_turn_counts(proto: Protocol, bits: int) -> None:
    rng = random.Random(SEED + bits)
    half = 1 << (bits - 1)
    truth = rng.randint(-10 * half, 10 * half)
    # The receiver knows the start only roughly (within half the range).
    unwrap = Unwrapper(bits, reference=truth + rng.randint(-half + 1, half - 1))
    assert unwrap.value is None
    lo = hi = truth
    for i in range(4000):
        if i:
            # Steps up to just below half the range each way: large, fast-reversing motion.
            truth += rng.randint(-half + 1, half - 1)
        lo, hi = min(lo, truth), max(hi, truth)
        load, motor = (truth, 0) if bits == 16 else (0, truth)
        frame = proto.parse(proto.feedback(1, load, motor, 0.0, 0, DriveState.ENABLED))
        assert isinstance(frame, FeedbackFrame)
        wire = frame.load_counts if bits == 16 else frame.motor_counts
        assert -half <= wire < half
        assert unwrap.update(wire) == truth
    assert unwrap.value == truth
    assert hi - lo > 4 * half, "the walk should have wrapped several times"


def test_unwrapper_start_and_reset(proto: Protocol) -> None:
    u = proto.load_unwrapper()
    assert u.bits == 16
    assert u.update(-5) == -5
    assert u.update(32767) == -32769  # crossed the wrap going down
    u.reset(reference=100_000)
    assert u.update(100_000 % 65536) == 100_000
    assert proto.motor_unwrapper().bits == 24
    with pytest.raises(ValueError):
        Unwrapper(1)


# --- over a real python-can bus ---------------------------------------------------------------


def test_frames_cross_a_virtual_bus(proto: Protocol) -> None:
    channel = f"dad-hil-test-{uuid.uuid4().hex}-bus"
    with (
        can.Bus(interface="virtual", channel=channel, receive_own_messages=False) as controller,
        can.Bus(interface="virtual", channel=channel, receive_own_messages=False) as drives,
    ):
        sent_down = [
            proto.command(1, Command.ENABLE),
            proto.sync(41),
            proto.setpoint(1, 1.234, 41 % 16),
            proto.setpoint(2, -0.1005, 41 % 16),
            _data_frame(0x123, b"foreign"),
        ]
        sent_up = [
            proto.feedback(1, 40000, -5_000_000, 0.999, 9, DriveState.ENABLED),
            proto.feedback(2, -3, 3, -2.0, 9, DriveState.FAULT),
            proto.status(2, DriveState.FAULT, FaultCode.OVERCURRENT, 3),
        ]
        for m in sent_down:
            controller.send(m)
        for m in sent_up:
            drives.send(m)
        got_down = [drives.recv(timeout=2.0) for _ in sent_down]
        got_up = [controller.recv(timeout=2.0) for _ in sent_up]
    assert all(m is not None for m in got_down + got_up)
    parsed_down = [proto.parse(m) for m in got_down if m is not None]
    parsed_up = [proto.parse(m) for m in got_up if m is not None]
    assert parsed_down == [
        CommandFrame(1, Command.ENABLE),
        SyncFrame(0, 41),
        SetpointFrame(1, 1.234, 9),
        SetpointFrame(2, quantize_current(-0.1005), 9),
        None,
    ]
    assert parsed_up == [
        FeedbackFrame(1, 40000 - 65536, -5_000_000, 0.999, 9, DriveState.ENABLED),
        FeedbackFrame(2, -3, 3, -2.0, 9, DriveState.FAULT),
        StatusFrame(2, DriveState.FAULT, FaultCode.OVERCURRENT, 3),
    ]


def test_cantools_cli_decodes_candump_lines(proto: Protocol) -> None:
    """Users' `candump | cantools decode our.dbc` reads our traffic."""
    msgs = [proto.setpoint(1, -1.234, 7), proto.feedback(2, 10, -20, 0.5, 3, DriveState.ENABLED)]
    lines = "".join(
        f"  vcan0  {m.arbitration_id:03X}   [{m.dlc}]  {' '.join(f'{b:02X}' for b in m.data)}\n" for m in msgs
    )
    out = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", str(default_dbc_path())],
        input=lines,
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    ).stdout
    assert "SETPOINT_DRIVE1" in out and "current_setpoint: -1.234 A" in out and "cycle: 7" in out
    assert "FEEDBACK_DRIVE2" in out and "state: ENABLED" in out and "motor_position: -20 counts" in out
