"""Damaged logs read tolerantly: the damage is counted and named, and nothing on either side is lost.

Each case writes a real log with python-can's writer, damages it the way files get damaged (a
garbage line, a line of NULs, timestamps python's float() reads as ``nan``/``inf`` or 400 digits
long, a cut last line) and reads it back twice: strictly (the first damage raises, after every
frame before it) and tolerantly (a `Damage` collects the damage; the frames after a damaged line
are read too). The frames must be exactly python-can's frames of the undamaged lines.
"""

from __future__ import annotations

import importlib.util
import math
from collections.abc import Callable
from pathlib import Path

import can
import pytest

from dad_hil.logs.chunk import MAX_MESSAGE_CHARS, Damage, FrameChunk, LogFormatError
from dad_hil.logs.frames import read_chunks
from tests.test_log_frames import (
    assert_same_frames,
    container_offsets,
    python_can_messages,
    random_messages,
    write_log,
)

BAD = 137  # 0-based index of the damaged line among 300


def _read(
    path: Path, damage: Damage | None, chunk_frames: int = 1_000_000
) -> tuple[list[FrameChunk], LogFormatError | None]:
    chunks: list[FrameChunk] = []
    try:
        for chunk in read_chunks(path, chunk_frames, damage):
            chunks.append(chunk)
    except LogFormatError as exc:
        return chunks, exc
    return chunks, None


def _damaged_copy(
    tmp_path: Path, suffix: str, damage: Callable[[bytes], bytes]
) -> tuple[Path, list[can.Message], int]:
    """A python-can log of 300 frames with line ``BAD`` (of the frame lines) damaged; the reference
    frames without it, and the damaged line's 1-based number in the file."""
    msgs = random_messages(300, seed=21, fd=False, errors=False)
    full = write_log(tmp_path / f"full{suffix}", msgs)
    reference, error = python_can_messages(full)
    assert error is None
    lines = full.read_bytes().split(b"\n")
    # frame lines start with the timestamp ((...) in candump, a number in ASC and TRC), headers
    # and trailers mostly do not
    frame_lines = [i for i, line in enumerate(lines) if line.strip() and line.strip()[:1] in b"(0123456789"]
    frame_lines = frame_lines[-len(reference) :]  # ASC's "0.000000 Start of measurement" first
    at = frame_lines[BAD]
    lines[at] = damage(lines[at])
    path = tmp_path / f"bad{suffix}"
    path.write_bytes(b"\n".join(lines))
    return path, reference[:BAD] + reference[BAD + 1 :], at + 1


DAMAGES = {
    "garbage-line": lambda line: b"this is not a log line",
    "nul-line": lambda line: b"\0" * 5000,
    "nan-timestamp": lambda line: line.replace(line[: line.index(b")") + 1], b"(nan)", 1),
    "inf-timestamp": lambda line: line.replace(line[: line.index(b")") + 1], b"(inf)", 1),
    "400-digit-timestamp": lambda line: line.replace(
        line[: line.index(b")") + 1], b"(" + b"9" * 400 + b")", 1
    ),
    "absurd-timestamp": lambda line: line.replace(
        line[: line.index(b")") + 1], b"(99999999999999.000000)", 1
    ),
    "zeroed-timestamp": lambda line: b"(" + b"\0" * 400 + line[line.index(b")") :],
}


@pytest.mark.parametrize("name", sorted(DAMAGES))
@pytest.mark.parametrize("chunk_frames", [7, 1_000_000])
def test_a_damaged_candump_line_is_skipped_and_named(tmp_path: Path, name: str, chunk_frames: int) -> None:
    path, reference, line_no = _damaged_copy(tmp_path, ".log", DAMAGES[name])
    strict, error = _read(path, None, chunk_frames)
    assert error is not None and (error.unit, error.position) == ("line", line_no)
    assert len(str(error)) <= len(str(path)) + 20 + MAX_MESSAGE_CHARS
    assert_same_frames(strict, reference[:BAD])
    damage = Damage()
    tolerant, error = _read(path, damage, chunk_frames)
    assert error is None
    assert_same_frames(tolerant, reference)  # both sides of the damage
    assert damage.count == 1 and not damage.ended_early
    assert damage.first[0].position == line_no
    assert "\n" not in str(damage.first[0]) and len(damage.first[0].message) <= MAX_MESSAGE_CHARS


def test_many_damaged_lines_are_all_counted_and_the_first_few_kept(tmp_path: Path) -> None:
    msgs = random_messages(400, seed=5, fd=False, errors=False)
    lines = write_log(tmp_path / "full.log", msgs).read_bytes().split(b"\n")
    for i in range(0, 400, 20):
        lines[i] = b"garbage %d" % i
    path = tmp_path / "bad.log"
    path.write_bytes(b"\n".join(lines))
    damage = Damage()
    chunks, error = _read(path, damage)
    assert error is None
    assert sum(map(len, chunks)) == 400 - 20
    assert damage.count == 20 and len(damage.first) == Damage.KEEP
    assert [e.position for e in damage.first] == [i + 1 for i in range(0, 20 * Damage.KEEP, 20)]


