"""Tests of the layout engine (dad_hil.wire.layout) against cantools itself, on the shipped DBC and on
a small DBC with big-endian, signed, scaled and offset signals; and scalar path == vector path."""

from __future__ import annotations

import dataclasses
import random
from typing import Any

import can
import cantools
import numpy as np
import pytest
from cantools.database.can import Database
from cantools.database.errors import EncodeError

from dad_hil.logs.decode import VectorDecoder
from dad_hil.wire import protocol
from dad_hil.wire.layout import DbcError, MessageLayout, SignalLayout
from dad_hil.wire.protocol import MessageKind, Protocol, default_dbc_path, shipped_message_layouts

SEED = 20261215
N = 2000

# Motorola signals of 20, 10 and 8 bits (one across three bytes), Intel ones with scale and
# offset, an enum, and a signed byte at the top: every way a signal can sit in the word.
MIXED_DBC = """VERSION ""

NS_ :

BS_:

BU_: A

BO_ 100 MIXED: 8 A
 SG_ be_signed : 7|20@0- (0.5,-3) [-100000|100000] "" A
 SG_ be_unsigned : 19|10@0+ (1,0) [0|1023] "" A
 SG_ le_signed : 32|13@1- (0.01,2) [-38.96|42.95] "" A
 SG_ le_enum : 45|3@1+ (1,0) [0|7] "" A
 SG_ be_byte : 55|8@0+ (2,1) [1|511] "" A
 SG_ le_top : 56|8@1- (1,0) [-128|127] "" A

BO_ 101 SHORT: 3 A
 SG_ be_short : 4|9@0- (1,0) [-50|50] "" A
 SG_ le_short : 16|7@1+ (3,0) [0|381] "" A

VAL_ 100 le_enum 0 "ZERO" 1 "ONE" 5 "FIVE" ;
"""


def _mixed() -> Database:
    db = cantools.database.load_string(MIXED_DBC, database_format="dbc")
    assert isinstance(db, Database)
    return db


def _shipped() -> Database:
    db = cantools.database.load_file(str(default_dbc_path()))
    assert isinstance(db, Database)
    return db


def _databases() -> list[tuple[str, Database]]:
    return [("shipped", _shipped()), ("mixed", _mixed())]


def _type_range(sig: SignalLayout) -> tuple[int, int]:
    return sig.type_range


def _random_raw(rng: random.Random, sig: SignalLayout) -> int:
    lo, hi = _type_range(sig)
    return rng.choice([lo, hi, 0, -1 if sig.signed else 1, rng.randint(lo, hi), rng.randint(lo, hi)])


