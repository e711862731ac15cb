"""Frame-for-frame agreement of dad_hil.logs.frames with python-can's readers, and its error contract.

Every log here is written by python-can's own writers (or, for BLF object types python-can's writer does
not produce, assembled from python-can's struct layouts) and read back both through ``can.LogReader``
and through `iter_chunks`; the two must agree on every field of every frame. Damaged files must raise
`LogFormatError` with a position, and only after the frames before the damage have been yielded.
"""

from __future__ import annotations

import io
import pickle
import random
import struct
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import numpy as np
import pytest
from can.io.blf import (
    CAN_FD_MSG_64_STRUCT,
    CAN_MSG_STRUCT,
    FILE_HEADER_SIZE,
    FILE_HEADER_STRUCT,
    LOG_CONTAINER_STRUCT,
    OBJ_HEADER_BASE_STRUCT,
    OBJ_HEADER_V1_STRUCT,
    OBJ_HEADER_V2_STRUCT,
    timestamp_to_systemtime,
)

from dad_hil.errors import LogError
from dad_hil.logs.blf import iter_blf
from dad_hil.logs.candump import iter_candump
from dad_hil.logs.frames import (
    FrameChunk,
    LogFormatError,
    frames_from_messages,
    iter_chunks,
    read_chunks,
    reader_for,
)
from dad_hil.logs.text import iter_asc, iter_csv, iter_trc

CHANNELS = ["vcan0", "can1", 0, 2]


def random_messages(n: int, seed: int, fd: bool = True, errors: bool = True) -> list[can.Message]:
    """A seeded mix: standard/extended ids, DLC 0..8, remote, error, CAN FD 0..64 bytes, channels, rx/tx."""
    rnd = random.Random(seed)
    t = 1_700_000_000.0
    msgs = []
    for _ in range(n):
        t += rnd.random() * 1e-3
        ext = rnd.random() < 0.3
        arb = rnd.randrange(1 << 29) if ext else rnd.randrange(1 << 11)
        common = dict(timestamp=t, arbitration_id=arb, is_extended_id=ext, channel=rnd.choice(CHANNELS))
        kind = rnd.random()
        if errors and kind < 0.05:
            size = rnd.randrange(9)
            msgs.append(can.Message(is_error_frame=True, dlc=size, data=rnd.randbytes(size), **common))
        elif kind < 0.12:
            msgs.append(
                can.Message(is_remote_frame=True, dlc=rnd.randrange(9), is_rx=rnd.random() < 0.7, **common)
            )
        elif fd and kind < 0.35:
            size = rnd.choice([0, 1, 5, 8, 12, 16, 20, 24, 32, 48, 64])
            msgs.append(
                can.Message(
                    is_fd=True,
                    bitrate_switch=rnd.random() < 0.5,
                    error_state_indicator=rnd.random() < 0.5,
                    dlc=size,
                    data=rnd.randbytes(size),
                    is_rx=rnd.random() < 0.7,
                    **common,
                )
            )
        else:
            size = rnd.randrange(9)
            msgs.append(can.Message(dlc=size, data=rnd.randbytes(size), is_rx=rnd.random() < 0.7, **common))
    return msgs


def write_log(path: Path, msgs: list[can.Message], **kwargs: object) -> Path:
    with can.Logger(path, **kwargs) as writer:
        for msg in msgs:
            writer.on_message_received(msg)
    return path


def collect(path: Path, chunk_frames: int = 1_000_000) -> tuple[list[FrameChunk], LogFormatError | None]:
    """All chunks iter_chunks yields, and the LogFormatError it ends with (if any)."""
    chunks: list[FrameChunk] = []
    try:
        for chunk in iter_chunks(path, chunk_frames):
            chunks.append(chunk)
    except LogFormatError as exc:
        return chunks, exc
    return chunks, None


def python_can_messages(path: Path) -> tuple[list[can.Message], Exception | None]:
    """What python-can's reader yields, and the exception it stops with (if any)."""
    msgs: list[can.Message] = []
    try:
        for msg in can.LogReader(path):
            msgs.append(msg)
    except Exception as exc:
        return msgs, exc
    return msgs, None