def test_a_cut_last_line_ends_a_tolerant_read_with_everything_before_it(tmp_path: Path) -> None:
    msgs = random_messages(100, seed=3, fd=False, errors=False)
    full = write_log(tmp_path / "full.log", msgs).read_bytes()
    reference, _ = python_can_messages(tmp_path / "full.log")
    path = tmp_path / "cut.log"
    path.write_bytes(full[: full.rindex(b"\n", 0, len(full) - 1) + 12])  # into the last line
    damage = Damage()
    chunks, error = _read(path, damage)
    assert error is None
    assert_same_frames(chunks, reference[:-1])
    assert damage.count == 1 and damage.ended_early
    assert "truncated" in damage.first[0].message


@pytest.mark.parametrize("suffix", [".asc", ".trc"])
def test_a_garbage_line_in_a_text_log_is_skipped_and_the_rest_read(tmp_path: Path, suffix: str) -> None:
    path, reference, line_no = _damaged_copy(tmp_path, suffix, DAMAGES["garbage-line"])
    strict, error = _read(path, None)
    assert error is not None and error.position == line_no
    assert_same_frames(strict, reference[:BAD])
    damage = Damage()
    tolerant, error = _read(path, damage)
    assert error is None
    assert_same_frames(tolerant, reference)
    assert damage.count == 1 and damage.first[0].position == line_no


def test_analyze_reads_a_recording_past_a_damaged_line_and_says_so(tmp_path: Path) -> None:
    """A real recording (``dad-hil run --lockstep --log``) with one line destroyed in the middle:
    the tolerant analysis keeps every cycle but the damaged one's, names the damage and marks the
    metrics; ``--strict`` stops at the line as before."""
    from dad_hil import cli
    from dad_hil.config import load_config
    from dad_hil.logs.analysis import analyze

    log = tmp_path / "run.log"
    assert cli.main(["run", "--lockstep", "--duration", "1.0", "--log", str(log)]) == 0
    lines = log.read_bytes().split(b"\n")
    middle = len(lines) // 2
    lines[middle] = b"\0" * 3000
    bad = tmp_path / "bad.log"
    bad.write_bytes(b"\n".join(lines))
    cfg = load_config()
    whole = analyze([log], cfg).reports[0]
    tolerant = analyze([bad], cfg).reports[0]
    strict = analyze([bad], cfg, strict=True).reports[0]
    assert whole["error"] is None and whole["log"]["damage"] is None
    recorded = whole["cycle_stats"]["recorded"]
    assert recorded - 1 <= tolerant["cycle_stats"]["recorded"] <= recorded
    assert strict["cycle_stats"]["recorded"] < 0.6 * recorded
    assert tolerant["log"]["damage"]["damaged_units"] == 1
    assert tolerant["log"]["damage"]["read_ended_early"] is False
    assert f"line {middle + 1}: cannot parse" in tolerant["error"]
    assert "the metrics are of the readable part around the damage" in tolerant["error"]
    assert len(tolerant["error"]) < 400
    assert strict["error"].startswith(f"{bad}: line {middle + 1}: cannot parse")


# ---------------------------------------------------------------------------------------------- BLF


def _blf(tmp_path: Path, n: int, seed: int, **writer: int) -> tuple[bytes, list[can.Message]]:
    path = tmp_path / "full.blf"
    with can.BLFWriter(path, **writer) as w:
        for msg in random_messages(n, seed=seed):
            w.on_message_received(msg)
    reference, error = python_can_messages(path)
    assert error is None and len(reference) == n
    return path.read_bytes(), reference


def _assert_around(chunks: list[FrameChunk], reference: list[can.Message], before: int) -> int:
    """The frames are python-can's first ``before`` frames, then (perhaps) a gap, then its last
    ones (the read went on past the damage); returns how many came after the gap."""
    ours = FrameChunk.concat(chunks)
    after = len(ours) - before
    assert 0 < after <= len(reference) - before
    assert_same_frames([ours.without(range(before, len(ours)))], reference[:before])
    assert_same_frames([ours.without(range(before))], reference[len(reference) - after :])
    return after


