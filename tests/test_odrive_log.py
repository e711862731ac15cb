"""ODrive recordings readable everywhere: the exported DBC, ``analyze`` and ``replay --controller``.

Real parts: lockstep runs of ``config/odrive.yaml`` (with its CiA 406 load encoder, and with
``load_encoder.profile: none``) over the embedded emulated ODrive axes, recorded by python-can's
BLF and candump writers; the DBC of ``dad-hil export-dbc`` loaded and applied by cantools; the log
read back by our readers. The references are the run's own series and metrics.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
import pytest

from dad_hil import cli
from dad_hil.config import Config, LoadEncoderProfile, load_config, shipped_file
from dad_hil.logs.analysis import analyze_log
from dad_hil.logs.controller_check import check_controller
from dad_hil.loop.run import run_rig
from dad_hil.results.metrics import METRIC_KEYS, MetricSpec, compute_metrics
from dad_hil.wire import odrive as w
from dad_hil.wire.busload import schedule_load_from_config

RUN_S = 1.0
SERIES = (
    "t", "r", "theta", "i1_cmd", "i2_cmd", "i1_meas", "i2_meas", "motor1_counts", "motor2_counts", "load_counts",
)  # fmt: skip
ENCODERS = ("cia406", "none")
Recording = tuple[Path, Any, dict[str, Any]]
LOCKSTEP_WARNING = "faster than the period (a lockstep run?)"


def config_for(encoder: str) -> Config:
    """The shipped ODrive config, with its CiA 406 encoder or with none."""
    cfg = load_config(shipped_file("odrive.yaml"))
    if encoder == "none":
        cfg = dataclasses.replace(
            cfg, load_encoder=dataclasses.replace(cfg.load_encoder, profile=LoadEncoderProfile.NONE)
        )
    return cfg


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Callable[[str, str], Recording]:
    """Recorded lockstep runs by (encoder, log suffix), made once per module."""
    base = tmp_path_factory.mktemp("odrive-runs")
    cache: dict[tuple[str, str], Recording] = {}

    def get(encoder: str, suffix: str) -> Recording:
        if (encoder, suffix) not in cache:
            cfg = config_for(encoder)
            path = base / f"run-{encoder}{suffix}"
            result, report = run_rig(cfg, lockstep=True, duration=RUN_S, log=str(path))
            assert result.error is None and report["cycles"] == round(RUN_S / cfg.control.period_s)
            cache[encoder, suffix] = (path, result, report)
        return cache[encoder, suffix]

    return get


def read_all(path: Path) -> list[can.Message]:
    with can.LogReader(str(path)) as reader:
        return list(reader)


def write_all(path: Path, msgs: list[can.Message]) -> Path:
    with can.Logger(str(path)) as writer:
        for m in msgs:
            writer.on_message_received(m)
    return path


def assert_metrics_equal(got: dict[str, Any], want: dict[str, Any]) -> None:
    """As tests/test_cia402_log.py: same keys and values (floats to pytest.approx's rel 1e-6)."""
    for key in METRIC_KEYS:
        g, v = got[key], want[key]
        if v is None or isinstance(v, bool):
            assert g == v, key
        else:
            assert g == pytest.approx(v), key


def assert_series_equal(got: dict[str, Any], want: dict[str, Any], n: int | None = None) -> None:
    for key in SERIES:
        np.testing.assert_array_equal(got[key], np.asarray(want[key])[:n], err_msg=key)


def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = cli.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def is_torque(m: can.Message, node: int | None = None) -> bool:
    n, cmd = w.split_id(m.arbitration_id)
    return not m.is_remote_frame and cmd == w.SET_INPUT_TORQUE and n in ((0, 1) if node is None else (node,))


# --- the exported DBC -----------------------------------------------------------------------------


@pytest.mark.parametrize(("encoder", "suffix"), [("cia406", ".blf"), ("none", ".log")])
def test_exported_dbc_decodes_every_frame_to_what_the_controller_sent_and_received(
    runs: Callable[[str, str], Recording],
    tmp_path: Path,
    encoder: str,
    suffix: str,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Frame by frame with cantools: one Set_Input_Torque per axis per cycle equal to the run's
    setpoint, the estimates the run's motor counts, the encoder's TPDO the run's load angle."""
    path, result, _ = runs(encoder, suffix)
    cfg = config_for(encoder)
    dbc = tmp_path / "odrive.dbc"
    argv = ["export-dbc", "--config", str(shipped_file("odrive.yaml")), "--out", str(dbc)]
    if encoder == "none":
        argv += ["--set", "load_encoder.profile=none"]
    rc, out, err = run_cli(argv, capsys)
    assert rc == 0 and err == "" and str(dbc) in out
    db = cantools.database.load_file(str(dbc))
    known = {m.frame_id for m in db.messages}
    enc = cfg.load_encoder.node_id
    torques: dict[int, list[float]] = {0: [], 1: []}
    est: dict[int, list[float]] = {0: [], 1: []}
    tpdo: list[int] = []
    sdo = 0
    for m in read_all(path):
        assert m.arbitration_id in known, hex(m.arbitration_id)  # the encoder's SDO start-up too
        if m.is_remote_frame:
            continue
        decoded = db.decode_message(m.arbitration_id, m.data, decode_choices=False)
        node, cmd = w.split_id(m.arbitration_id)
        if encoder == "cia406" and m.arbitration_id in (0x580 + enc, 0x600 + enc):
            sdo += 1
            index = decoded[f"Encoder{enc}_sdo_{'request' if m.arbitration_id > 0x600 else 'response'}_index"]
            assert index in (0x1000, 0x6001, 0x1800, 0x1A00, 0x1017), hex(index)
        elif m.arbitration_id == 0x180 + enc and encoder == "cia406":
            # 0x6004 is UNSIGNED32 (CiA 406): a load below the encoder's zero is 2^32 - counts on
            # the wire, and the controller's 32-bit unwrapper places it nearest 0 (a negative count).
            tpdo.append((int(decoded["Position_Value"]) + (1 << 31)) % (1 << 32) - (1 << 31))
        elif cmd == w.SET_INPUT_TORQUE and node in (0, 1):
            torques[node].append(float(decoded["Input_Torque"]))
        elif cmd == w.ENCODER_ESTIMATES and node in (0, 1):
            est[node].append(float(decoded["Pos_Estimate"]))
    n = len(result.series["t"])
    kt, cpr = cfg.rig.motor.torque_constant_nm_per_a, cfg.rig.sensors.motor_encoder_cpr
    for j in (0, 1):
        assert (
            len(torques[j]) == n + 2
        )  # the start-up's zero (first tick), one per cycle, the shutdown's zero
        np.testing.assert_array_equal(np.array(torques[j][1 : n + 1]) / kt, result.series[f"i{j + 1}_cmd"])
        motor = np.rint(np.array(est[j][:n]) * cpr)  # the estimates of ticks 0..n-1
        np.testing.assert_array_equal(motor, result.series[f"motor{j + 1}_counts"])
    if encoder == "cia406":
        np.testing.assert_array_equal(np.array(tpdo[:n]), result.series["load_counts"])
        assert sdo == 2 * 9  # 2 uploads + 7 downloads, each answered


# --- analyze and replay --controller ---------------------------------------------------------------


@pytest.mark.parametrize("encoder", ENCODERS)
@pytest.mark.parametrize("suffix", [".blf", ".log"])
def test_analyze_of_an_odrive_recording_gives_the_run_metrics_and_series(
    runs: Callable[[str, str], Recording], encoder: str, suffix: str
) -> None:
    path, result, report = runs(encoder, suffix)
    cfg = config_for(encoder)
    a = analyze_log(path, cfg)
    assert a.ok and a.report["error"] is None and a.report["log"]["profile"] == "odrive"
    assert_metrics_equal(a.report, report)
    assert_series_equal(a.series, result.series)
    cyc = a.report["cycle_stats"]
    assert cyc["recorded"] == report["cycles"] and cyc["skipped_cycles"] == 0
    assert cyc["unanswered_cycles_dropped"] == 0 and cyc["setpoints_for_other_cycles"] == 0
    assert (
        cyc["stale_feedback"] == 0 and cyc["duplicate_feedback"] == 0 and cyc["frames_before_first_sync"] == 0
    )
    assert all(LOCKSTEP_WARNING in line for line in a.report["warnings"]), a.report["warnings"]
    log = a.report["log"]
    assert log["malformed_frames"] == 0 and log["foreign_frames"] == 0
    assert log["messages"]["Axis1_Set_Input_Torque"] == report["cycles"] + 2
    assert log["messages"].get("SYNC", 0) == (report["cycles"] if encoder == "cia406" else 0)
    assert a.report["drives"]["drive1"]["commands"] == {"DISABLE": 1}  # the shutdown's Set_Axis_State
    od = log["odrive"]
    assert od["drive2"]["last_axis_state"] == "IDLE" and od["drive2"]["axis_errors"] == []
    assert (od["load_encoder"] is None) == (encoder == "none")
    assert a.report["bus_load"]["schedule_worst_case"] == schedule_load_from_config(cfg).worst_load
    check = check_controller(path, cfg)
    assert check.passed and check.equal == check.setpoints_compared == 2 * report["cycles"]


def test_cli_analyze_and_replay_controller_with_the_odrive_config(
    runs: Callable[[str, str], Recording], capsys: pytest.CaptureFixture[str]
) -> None:
    path, _, report = runs("none", ".log")
    od = str(shipped_file("odrive.yaml"))
    no_enc = ["--set", "load_encoder.profile=none"]
    rc, out, _ = run_cli(["analyze", "--config", od, *no_enc, str(path), "--json"], capsys)
    assert rc == 0
    assert_metrics_equal(json.loads(out), report)
    rc, out, _ = run_cli(["replay", str(path), "--controller", "--config", od, *no_enc, "--json"], capsys)
    check = json.loads(out)
    assert (
        rc == 0 and check["passed"] and check["equal"] == check["setpoints_compared"] == 2 * report["cycles"]
    )


@pytest.mark.parametrize("encoder", ENCODERS)
def test_replay_controller_finds_an_altered_torque_in_float32_steps(
    runs: Callable[[str, str], Recording], tmp_path: Path, encoder: str
) -> None:
    """Cycle 300's torque of axis 1 raised by 5 float32 steps: the check names that cycle and drive."""
    path, _, _ = runs(encoder, ".blf")
    msgs = read_all(path)
    cycle, seen = 300, -1  # torque frames of axis 1 so far; the first is the start-up's zero
    for m in msgs:
        if is_torque(m, 1):
            seen += 1
            if seen == cycle + 1:
                bits = int.from_bytes(m.data[:4], "little") + 5
                m.data = bytearray(bits.to_bytes(4, "little") + bytes(m.data[4:]))
                break
    check = check_controller(write_all(tmp_path / "altered.blf", msgs), config_for(encoder))
    d = check.first_divergence
    assert not check.passed and d is not None and (d.cycle, d.drive) == (cycle, "drive2")
    assert abs(d.diff_lsb) == 5 and check.equal == check.setpoints_compared - 1


def test_damaged_odrive_logs_give_the_readable_part(
    runs: Callable[[str, str], Recording], tmp_path: Path
) -> None:
    path, result, _ = runs("cia406", ".log")
    cfg = config_for("cia406")
    lines = path.read_text().splitlines(keepends=True)
    mid = len(lines) // 2
    garbled = tmp_path / "garbled.log"
    garbled.write_text("".join([*lines[:mid], "garbage !!! not a frame\n", *lines[mid:]]))
    a = analyze_log(garbled, cfg)
    assert a.error is not None and a.report["log"]["damage"]["damaged_units"] == 1
    assert a.report["cycles"] == len(result.series["t"])
    cut = tmp_path / "cut.log"
    cut.write_text("".join(lines[: int(len(lines) * 0.6)]) + lines[int(len(lines) * 0.6)][:10])
    a = analyze_log(cut, cfg)
    n = a.report["cycles"]
    assert a.error is not None and 0 < n < len(result.series["t"])
    part = {k: np.asarray(v)[:n] for k, v in result.series.items()}
    assert_metrics_equal(a.report, compute_metrics(part, MetricSpec.from_config(cfg, None, 0.0)))
    assert_series_equal(a.series, result.series, n)


def test_the_encoder_position_is_unsigned32_and_crosses_2_pow_31_without_a_jump(
    runs: Callable[[str, str], Recording], tmp_path: Path
) -> None:
    """0x6004 is UNSIGNED32: the recorded positions moved so that the middle of the swing is at
    2^31, where the top bit flips. The rebuilt load counts are the run's plus that offset (less
    2^32 when the first lands above 2^31: the unwrapper places it nearest 0), with no jump."""
    path, result, _ = runs("cia406", ".blf")
    enc = config_for("cia406").load_encoder.node_id
    msgs = read_all(path)
    tpdos = [m for m in msgs if m.arbitration_id == 0x180 + enc]
    signed = [(int.from_bytes(m.data[:4], "little") + (1 << 31)) % (1 << 32) - (1 << 31) for m in tpdos]
    offset = (1 << 31) - (min(signed) + max(signed)) // 2
    if signed[0] + offset >= 1 << 31:
        offset -= 1 << 32  # the first reading is placed nearest 0
    moved = []
    for m in tpdos:
        raw = (int.from_bytes(m.data[:4], "little") + offset) % (1 << 32)
        m.data = bytearray(raw.to_bytes(4, "little"))
        moved.append(raw)
    assert max(moved) >= 1 << 31 and min(moved) < 1 << 31  # the top bit does flip
    a = analyze_log(write_all(tmp_path / "moved.blf", msgs), config_for("cia406"))
    n = len(result.series["t"])
    np.testing.assert_array_equal(a.series["load_counts"][:n], result.series["load_counts"] + offset)


@pytest.mark.parametrize("encoder", ENCODERS)
def test_a_real_time_recording_counts_skipped_slots_from_the_timestamps(
    runs: Callable[[str, str], Recording], tmp_path: Path, encoder: str
) -> None:
    """The frames re-timed as the real-time loop sends them (cycle c at its slot t0 + c·T, small
    jitter) with two slots skipped after cycle 500: the cycle indices follow the grid. With the
    encoder the SYNC timestamps say so, without one those of each cycle's first torque."""
    path, result, _ = runs(encoder, ".blf")
    cfg = config_for(encoder)
    period = cfg.control.period_s
    rng = np.random.default_rng(7)
    msgs = read_all(path)
    first_torque = next(i for i, m in enumerate(msgs) if is_torque(m))
    cycle, pair, t0, offset = -1, 0, msgs[first_torque].timestamp, 0.0
    base = t0
    for m in msgs[first_torque:]:
        opens = (m.arbitration_id == 0x080 and not m.is_remote_frame) if encoder == "cia406" else pair == 2
        if opens:
            cycle, pair, offset = cycle + 1, 0, 0.0
            base = t0 + (cycle + (2 if cycle > 500 else 0) + 1) * period + rng.uniform(0, 20e-6)
        pair += is_torque(m)
        offset += 10e-6  # the frames of a cycle follow its start within the period
        m.timestamp = base + offset
    a = analyze_log(write_all(tmp_path / "real-time.blf", msgs), cfg)
    n = len(result.series["t"])
    want_k = np.arange(n) + np.where(np.arange(n) > 500, 2, 0)
    np.testing.assert_array_equal(a.rows.k, want_k)
    assert a.report["cycle_stats"]["skipped_cycles"] == 2 and a.report["timing"]["gaps"] == 1
    np.testing.assert_array_equal(a.series["i1_cmd"], result.series["i1_cmd"])  # the same frames


@pytest.mark.parametrize("chunk_frames", [1, 5, 64])
def test_chunk_boundaries_anywhere_give_the_same_cycles(
    runs: Callable[[str, str], Recording], chunk_frames: int
) -> None:
    """Rows held back across chunks (a torque pair whose next commands are in the next chunk):
    any chunking rebuilds the same cycles, the shutdown's included."""
    path, result, report = runs("none", ".log")
    a = analyze_log(path, config_for("none"), chunk_frames=chunk_frames)
    assert a.report["cycles"] == report["cycles"]
    assert_series_equal(a.series, result.series)
    assert a.report["drives"]["drive1"]["commands"] == {"DISABLE": 1}


@pytest.mark.parametrize("encoder", ENCODERS)
def test_a_run_stopped_by_an_axis_error_analyzes_to_its_own_series_and_names_the_error(
    channel: str, tmp_path: Path, encoder: str
) -> None:
    """An encoder failure of axis 0 at tick 300: the controller stops at the next heartbeat and
    shuts down; the log's cycles are the run's (the stopped one left out, as the run leaves it out)
    and the report names the axis error the heartbeat carried."""
    from dad_hil.loop.controller import Controller, loop_link
    from dad_hil.loop.recording import Recorder
    from firmware_model.odrive.embedded import EmbeddedOdriveRig

    cfg = config_for(encoder)
    path = tmp_path / "axis-error.blf"
    with Recorder(path) as recorder, EmbeddedOdriveRig(cfg, channel, lockstep=True) as emu:
        bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        try:
            rig, serve = emu.rig, emu.service
            assert rig is not None

            def service() -> None:  # the rig's own service, with an encoder failure at tick 300
                serve()
                if rig.ticks == 300 and rig.axes[0].closed_loop:
                    rig.axes[0].axis_error, rig.axes[0].encoder_error = 0x100, 0x4
                    rig.axes[0].fail()

            link = loop_link(
                bus, cfg, name="test bus", service=service, recorder=recorder, peer_in_process=True
            )
            result = Controller(cfg, link, lockstep=True).run(5.0)
        finally:
            bus.shutdown()
    assert result.stop_reason == "safety stop" and "ENCODER_FAILED" in str(result.error)
    a = analyze_log(path, cfg)
    n = len(result.series["t"])
    assert a.report["cycles"] == n >= 300
    assert_series_equal(a.series, result.series)
    cyc = a.report["cycle_stats"]
    if encoder == "cia406":  # the stopped cycle's SYNC opened it; unanswered, it is dropped
        assert (cyc["unanswered_cycles_dropped"], cyc["stale_feedback"]) == (1, 0)
    else:  # no frame marks the stopped cycle's start: its two estimates are stale in the one before
        assert (cyc["unanswered_cycles_dropped"], cyc["stale_feedback"]) == (0, 2)
    errors = a.report["log"]["odrive"]["drive1"]["axis_errors"]
    assert errors and errors[0]["axis_error"] == "0x100" and errors[0]["names"] == "ENCODER_FAILED"
    assert any(line.startswith("drive1: ") and "ENCODER_FAILED" in line for line in a.report["warnings"])
    check = check_controller(path, cfg)
    assert check.passed and check.equal == check.setpoints_compared