@pytest.mark.parametrize(("name", "db"), _databases())
def test_pack_equals_cantools_encode(name: str, db: Database) -> None:
    """Every signal of every message: our word from raw values == cantools' payload of their
    physical values (cantools not strict, so raw values beyond [min|max] are compared too)."""
    rng = random.Random(SEED)
    for msg in db.messages:
        layout = MessageLayout.from_message(msg)
        for _ in range(N // 4):
            raw = {s.name: _random_raw(rng, s) for s in layout.signals}
            phys = {s.name: s.to_physical(raw[s.name]) for s in layout.signals}
            want = db.encode_message(msg.name, phys, strict=False, scaling=True)
            assert layout.payload(layout.pack(raw)) == want, (name, msg.name, raw)
            # By position as well as by name.
            assert layout.pack([raw[s.name] for s in layout.signals]) == layout.pack(raw)


@pytest.mark.parametrize(("name", "db"), _databases())
def test_unpack_equals_cantools_decode(name: str, db: Database) -> None:
    rng = random.Random(SEED + 1)
    for msg in db.messages:
        layout = MessageLayout.from_message(msg)
        for _ in range(N // 4):
            data = rng.randbytes(msg.length)
            ref: dict[str, Any] = dict(db.decode_message(msg.name, data, decode_choices=False))  # type: ignore[arg-type]
            raw = layout.unpack(layout.word(data))
            got = {s.name: s.to_physical(raw[s.name]) for s in layout.signals}
            assert got == ref, (name, msg.name, data.hex())
            # Ints stay ints where cantools gives ints (integer scale and offset).
            assert {k: type(v) for k, v in got.items()} == {k: type(v) for k, v in ref.items()}


@pytest.mark.parametrize(("name", "db"), _databases())
def test_to_raw_equals_cantools_quantisation(name: str, db: Database) -> None:
    """Physical -> raw rounds as cantools does (ties to even), including exact integer division."""
    rng = random.Random(SEED + 2)
    for msg in db.messages:
        layout = MessageLayout.from_message(msg)
        for s in layout.signals:
            lo, hi = s.physical_range
            for _ in range(N // 10):
                value: float = rng.uniform(lo, hi)
                if isinstance(s.scale, int) and isinstance(s.offset, int) and rng.random() < 0.5:
                    value = rng.randint(int(lo), int(hi))
                want = msg.get_signal_by_name(s.name).conversion.numeric_scaled_to_raw(value)
                assert s.to_raw(value) == want, (name, s.name, value)


@pytest.mark.parametrize(("name", "db"), _databases())
def test_accepted_range_equals_cantools_strict_encode(name: str, db: Database) -> None:
    """A raw value is in [raw_lo, raw_hi] exactly when cantools' strict encode accepts its
    physical value, and the sender's [phys_lo, phys_hi] is the same test on physical values."""
    for msg in db.messages:
        layout = MessageLayout.from_message(msg)
        for s in layout.signals:
            t_lo, t_hi = _type_range(s)
            band = [*range(s.raw_lo - 3, s.raw_lo + 4), *range(s.raw_hi - 3, s.raw_hi + 4)]
            for raw in (r for r in band if t_lo <= r <= t_hi):
                phys = s.to_physical(raw)
                values = {o.name: o.to_physical(o.raw_lo) for o in layout.signals}
                values[s.name] = phys
                try:
                    db.encode_message(msg.name, values, strict=True)
                    accepted = True
                except EncodeError:
                    accepted = False
                assert (s.raw_lo <= raw <= s.raw_hi) == accepted, (name, s.name, raw)
                assert (s.phys_lo <= phys <= s.phys_hi) == accepted, (name, s.name, phys)


@pytest.mark.parametrize(("name", "db"), _databases())
def test_scalar_and_vector_paths_agree(name: str, db: Database) -> None:
    rng = np.random.default_rng(SEED + 3)
    for msg in db.messages:
        layout = MessageLayout.from_message(msg)
        payloads = rng.integers(0, 256, (N, 8), dtype=np.uint8)
        payloads[:, msg.length :] = 0  # bytes past the frame's length are 0 in a word
        words = payloads.view("<u8").reshape(N)
        for s in layout.signals:
            raw = s.raw(words)
            scalar = [s.get(int(w)) for w in words]
            assert raw.tolist() == scalar, (name, s.name)
            assert s.valid(raw).tolist() == [s.accepts(r) for r in scalar], (name, s.name)
            phys = s.physical(raw)
            assert phys.tolist() == [float(s.to_physical(r)) for r in scalar], (name, s.name)
            # put() is get()'s inverse on the signal's own bits.
            assert [s.get(s.put(r)) for r in scalar] == scalar


def test_motorola_signals_are_pieces_and_intel_ones_a_shift() -> None:
    layout = MessageLayout.from_message(_mixed().get_message_by_name("MIXED"))
    be = layout.signal("be_signed")
    assert be.byte_order == "big_endian" and be.shift == -1
    assert [(shift, mask.bit_length(), at) for shift, mask, at in be.pieces] == [
        (20, 4, 0),
        (8, 8, 4),
        (0, 8, 12),
    ]
    le = layout.signal("le_signed")
    assert (le.shift, le.mask, le.sign_bit) == (32, (1 << 13) - 1, 1 << 12)
    assert layout.signal("be_byte").shift == 48  # a Motorola signal within one byte is one run
    assert layout.signal("le_enum").choices == frozenset({0, 1, 5})
    assert layout.signal("le_enum").checked and not layout.signal("le_top").checked


def test_signals_that_leave_the_frame_are_refused() -> None:
    bad = MIXED_DBC.replace("be_short : 4|9@0-", "be_short : 20|9@0-")
    db = cantools.database.load_string(bad, database_format="dbc", strict=False)
    assert isinstance(db, Database)
    with pytest.raises(DbcError, match="be_short does not fit in 3 bytes"):
        MessageLayout.from_message(db.get_message_by_name("SHORT"), "x.dbc")


def test_the_protocol_decoder_and_bus_load_share_the_layouts() -> None:
    """One reading of the DBC: Protocol's per-node layouts are the decoder's, with the DBC's
    name and id, and the same signals as the shipped kinds' (so the bus load's DLCs)."""
    proto = Protocol([1, 7])
    dec = VectorDecoder(proto)
    shipped = shipped_message_layouts()
    for kind in MessageKind:
        for node in (0,) if kind == MessageKind.SYNC else proto.node_ids:
            ours = proto.message_layout(kind, node)
            assert ours.signals is dec.layout(kind, node).signals
            assert (ours.frame_id, ours.dlc) == (proto.frame_id(kind, node), proto.dlc(kind))
            assert ours.name == proto.database.get_message_by_frame_id(ours.frame_id).name
            assert ours.signals == shipped[kind].signals
            assert ours == MessageLayout.from_message(proto.database.get_message_by_frame_id(ours.frame_id))


def test_built_frames_equal_keyword_built_messages() -> None:
    """The builders call can.Message positionally (for speed); the frame is the one the keywords
    would make, in classical and FD mode."""
    for fd in (False, True):
        proto = Protocol([1, 2], fd=fd)
        msg = proto.setpoint(2, -1.5, 9)
        want = can.Message(
            arbitration_id=0x202, is_extended_id=False, data=msg.data, is_fd=fd, bitrate_switch=fd
        )
        assert msg.equals(want, timestamp_delta=None)
        assert (msg.timestamp, msg.channel, msg.is_rx, msg.dlc, msg.is_remote_frame) == (
            0.0,
            None,
            True,
            3,
            False,
        )
        assert type(msg.data) is bytearray


def test_frame_classes_must_match_the_kind_table() -> None:
    """The parser fills frames slot by slot; a frame class it cannot fill so is refused at import."""

    @dataclasses.dataclass(frozen=True, slots=True)
    class Wrong:
        node: int
        other: int

    @dataclasses.dataclass(frozen=True, slots=True)
    class WithInit:
        node: int
        counter: int

        def __post_init__(self) -> None:
            pass

    fields = (protocol._FieldSpec("counter", "counter"),)
    with pytest.raises(TypeError, match="do not match"):
        protocol._slot_setters(protocol._KindSpec(Wrong, "X", fields))
    with pytest.raises(TypeError, match="__post_init__"):
        protocol._slot_setters(protocol._KindSpec(WithInit, "X", fields))
    frame = Protocol([1, 2]).parse(Protocol([1, 2]).sync(7))
    assert frame == protocol.SyncFrame(0, 7) and hash(frame) == hash(protocol.SyncFrame(0, 7))
