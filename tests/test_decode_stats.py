"""The frame counts of the CiA 402 and ODrive log readers (``DecodeStats``, shared with the native one).

A real lockstep recording of each profile (python-can BLF, read back in small chunks), then the
same recording with frames damaged or added in ways we know: every count must move by exactly
what was done to the log -- messages per name, frames rejected per reason with the lengths seen,
error frames, foreign frames per id, first and last timestamps. And the foreign ids kept one by
one are bounded (the rest lumped together), as the native reader's are.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import can
import pytest

from dad_hil.config import Config, load_config, shipped_file
from dad_hil.logs.cia402 import Cia402Decoder
from dad_hil.logs.decode import _FOREIGN_IDS_KEPT, DecodeStats
from dad_hil.logs.frames import read_chunks
from dad_hil.logs.odrive import OdriveDecoder
from dad_hil.loop.run import run_rig
from dad_hil.wire import odrive as wo

CHUNK = 97  # small chunks, so the counts add up across many of them
FOREIGN_STD, FOREIGN_EXT = 0x7F5, 0x1ABCDE0


def _decoder(profile: str) -> tuple[Config, Any]:
    cfg = load_config(shipped_file(f"{profile}.yaml"))
    return cfg, Cia402Decoder(cfg) if profile == "cia402" else OdriveDecoder(cfg)


def _damaged_name(profile: str, cfg: Config) -> str:
    """A message of every cycle that the reader checks the length of."""
    node = cfg.drives[0].node_id
    return "drive1_TPDO1" if profile == "cia402" else wo.message_name(node, wo.SET_INPUT_TORQUE)


def _stats(profile: str, path: Path) -> DecodeStats:
    _, dec = _decoder(profile)
    for chunk in read_chunks(path, chunk_frames=CHUNK):
        dec.decode(chunk)
    dec.flush()
    stats: DecodeStats = dec.stats
    return stats


def _write(path: Path, msgs: list[can.Message]) -> Path:
    with can.Logger(str(path)) as log:
        for m in msgs:
            log.on_message_received(m)
    return path


@pytest.mark.parametrize("profile", ["cia402", "odrive"])
def test_every_count_moves_by_what_was_done_to_the_log(profile: str, tmp_path: Path) -> None:
    cfg, dec = _decoder(profile)
    clean = tmp_path / "clean.blf"
    result, _ = run_rig(cfg, lockstep=True, duration=0.4, log=str(clean))
    assert result.error is None
    with can.LogReader(str(clean)) as reader:
        msgs = list(reader)
    name = _damaged_name(profile, cfg)
    fid = dec.by_name[name].frame_id
    ours = [i for i, m in enumerate(msgs) if m.arbitration_id == fid and not m.is_remote_frame]
    short, remote, extended = ours[10:15], ours[20:23], ours[30:32]  # 5, 3 and 2 of them
    out: list[can.Message] = []
    for i, m in enumerate(msgs):
        t = m.timestamp
        if i in short:
            data = bytes(m.data[: 3 if i < ours[13] else 1])
            m = can.Message(timestamp=t, arbitration_id=fid, data=data, is_extended_id=False)
        elif i in remote:
            m = can.Message(
                timestamp=t, arbitration_id=fid, is_remote_frame=True, dlc=m.dlc, is_extended_id=False
            )
        elif i in extended:
            m = can.Message(timestamp=t, arbitration_id=fid, data=m.data, is_extended_id=True)
        out.append(m)
        if i % 50 == 7:  # foreign frames and error frames between ours
            out.append(
                can.Message(timestamp=t, arbitration_id=FOREIGN_STD, data=b"\x01", is_extended_id=False)
            )
            out.append(can.Message(timestamp=t, arbitration_id=FOREIGN_EXT, data=b"", is_extended_id=True))
            out.append(can.Message(timestamp=t, arbitration_id=0, is_error_frame=True, is_extended_id=False))
    added = sum(1 for i in range(len(msgs)) if i % 50 == 7)
    before, after = _stats(profile, clean), _stats(profile, _write(tmp_path / "damaged.blf", out))

    assert before.malformed_frames == before.foreign_frames == before.error_frames == 0
    assert after.frames == before.frames + 3 * added == len(out)
    assert after.messages == {**before.messages, name: before.messages[name] - 10}
    assert after.malformed_frames == 10
    assert after.malformed == {name: {"extended": 2, "remote": 3, "length": 5, "value": 0}}
    assert after.lengths_seen == {name: {3: 3, 1: 2}}
    assert after.error_frames == added
    assert after.foreign_frames == 2 * added
    assert after.foreign_ids == {FOREIGN_STD: added, FOREIGN_EXT: added} and after.foreign_other == 0
    assert (after.first_timestamp, after.last_timestamp) == (msgs[0].timestamp, msgs[-1].timestamp)
    assert after.as_dict()["foreign_ids"] == {f"0x{FOREIGN_STD:03X}": added, f"0x{FOREIGN_EXT:03X}": added}


@pytest.mark.parametrize("profile", ["cia402", "odrive"])
def test_foreign_ids_beyond_the_kept_ones_are_lumped_together(profile: str, tmp_path: Path) -> None:
    kept = _FOREIGN_IDS_KEPT
    n = kept + 37
    msgs = [
        can.Message(timestamp=1.0 + i * 1e-4, arbitration_id=0x1000000 + i, data=b"\x00", is_extended_id=True)
        for i in range(n)
    ]
    stats = _stats(profile, _write(tmp_path / "foreign.blf", msgs))
    assert stats.frames == stats.foreign_frames == n
    assert len(stats.foreign_ids) == kept and stats.foreign_other == n - kept
    assert stats.as_dict()["foreign_ids_not_listed"] == n - kept