def assert_same_frames(chunks: list[FrameChunk], reference: list[can.Message]) -> None:
    """Field-by-field comparison of every row with python-can's message."""
    ours = FrameChunk.concat(chunks)
    assert len(ours) == len(reference)
    for i, msg in enumerate(reference):
        where = f"frame {i}: {msg}"
        assert ours.timestamp[i] == msg.timestamp, where  # bit-identical, not merely within 1 µs
        assert ours.arbitration_id[i] == msg.arbitration_id, where
        assert ours.is_extended[i] == msg.is_extended_id, where
        assert ours.is_remote[i] == msg.is_remote_frame, where
        assert ours.is_error[i] == msg.is_error_frame, where
        assert ours.is_fd[i] == msg.is_fd, where
        assert ours.is_rx[i] == msg.is_rx, where
        assert ours.bitrate_switch[i] == msg.bitrate_switch, where
        assert ours.error_state_indicator[i] == msg.error_state_indicator, where
        assert ours.dlc[i] == msg.dlc, where
        assert ours.length[i] == len(msg.data), where
        assert bytes(ours.data[i, : ours.length[i]]) == bytes(msg.data), where
        assert not ours.data[i, ours.length[i] :].any(), where
        assert ours.channels[ours.channel[i]] == msg.channel, where
        assert type(ours.channels[ours.channel[i]]) is type(msg.channel), where


def assert_agrees_with_python_can(path: Path, chunk_frames: int = 1_000_000) -> list[FrameChunk]:
    chunks, error = collect(path, chunk_frames)
    assert error is None
    reference, ref_error = python_can_messages(path)
    assert ref_error is None
    assert_same_frames(chunks, reference)
    return chunks


# ---------------------------------------------------------------------------------------------- agreement


@pytest.mark.parametrize("chunk_frames", [7, 1000, 1_000_000])
def test_candump_log_agrees_with_python_can(tmp_path: Path, chunk_frames: int) -> None:
    path = write_log(tmp_path / "mix.log", random_messages(3000, seed=1))
    chunks = assert_agrees_with_python_can(path, chunk_frames)
    assert all(len(c) == chunk_frames for c in chunks[:-1])


@pytest.mark.parametrize(
    "writer_args",
    [{}, {"max_container_size": 1000}, {"max_container_size": 4096, "compression_level": 0}],
    ids=["default", "small-containers", "uncompressed"],
)
@pytest.mark.parametrize("chunk_frames", [7, 1_000_000])
def test_blf_agrees_with_python_can(tmp_path: Path, writer_args: dict[str, int], chunk_frames: int) -> None:
    # small containers make objects span container boundaries (python-can's writer splits anywhere)
    msgs = random_messages(3000, seed=2)
    path = tmp_path / "mix.blf"
    with can.BLFWriter(path, **writer_args) as writer:
        for i, msg in enumerate(msgs):
            writer.on_message_received(msg)
            if i % 500 == 0:
                writer.log_event(f"marker {i}", msg.timestamp)  # a GLOBAL_MARKER object, to be skipped
    chunks = assert_agrees_with_python_can(path, chunk_frames)
    assert all(len(c) == chunk_frames for c in chunks[:-1])


def test_classic_chunks_are_8_bytes_wide_and_fd_chunks_64(tmp_path: Path) -> None:
    classic = write_log(tmp_path / "classic.log", random_messages(500, seed=3, fd=False))
    (chunk,) = iter_chunks(classic)
    assert chunk.data.shape == (500, 8) and chunk.data.flags.c_contiguous
    mixed = write_log(tmp_path / "fd.blf", random_messages(500, seed=3))
    (chunk,) = iter_chunks(mixed)
    assert chunk.data.shape == (500, 64) and chunk.length.max() == 64


