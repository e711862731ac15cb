"""Replay of recorded logs: onto a real python-can virtual bus, and through the control law.

Tolerance stated: the replayed frame sequence must equal the log's exactly (order, id, flags, DLC,
data). No upper bound on timing (these machines are noisy; the drift figures belong to
benchmarks): only what absolute deadlines guarantee -- no frame is sent before its deadline, so
the drift is never negative and the replay is not shorter than the log (less 50 ms for the
first frame's own lateness). The controller check must pass on an unmodified recorded run and name the exact cycle,
drive and values of a setpoint altered in a copy written with python-can's writer.
"""

from __future__ import annotations

import json
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest

from dad_hil import cli
from dad_hil.config import Config, load_config
from dad_hil.errors import DadHilError
from dad_hil.logs.controller_check import check_controller
from dad_hil.logs.replay import IdFilter, replay_log
from dad_hil.loop.run import run_rig
from dad_hil.wire.protocol import MessageKind, Protocol

FIRST_FRAME_SLACK_S = 0.05
ALTERED_CYCLE = 777
ALTER_LSB = 50


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config()


@pytest.fixture(scope="module")
def recorded(cfg: Config, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    """A deterministic 2 s lockstep run recorded to BLF."""
    path = tmp_path_factory.mktemp("replay") / "run.blf"
    result, report = run_rig(cfg, lockstep=True, duration=2.0, log=str(path))
    assert result.error is None
    return path, report


def read_all(path: Path) -> list[can.Message]:
    with can.LogReader(str(path)) as reader:
        return list(reader)


def key(m: can.Message) -> tuple[Any, ...]:
    """What a replay must reproduce exactly."""
    return (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_fd, m.dlc, bytes(m.data))


@pytest.fixture
def buses() -> Iterator[tuple[can.BusABC, can.BusABC, str]]:
    """A sender and a listener on a fresh virtual channel (closed afterwards)."""
    channel = f"dad-hil-replay-{uuid.uuid4().hex[:12]}-bus"
    tx = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    rx = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        yield tx, rx, channel
    finally:
        tx.shutdown()
        rx.shutdown()


def drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (m := bus.recv(timeout=0.05)) is not None:
        out.append(m)
    return out


# --- filter ---------------------------------------------------------------------------------------


def test_filter_parses_hex_decimal_and_masks() -> None:
    f = IdFilter.parse("0x080, 385,0x200/0x7F0, 0x700:0x7F0")
    import numpy as np

    ids = np.array([0x080, 0x181, 0x182, 0x201, 0x202, 0x701, 0x123], np.uint32)
    assert f.matches(ids).tolist() == [True, True, False, True, True, True, False]
    for bad in ("", "0x", "zz", "0x200/q", "-1", "0x40000000"):
        with pytest.raises(DadHilError, match="--filter"):
            IdFilter.parse(bad)


# --- paced replay onto a bus ------------------------------------------------------------------------


def test_replay_reproduces_the_frame_sequence_with_the_original_timing(
    recorded: tuple[Path, dict[str, Any]], buses: tuple[can.BusABC, can.BusABC, str]
) -> None:
    path, _ = recorded
    tx, rx, _ = buses
    want = [m for m in read_all(path) if not m.is_error_frame]
    res = replay_log(path, tx)
    got = drain(rx)
    assert res.error is None and res.frames_sent == len(want) and res.passes == 1
    assert [key(m) for m in got] == [key(m) for m in want]
    assert res.drift_s is not None and res.drift_s["p50"] is not None
    # Never early (a functional property of absolute deadlines); how late is a benchmark matter.
    assert res.drift_s["p50"] >= 0.0
    # Deadlines are absolute and never early: the replay lasts at least as long as the log.
    span_log = max(m.timestamp for m in want) - want[0].timestamp
    assert got[-1].timestamp - got[0].timestamp >= span_log - FIRST_FRAME_SLACK_S


def test_replay_filter_fast_and_loop(
    recorded: tuple[Path, dict[str, Any]], buses: tuple[can.BusABC, can.BusABC, str]
) -> None:
    path, _ = recorded
    tx, rx, _ = buses
    proto = Protocol([1, 2])
    keep = {proto.frame_id(MessageKind.SYNC), *(proto.frame_id(MessageKind.FEEDBACK, n) for n in (1, 2))}
    want = [m for m in read_all(path) if m.arbitration_id in keep]
    res = replay_log(path, tx, paced=False, id_filter=IdFilter.parse("0x080,0x180/0x7F0"))
    got = drain(rx)
    assert [key(m) for m in got] == [key(m) for m in want]
    assert res.drift_s is None and res.frames_filtered > 0
    # --loop repeats the log until asked to stop (checked between passes and every 1024 frames)
    calls = {"n": 0}

    def stop_later() -> bool:
        calls["n"] += 1
        return calls["n"] > 8

    n_sync = len([m for m in want if m.arbitration_id == proto.frame_id(MessageKind.SYNC)])
    res2 = replay_log(
        path, tx, paced=False, loop=True, id_filter=IdFilter.parse("0x080"), should_stop=stop_later
    )
    looped = drain(rx)
    assert res2.passes >= 2 and res2.stopped and res2.error is None
    assert len(looped) == res2.frames_sent >= 2 * n_sync


def test_cli_replay_on_a_virtual_bus(
    recorded: tuple[Path, dict[str, Any]],
    buses: tuple[can.BusABC, can.BusABC, str],
    capsys: pytest.CaptureFixture[str],
) -> None:
    path, _ = recorded
    _, rx, channel = buses
    rc = cli.main(["replay", str(path), "--interface", "virtual", "--bus", channel, "--speed", "4", "--json"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    report = json.loads(out)
    got = drain(rx)
    assert report["frames_sent"] == len(got) == len([m for m in read_all(path) if not m.is_error_frame])
    assert set(report["drift_s"]) == {"p50", "p99", "max"}


def test_cli_replay_needs_a_bus(
    recorded: tuple[Path, dict[str, Any]], capsys: pytest.CaptureFixture[str]
) -> None:
    rc = cli.main(["replay", str(recorded[0])])
    _, err = capsys.readouterr()
    assert rc == 1 and "replay needs a bus" in err


def test_replay_of_a_truncated_log_sends_what_is_before_the_damage(
    recorded: tuple[Path, dict[str, Any]], buses: tuple[can.BusABC, can.BusABC, str], tmp_path: Path
) -> None:
    path, _ = recorded
    tx, rx, _ = buses
    cut = tmp_path / "cut.blf"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    res = replay_log(cut, tx, paced=False)
    got = drain(rx)
    assert res.error is not None and "byte " in res.error
    assert 0 < res.frames_sent == len(got)
    want = [key(m) for m in read_all(path)]
    assert [key(m) for m in got] == want[: len(got)]


# --- controller re-run ---------------------------------------------------------------------------------


def test_controller_check_passes_on_an_unmodified_run(
    cfg: Config, recorded: tuple[Path, dict[str, Any]], capsys: pytest.CaptureFixture[str]
) -> None:
    path, report = recorded
    check = check_controller(path, cfg)
    assert check.passed and check.first_difference is None
    assert check.cycles == report["cycles"] and check.setpoints_compared == 2 * report["cycles"]
    assert check.equal == check.setpoints_compared
    assert cli.main(["replay", str(path), "--controller"]) == 0
    assert "PASS" in capsys.readouterr().out


def altered_copy(path: Path, out: Path, cycle: int, node: int, delta_lsb: int) -> tuple[float, float]:
    """Copy a log with the SETPOINT of ``node`` answering ``cycle`` changed by ``delta_lsb``.

    Returns (original, altered) current in A. Written with python-can's writer for ``out``'s suffix.
    """
    proto = Protocol([1, 2])
    sync_id = proto.frame_id(MessageKind.SYNC)
    sp_id = proto.frame_id(MessageKind.SETPOINT, node)
    msgs = read_all(path)
    syncs = 0
    values: tuple[float, float] | None = None
    for m in msgs:
        if m.arbitration_id == sync_id:
            syncs += 1
        elif m.arbitration_id == sp_id and syncs == cycle + 1 and values is None:
            raw = int.from_bytes(m.data[:2], "little", signed=True)
            m.data = bytearray((raw + delta_lsb).to_bytes(2, "little", signed=True) + bytes(m.data[2:]))
            values = (raw * 1e-3, (raw + delta_lsb) * 1e-3)
    assert values is not None
    with can.Logger(str(out)) as writer:
        for m in msgs:
            writer.on_message_received(m)
    return values


@pytest.mark.parametrize("suffix", [".blf", ".log"])
def test_controller_check_reports_the_exact_first_divergence(
    cfg: Config,
    recorded: tuple[Path, dict[str, Any]],
    tmp_path: Path,
    suffix: str,
    capsys: pytest.CaptureFixture[str],
) -> None:
    path, _ = recorded
    bad = tmp_path / f"altered{suffix}"
    original, altered = altered_copy(path, bad, ALTERED_CYCLE, node=2, delta_lsb=ALTER_LSB)
    check = check_controller(bad, cfg)
    assert not check.passed
    d = check.first_divergence
    assert d is not None and d == check.first_difference
    assert (d.cycle, d.drive, d.diff_lsb) == (ALTERED_CYCLE, "drive2", -ALTER_LSB)
    assert d.time_s == pytest.approx(ALTERED_CYCLE * cfg.control.period_s)
    assert d.expected_a == pytest.approx(altered) and d.got_a == pytest.approx(original)
    assert check.equal == check.setpoints_compared - 1
    rc = cli.main(["replay", str(bad), "--controller", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 1 and out["first_divergence"]["cycle"] == ALTERED_CYCLE and out["passed"] is False


def test_one_lsb_is_within_tolerance_but_still_reported(
    cfg: Config, recorded: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    path, _ = recorded
    bad = tmp_path / "one-lsb.blf"
    altered_copy(path, bad, ALTERED_CYCLE, node=1, delta_lsb=1)
    check = check_controller(bad, cfg)
    assert check.passed and check.first_divergence is None
    assert check.first_difference is not None and check.first_difference.cycle == ALTERED_CYCLE


def test_controller_check_of_a_truncated_log_fails_with_the_position(
    cfg: Config, recorded: tuple[Path, dict[str, Any]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, report = recorded
    cut = tmp_path / "cut.blf"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    check = check_controller(cut, cfg)
    assert check.error is not None and "byte " in check.error and not check.passed
    assert 0 < check.cycles < report["cycles"] and check.first_divergence is None
    assert cli.main(["replay", str(cut), "--controller"]) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "byte " in err