def test_a_corrupt_blf_container_is_skipped_and_the_next_ones_read(tmp_path: Path) -> None:
    full, reference = _blf(tmp_path, 1500, seed=11, max_container_size=2000)
    victim = container_offsets(full)[6]
    data = bytearray(full)
    data[victim + 200] ^= 0xFF  # a compressed byte
    bad = tmp_path / "bad.blf"
    bad.write_bytes(bytes(data))
    strict, error = _read(bad, None)
    assert error is not None and (error.unit, error.position) == ("byte", victim)
    damage = Damage()
    tolerant, error = _read(bad, damage, chunk_frames=7)
    assert error is None and damage.count >= 1 and not damage.ended_early
    assert damage.first[0].position == victim
    after = _assert_around(tolerant, reference, sum(map(len, strict)))
    assert sum(map(len, strict)) + after < len(reference)  # the rest of the victim is lost


def test_a_blf_container_size_field_of_4_gib_is_damage_not_a_wait(tmp_path: Path) -> None:
    """The container's compressed data ends long before the size it claims: the read goes on at
    the next object instead of buffering the rest of the file as the container's."""
    full, reference = _blf(tmp_path, 3000, seed=14, max_container_size=4000)
    victim = container_offsets(full)[3]
    data = bytearray(full)
    data[victim + 8 : victim + 12] = (0xFFFFFF00).to_bytes(4, "little")  # obj_size
    bad = tmp_path / "bad.blf"
    bad.write_bytes(bytes(data))
    strict, error = _read(bad, None)
    assert error is not None and error.position == victim and "claims 4294967040 bytes" in error.message
    damage = Damage()
    tolerant, error = _read(bad, damage)
    assert error is None and damage.count == 1 and not damage.ended_early
    # The compressed data is whole, so nothing is lost: the read goes on where it ends.
    after = _assert_around(tolerant, reference, sum(map(len, strict)))
    assert sum(map(len, strict)) + after == len(reference)


def test_a_blf_object_size_field_of_4_gib_inside_a_container_is_damage(tmp_path: Path) -> None:
    full, reference = _blf(tmp_path, 500, seed=12, max_container_size=2000, compression_level=0)
    victim = container_offsets(full)[4]
    inner = full.index(b"LOBJ", victim + 32 + 100)  # an object inside the (uncompressed) container
    data = bytearray(full)
    data[inner + 8 : inner + 12] = (0xFFFFFF00).to_bytes(4, "little")
    bad = tmp_path / "bad.blf"
    bad.write_bytes(bytes(data))
    strict, error = _read(bad, None)
    assert error is not None and "more than 1 MiB" in error.message
    damage = Damage()
    tolerant, error = _read(bad, damage)
    assert error is None and damage.count == 1
    after = _assert_around(tolerant, reference, sum(map(len, strict)))
    assert sum(map(len, strict)) + after == len(reference) - 1  # exactly the damaged object lost


# ---------------------------------------------------------------------------------------------- MF4


@pytest.mark.skipif(importlib.util.find_spec("asammdf") is None, reason="python-can's .mf4 needs asammdf")
def test_non_finite_and_absurd_timestamps_in_an_mf4_are_damage_named_by_frame(tmp_path: Path) -> None:
    """A real recording rewritten to ``.mf4`` (python-can's writer, asammdf) with a NaN, an
    infinite and an absurd timestamp: each is damage named with the file and the frame's index,
    the rest is analysed; ``--strict`` stops at the first."""
    from dad_hil import cli
    from dad_hil.config import load_config
    from dad_hil.logs.analysis import analyze

    log = tmp_path / "run.log"
    assert cli.main(["run", "--lockstep", "--duration", "0.5", "--log", str(log)]) == 0
    with can.LogReader(str(log)) as reader:
        frames = list(reader)
    bad_at = {len(frames) // 4: math.nan, len(frames) // 2: math.inf, 3 * len(frames) // 4: 1e300}
    bad = tmp_path / "bad.mf4"
    with can.Logger(str(bad)) as writer:
        for i, msg in enumerate(frames):
            msg.timestamp = bad_at.get(i, msg.timestamp)
            writer.on_message_received(msg)
    cfg = load_config()
    whole = analyze([log], cfg).reports[0]
    tolerant = analyze([bad], cfg).reports[0]
    strict = analyze([bad], cfg, strict=True).reports[0]
    assert tolerant["log"]["damage"]["damaged_units"] == len(bad_at)
    assert tolerant["log"]["damage"]["read_ended_early"] is False
    first = min(bad_at)
    assert f"{bad}: frame {first}: bad timestamp nan" in tolerant["error"]
    assert "the metrics are of the readable part around the damage" in tolerant["error"]
    recorded = whole["cycle_stats"]["recorded"]
    assert recorded - len(bad_at) <= tolerant["cycle_stats"]["recorded"] <= recorded
    assert strict["error"].startswith(f"{bad}: frame {first}: bad timestamp nan")
    assert strict["cycle_stats"]["recorded"] < 0.3 * recorded