def test_candump_unusual_lines_agree_with_python_can(tmp_path: Path) -> None:
    lines = [
        "(1700000000.000001) vcan0 123#DEADBEEF R",
        "(1700000000.000002) vcan0 1ab#deadbeef T",  # lower-case hex, tx
        "(1700000000.000003) vcan0 123#R",  # remote without DLC (python-can's writer)
        "(1700000000.000004) vcan0 123#R5",  # remote with DLC (candump)
        "(1700000000.000005) can1 12345678#0011223344556677",  # extended, no rx/tx marker
        "(1700000000.000006) can1 1234#00",  # 4 hex digits count as extended for python-can
        "(1700000000.000007) vcan0 123##311223344556677889900AABBCCDD",  # FD, BRS|ESI, 14 bytes
        "(1700000000.000008) vcan0 123##0 R",  # FD without data
        "(1700000000.000009) vcan0 20000080#0000000000000000",  # error frame as python-can writes it
        "(1700000000.000010) vcan0 20000080#",
        "(1700000000.000011) 0 7FF#01 R",  # channel of digits only: python-can makes it an int
        "",  # blank lines are skipped
        "   ",
        "  (1700000000.000012)   vcan0   123#01   R  ",  # extra spaces
        "(1700000000.000013)\tvcan0\t123#02",  # tabs
        "(1700000000.123456789) vcan0 123#03 R",  # nanoseconds: more digits than a double holds
        "(1.5) vcan0 000#",
        "(0) vcan0 7#04",
        "(+2.25) vcan0 008#05",
        "[3.5] vcan0 009#06",  # python-can does not check the brackets
        "(1e3) vcan0 00A#07",
        "(1700000000.000014) vcan0 123456789#08",  # 9 hex digits: python-can masks to 29 bits
        "(1700000000.000015) vcan0 123#ABC",  # odd number of hex digits: python-can's reading of it
        "(1700000000.000016) vcan0 123#0011223344556677 r",  # lower-case marker
        "(1700000000.000017) vcan0 123##0" + "AB" * 64,  # 64 bytes
    ]
    text = "\n".join(lines[:20]) + "\r\n" + "\r\n".join(lines[20:22]) + "\r" + "\n".join(lines[22:]) + "\n"
    path = tmp_path / "unusual.log"
    path.write_bytes(text.encode())
    assert len(python_can_messages(path)[0]) == len([line for line in lines if line.strip()])
    for chunk_frames in (1, 3, 100):
        assert_agrees_with_python_can(path, chunk_frames)


def test_blf_object_types_python_can_does_not_write(tmp_path: Path) -> None:
    # CAN_MESSAGE2, CAN_FD_MESSAGE_64 (incl. claimed-but-missing bytes), header version 2, 10 µs
    # timestamps, an unknown object type and an unknown header version, split over tiny containers.
    objs = [
        blf_object(86, CAN_MSG_STRUCT.pack(1, 0x01, 8, 0x80000123, bytes(range(8))), ts=100),
        blf_object(86, CAN_MSG_STRUCT.pack(2, 0x80, 3, 0x456, bytes(8)), ts=250, version=2),
        blf_object(86, CAN_MSG_STRUCT.pack(3, 0x00, 12, 0x7FF, bytes(range(8, 16))), ts=5, flags=1),
        blf_object(1234, b"\x00" * 24, ts=300),
        blf_object(86, b"\x00" * 16, ts=300, version=7),
        blf_fd64(channel=1, dlc=15, data=bytes(range(64)), can_id=0x80001234, fd_flags=0x3000, ts=400),
        blf_fd64(channel=2, dlc=10, data=bytes(range(16)), can_id=0x12, fd_flags=0x1000, direction=1, ts=500),
        blf_fd64(channel=1, dlc=9, data=bytes(range(5)), valid=12, can_id=0x13, fd_flags=0x1000, ts=600),
        blf_fd64(channel=1, dlc=4, data=b"", valid=4, can_id=0x14, fd_flags=0x0010, ts=700),  # remote
        blf_fd64(channel=3, dlc=2, data=b"\x01\x02", can_id=0x15, fd_flags=0x4000, ts=800),  # classic
    ]
    for size in (40, 100000):
        path = write_blf_objects(tmp_path / f"types{size}.blf", objs * 20, container_size=size)
        for chunk_frames in (3, 1000):
            chunks = assert_agrees_with_python_can(path, chunk_frames)
            assert sum(map(len, chunks)) == 8 * 20  # all but the unknown type and header version


@pytest.mark.parametrize("suffix", [".asc", ".csv"])
def test_python_can_fallback_agrees(tmp_path: Path, suffix: str) -> None:
    path = write_log(tmp_path / f"mix{suffix}", random_messages(1000, seed=4, fd=suffix == ".asc"))
    for chunk_frames in (7, 1_000_000):
        assert_agrees_with_python_can(path, chunk_frames)


def test_fast_false_uses_python_can_and_agrees(tmp_path: Path) -> None:
    path = write_log(tmp_path / "mix.log", random_messages(500, seed=5))
    slow = FrameChunk.concat(list(iter_chunks(path, 64, fast=False)))
    fast = FrameChunk.concat(list(iter_chunks(path, 64)))
    for name in ("timestamp", "arbitration_id", "is_rx", "is_fd", "dlc", "length", "data"):
        np.testing.assert_array_equal(getattr(slow, name), getattr(fast, name))
    assert list(slow.channel_values()) == list(fast.channel_values())


@pytest.mark.parametrize("suffix", [".log", ".blf", ".asc", ".csv"])
def test_empty_file_yields_nothing(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"empty{suffix}"
    path.write_bytes(b"")
    assert list(iter_chunks(path)) == []


@pytest.mark.parametrize("suffix", [".log", ".blf"])
def test_file_written_without_messages_yields_nothing(tmp_path: Path, suffix: str) -> None:
    path = write_log(tmp_path / f"none{suffix}", [])
    assert list(iter_chunks(path)) == []


# ------------------------------------------------------------------------------------------------ damage


def test_truncated_log_raises_after_the_frames_before_the_cut(tmp_path: Path) -> None:
    msgs = random_messages(400, seed=6)
    full = write_log(tmp_path / "full.log", msgs).read_bytes()
    reference, _ = python_can_messages(tmp_path / "full.log")
    line_starts = [0] + [i + 1 for i, b in enumerate(full) if b == 0x0A]
    rnd = random.Random(6)
    cuts = [1, 10, len(full) - 1, *rnd.sample(range(len(full)), 12)]
    for cut in cuts:
        if cut in line_starts:
            continue  # a cut at a line end leaves a valid, shorter log
        path = tmp_path / "cut.log"
        path.write_bytes(full[:cut])
        for chunk_frames in (7, 1_000_000):
            chunks, error = collect(path, chunk_frames)
            complete = sum(1 for start in line_starts if 0 < start <= cut)  # lines ending before the cut
            assert error is not None, cut
            assert (error.unit, error.position) == ("line", complete + 1)
            assert error.path == str(path) and "truncated" in error.message
            assert_same_frames(chunks, reference[:complete])


def test_log_cut_at_a_line_end_is_a_valid_shorter_log(tmp_path: Path) -> None:
    full = write_log(tmp_path / "full.log", random_messages(100, seed=7)).read_bytes()
    cut = [i + 1 for i, b in enumerate(full) if b == 0x0A][41]
    path = tmp_path / "cut.log"
    path.write_bytes(full[:cut])
    chunks = assert_agrees_with_python_can(path, 10)
    assert sum(map(len, chunks)) == 42


@pytest.mark.parametrize(
    "damage",
    [
        lambda line: b"this is not a candump line",
        lambda line: line.replace(b"#", b"Z", 1),
        lambda line: line[:-4] + b"\xff" + line[-3:],  # a flipped byte: not even UTF-8
        lambda line: line[:-5] + b"G" + line[-4:],  # a flipped byte: not hex
        lambda line: line.replace(b"(", b"(x", 1),  # bad timestamp
    ],
    ids=["garbage-line", "no-hash", "non-utf8", "non-hex", "timestamp"],
)
def test_corrupt_log_line_raises_after_the_frames_before_it(
    tmp_path: Path, damage: Callable[[bytes], bytes]
) -> None:
    msgs = random_messages(300, seed=8, errors=False)
    full = write_log(tmp_path / "full.log", msgs).read_bytes()
    reference, _ = python_can_messages(tmp_path / "full.log")
    lines = full.split(b"\n")
    bad = 137  # 0-based index of the damaged line
    lines[bad] = damage(lines[bad])
    path = tmp_path / "bad.log"
    path.write_bytes(b"\n".join(lines))
    assert python_can_messages(path)[1] is not None  # python-can rejects it too
    for chunk_frames in (7, 1_000_000):
        chunks, error = collect(path, chunk_frames)
        assert error is not None
        assert (error.unit, error.position) == ("line", bad + 1)
        assert_same_frames(chunks, reference[:bad])


@pytest.mark.parametrize("newline", [b"\n", b"\r\n", b"\r"])
def test_error_line_numbers_count_every_kind_of_line_end(tmp_path: Path, newline: bytes) -> None:
    # tabs send lines through the general tokenizer, spaces through the fast path; both must count
    lines = [b"(1.0)\tvcan0\t123#01", b"(2.0) vcan0 123#02", b"", b"(3.0)\tvcan0\t123#03 R"] * 5
    path = tmp_path / "lines.log"
    path.write_bytes(newline.join([*lines, b"garbage", b"(9.0) vcan0 123#09", b""]))
    chunks, error = collect(path, 4)
    assert error is not None and (error.unit, error.position) == ("line", len(lines) + 1)
    assert sum(map(len, chunks)) == 15


def test_blf_header_damage(tmp_path: Path) -> None:
    full = write_log(tmp_path / "full.blf", random_messages(50, seed=9)).read_bytes()
    for cut in (3, 50, 100):
        path = tmp_path / "cut.blf"
        path.write_bytes(full[:cut])
        chunks, error = collect(path)
        assert chunks == [] and error is not None and (error.unit, error.position) == ("byte", 0)
    path.write_bytes(b"XXXX" + full[4:])
    chunks, error = collect(path)
    assert chunks == [] and error is not None and "not a BLF file" in error.message


def test_truncated_blf_raises_after_the_frames_before_the_cut(tmp_path: Path) -> None:
    path = tmp_path / "full.blf"
    with can.BLFWriter(path, max_container_size=2000) as writer:
        for msg in random_messages(1500, seed=10):
            writer.on_message_received(msg)
    full = path.read_bytes()
    containers = container_offsets(full)
    rnd = random.Random(10)
    cuts = [
        *(containers[3] + 5, containers[5] + 20, containers[-1] + 40),  # in a header, in data
        *containers[2:5],  # right at a container boundary: the stream ends inside an object
        *rnd.sample(range(FILE_HEADER_SIZE, len(full) - 4), 10),
    ]
    for cut in cuts:
        cut_path = tmp_path / "cut.blf"
        cut_path.write_bytes(full[:cut])
        # python-can decodes what is there and then stops (silently or with struct.error): the same
        # frames must come out of ours before the error
        reference, _ = python_can_messages(cut_path)
        for chunk_frames in (7, 1_000_000):
            chunks, error = collect(cut_path, chunk_frames)
            assert error is not None, cut
            assert error.unit == "byte" and error.position in containers and error.position <= cut
            assert_same_frames(chunks, reference)
        assert len(reference) >= damaged_prefix_frames(full, cut)


def test_corrupt_blf_container_raises_after_the_frames_before_it(tmp_path: Path) -> None:
    path = tmp_path / "full.blf"
    with can.BLFWriter(path, max_container_size=2000) as writer:
        for msg in random_messages(1500, seed=11):
            writer.on_message_received(msg)
    full = path.read_bytes()
    containers = container_offsets(full)
    victim = containers[6]
    for where, what in [(victim + 200, "compressed byte"), (victim, "container signature")]:
        data = bytearray(full)
        data[where] ^= 0xFF
        bad = tmp_path / "bad.blf"
        bad.write_bytes(bytes(data))
        reference, ref_error = python_can_messages(bad)
        assert ref_error is not None, what  # python-can fails there too
        for chunk_frames in (7, 1_000_000):
            chunks, error = collect(bad, chunk_frames)
            assert error is not None, what
            assert (error.unit, error.position) == ("byte", victim), what
            assert_same_frames(chunks, reference)


def test_corrupt_object_inside_blf_container(tmp_path: Path) -> None:
    path = tmp_path / "full.blf"
    with can.BLFWriter(path, max_container_size=2000, compression_level=0) as writer:
        for msg in random_messages(500, seed=12):
            writer.on_message_received(msg)
    full = path.read_bytes()
    victim = container_offsets(full)[4]
    inner = full.index(b"LOBJ", victim + 32 + 100)  # an object inside the (uncompressed) container
    data = bytearray(full)
    data[inner : inner + 4] = b"XXXX"
    bad = tmp_path / "bad.blf"
    bad.write_bytes(bytes(data))
    reference, ref_error = python_can_messages(bad)
    assert ref_error is not None
    for chunk_frames in (7, 1_000_000):
        chunks, error = collect(bad, chunk_frames)
        assert error is not None and (error.unit, error.position) == ("byte", victim)
        assert "LOBJ" in error.message
        assert_same_frames(chunks, reference)


def test_fallback_errors_carry_the_frame_count(tmp_path: Path) -> None:
    path = write_log(tmp_path / "mix.csv", random_messages(100, seed=13, fd=False))
    lines = path.read_bytes().split(b"\n")
    lines[51] = b"garbage"
    path.write_bytes(b"\n".join(lines))
    chunks, error = collect(path, 7)
    assert error is not None and (error.unit, error.position) == ("frame", 50)
    assert sum(map(len, chunks)) == 50


def test_log_format_error_is_a_value_error_with_one_line_and_pickles() -> None:
    error = LogFormatError("x.log", 12, "bad\nthing", "line")
    assert isinstance(error, ValueError)
    assert str(error) == "x.log: line 12: bad thing"
    copy = pickle.loads(pickle.dumps(error))
    assert (copy.path, copy.position, copy.unit, copy.message) == ("x.log", 12, "line", "bad thing")


# ------------------------------------------------------------------------------------------ reader table


@pytest.mark.parametrize(
    ("name", "checked", "unchecked"),
    [
        ("a.log", iter_candump, iter_candump),
        ("a.LOG", iter_candump, iter_candump),
        ("a.blf", iter_blf, iter_blf),
        ("a.Blf", iter_blf, iter_blf),
        ("a.asc", iter_asc, None),
        ("a.trc", iter_trc, None),
        ("a.csv", iter_csv, None),
        ("a.log.gz", None, None),
        ("a.mf4", None, None),
    ],
)
def test_one_table_chooses_the_reader_by_suffix(name: str, checked: object, unchecked: object) -> None:
    """Our readers by suffix (any case); None: python-can's reader (text formats unchecked on request)."""
    python_can = reader_for("x.mf4")
    assert python_can not in (iter_candump, iter_blf, iter_asc, iter_trc, iter_csv)
    assert reader_for(name) is (checked or python_can)
    assert reader_for(name, checked=False) is (unchecked or python_can)
    assert reader_for(name, fast=False) is python_can


@pytest.mark.parametrize("name", ["x.xyz", "x", "x.xyz.gz"])
def test_unknown_suffix_is_one_log_error_from_every_entry_point(tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    path.write_bytes(b"(1.0) vcan0 123#00\n")
    messages = []
    for entry in (reader_for, iter_chunks, read_chunks):
        with pytest.raises(
            LogError, match=r"no log format for the suffix .*\(python-can reads .*\.blf"
        ) as info:
            entry(path)
        messages.append(str(info.value))
    assert len(set(messages)) == 1 and "\n" not in messages[0] and str(path) in messages[0]


def test_compressed_log_is_read_by_python_can(tmp_path: Path) -> None:
    msgs = random_messages(300, seed=15, fd=False, errors=False)
    path = write_log(tmp_path / "mix.log.gz", msgs)
    reference, error = python_can_messages(path)
    assert error is None and len(reference) == len(msgs)
    assert_same_frames(list(read_chunks(path, 64)), reference)
    assert_same_frames(list(iter_chunks(path, 64)), reference)


def test_read_chunks_checks_text_lines_and_iter_chunks_does_not(tmp_path: Path) -> None:
    """The same damaged CSV: read_chunks names the line (text checker), iter_chunks counts frames."""
    path = write_log(tmp_path / "mix.csv", random_messages(100, seed=13, fd=False))
    lines = path.read_bytes().split(b"\n")
    lines[51] = b"garbage"
    path.write_bytes(b"\n".join(lines))
    with pytest.raises(LogFormatError) as checked:
        list(read_chunks(path, 7))
    with pytest.raises(LogFormatError) as unchecked:
        list(iter_chunks(path, 7))
    assert (checked.value.unit, checked.value.position) == ("line", 52)
    assert (unchecked.value.unit, unchecked.value.position) == ("frame", 50)


# ------------------------------------------------------------------------------------------- FrameChunk


def test_frame_chunk_helpers(tmp_path: Path) -> None:
    msgs = random_messages(200, seed=14)
    chunk = frames_from_messages(msgs)
    assert_same_frames([chunk], msgs)
    assert_same_frames([frames_from_messages(chunk.to_messages())], msgs)
    # joining chunks with different channel tables re-maps the codes
    a = frames_from_messages([can.Message(channel="a", data=b"\x01"), can.Message(channel="b")])
    b = frames_from_messages([can.Message(channel="b", is_fd=True, data=bytes(20))])
    joined = FrameChunk.concat([a, b])
    assert list(joined.channel_values()) == ["a", "b", "b"] and joined.data.shape == (3, 64)
    assert len(FrameChunk.empty()) == 0 and FrameChunk.concat([]).data.shape == (0, 8)
    with pytest.raises(ValueError):
        frames_from_messages([can.Message(data=bytes(65))])


# -------------------------------------------------------------------------------------------------- helpers


def blf_object(obj_type: int, payload: bytes, ts: int, version: int = 1, flags: int = 2) -> bytes:
    """One BLF object with python-can's header layouts (v1 or v2) and its padding."""
    if version == 2:
        header = OBJ_HEADER_V2_STRUCT.pack(flags, 0, 0, ts)
    else:
        header = OBJ_HEADER_V1_STRUCT.pack(flags, 0, 0, ts)
    size = OBJ_HEADER_BASE_STRUCT.size + len(header) + len(payload)
    base = OBJ_HEADER_BASE_STRUCT.pack(
        b"LOBJ", OBJ_HEADER_BASE_STRUCT.size + len(header), version, size, obj_type
    )
    return base + header + payload + b"\x00" * (len(payload) % 4)


def blf_fd64(
    channel: int,
    dlc: int,
    data: bytes,
    can_id: int,
    fd_flags: int,
    ts: int,
    valid: int | None = None,
    direction: int = 0,
) -> bytes:
    payload = CAN_FD_MSG_64_STRUCT.pack(
        channel,
        dlc,
        len(data) if valid is None else valid,
        0,
        can_id,
        0,
        fd_flags,
        0,
        0,
        0,
        0,
        0,
        direction,
        0,
        0,
    )
    return blf_object(101, payload + data, ts)


def write_blf_objects(path: Path, objects: list[bytes], container_size: int) -> Path:
    """A BLF file laid out as python-can's BLFWriter lays it out, holding the given objects."""
    stream = b"".join(objects)
    body = []
    for start in range(0, len(stream), container_size):
        raw = stream[start : start + container_size]
        packed = zlib.compress(raw)
        size = OBJ_HEADER_BASE_STRUCT.size + LOG_CONTAINER_STRUCT.size + len(packed)
        body.append(OBJ_HEADER_BASE_STRUCT.pack(b"LOBJ", 16, 1, size, 10))
        body.append(LOG_CONTAINER_STRUCT.pack(2, len(raw)) + packed + b"\x00" * (size % 4))
    data = b"".join(body)
    start_time = timestamp_to_systemtime(1_700_000_000.5)
    header = FILE_HEADER_STRUCT.pack(
        b"LOGG", FILE_HEADER_SIZE, 5, 0, 0, 0, 2, 6, 8, 1,
        FILE_HEADER_SIZE + len(data), len(stream), len(objects), 0, *start_time, *start_time,
    )  # fmt: skip
    path.write_bytes(header.ljust(FILE_HEADER_SIZE, b"\x00") + data)
    return path


def iter_top_level(data: bytes) -> Iterator[tuple[int, int]]:
    """(offset, size incl. padding) of each top-level object of a BLF file."""
    offset = struct.unpack_from("<L", data, 4)[0]
    while offset + 16 <= len(data):
        size = struct.unpack_from("<L", data, offset + 8)[0]
        yield offset, size + size % 4
        offset += size + size % 4


def container_offsets(data: bytes) -> list[int]:
    return [offset for offset, _ in iter_top_level(data)]


def damaged_prefix_frames(full: bytes, cut: int) -> int:
    """Frames python-can reads from the containers wholly before the cut (a lower bound for ours)."""
    complete = [off + size for off, size in iter_top_level(full) if off + size <= cut]
    end = complete[-1] if complete else FILE_HEADER_SIZE
    return sum(1 for _ in can.io.BLFReader(io.BytesIO(full[:end])))
