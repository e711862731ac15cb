"""CiA 402 recordings readable everywhere: the exported DBC, ``analyze`` and ``replay --controller``.

Real parts: lockstep runs of ``config/cia402.yaml`` over the embedded emulated CiA 402 drives,
recorded by python-can's BLF and candump writers; the exported DBC loaded and applied by
cantools; the log read back by our readers. The references are the run's own series (what the
master sent and received) and its own metrics.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
import pytest

from dad_hil import cli
from dad_hil.config import Config, DriveProfile, load_config, shipped_file
from dad_hil.logs.analysis import analyze_log
from dad_hil.logs.controller_check import check_controller
from dad_hil.loop.run import run_rig
from dad_hil.results.metrics import METRIC_KEYS, MetricSpec, compute_metrics
from dad_hil.wire import cia402 as w
from dad_hil.wire.busload import cia402_schedule_load, schedule_load_from_config
from dad_hil.wire.dbc_export import cia402_database

RUN_S = 1.5
SERIES = ("t", "r", "theta", "i1_cmd", "i2_cmd", "i1_meas", "i2_meas", "motor1_counts", "motor2_counts")
Recording = tuple[Path, Any, dict[str, Any]]


@pytest.fixture(scope="module")
def cfg() -> Config:
    """The shipped CiA 402 rig config."""
    return load_config(shipped_file("cia402.yaml"))


@pytest.fixture(scope="module")
def runs(cfg: Config, tmp_path_factory: pytest.TempPathFactory) -> Callable[[str], Recording]:
    """Recorded lockstep runs by log suffix, made once per module: (path, RunResult, run report)."""
    base = tmp_path_factory.mktemp("cia402-runs")
    cache: dict[str, Recording] = {}

    def get(suffix: str) -> Recording:
        if suffix not in cache:
            path = base / f"run{suffix}"
            result, report = run_rig(cfg, lockstep=True, duration=RUN_S, log=str(path))
            assert result.error is None and report["cycles"] == round(RUN_S / cfg.control.period_s)
            cache[suffix] = (path, result, report)
        return cache[suffix]

    return get


def read_all(path: Path) -> list[can.Message]:
    with can.LogReader(str(path)) as reader:
        return list(reader)


def assert_metrics_equal(got: dict[str, Any], want: dict[str, Any]) -> None:
    """As tests/test_analyze.py: same keys and values (floats to pytest.approx's rel 1e-6)."""
    for key in METRIC_KEYS:
        g, v = got[key], want[key]
        if v is None or isinstance(v, bool):
            assert g == v, key
        else:
            assert g == pytest.approx(v), key


def _only_the_lockstep_warning(warnings: list[str]) -> bool:
    """No warning but, maybe, the one that a lockstep recording ran faster than real time: whether
    it fires depends on how fast this machine ran the recorded lockstep run (2.8x on an idle CI
    machine, under 2x on a loaded one), not on the analysis."""
    return all(w.startswith("SYNC ran ") and "(a lockstep run?)" in w for w in warnings)


def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = cli.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


# --- the exported DBC -----------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".blf", ".log"])
def test_exported_dbc_decodes_every_frame_to_what_the_master_sent_and_received(
    cfg: Config,
    runs: Callable[[str], Recording],
    tmp_path: Path,
    suffix: str,
    capsys: pytest.CaptureFixture[str],
) -> None:
    path, result, _ = runs(suffix)
    dbc = tmp_path / "cia402.dbc"
    rc, out, err = run_cli(
        ["export-dbc", "--config", str(shipped_file("cia402.yaml")), "--out", str(dbc)], capsys
    )
    assert rc == 0 and err == "" and out.count("\n") == 1 and str(dbc) in out
    db = cantools.database.load_file(str(dbc))
    known = {m.frame_id for m in db.messages}
    per_cycle: list[dict[str, dict[str, Any]]] = []
    asked: dict[str, set[int]] = {"drive1": set(), "drive2": set()}
    for m in read_all(path):
        assert m.arbitration_id in known, hex(m.arbitration_id)  # every frame, SDOs too
        msg = db.get_message_by_frame_id(m.arbitration_id)
        decoded = db.decode_message(m.arbitration_id, m.data, decode_choices=False)
        if msg.name.endswith("_SDO_REQUEST"):
            drive = msg.name.removesuffix("_SDO_REQUEST")
            asked[drive].add(int(decoded[f"{drive}_sdo_request_index"]))
        elif msg.name == "SYNC":
            per_cycle.append({})
        elif per_cycle and msg.name not in per_cycle[-1]:
            per_cycle[-1][msg.name] = decoded  # the first of each PDO after a SYNC is the cycle's
    n = len(result.series["t"])
    assert len(per_cycle) >= n
    for drive, indices in asked.items():  # the start-up's checks, read off the SDO messages
        assert {w.DEVICE_TYPE, w.SUPPORTED_MODES, w.MOTOR_RATED_TORQUE} <= indices, (drive, sorted(indices))
    lsb = w.current_lsb_a(cfg)
    for j, drive in enumerate(("drive1", "drive2"), start=1):
        torque = np.array([c[f"{drive}_RPDO1"][f"{drive}_target_torque"] for c in per_cycle[:n]])
        np.testing.assert_array_equal(torque * lsb, result.series[f"i{j}_cmd"], err_msg=drive)
        cw = {c[f"{drive}_RPDO1"][f"{drive}_controlword"] for c in per_cycle[:n]}
        assert cw == {w.CW_ENABLE_OPERATION}
        sw = np.array([c[f"{drive}_TPDO1"][f"{drive}_statusword"] for c in per_cycle[:n]])
        assert np.all(sw & w.SW_STATE_MASK == w.SW_OPERATION_ENABLED)
        pos = np.array([c[f"{drive}_TPDO1"][f"{drive}_position_actual"] for c in per_cycle[:n]])
        np.testing.assert_array_equal(pos, result.series[f"motor{j}_counts"], err_msg=drive)
        tq = np.array([c[f"{drive}_TPDO1"][f"{drive}_torque_actual"] for c in per_cycle[:n]])
        np.testing.assert_array_equal(tq * lsb, result.series[f"i{j}_meas"], err_msg=drive)
    load = np.array([c["drive1_TPDO2"]["drive1_load_position"] for c in per_cycle[:n]])
    np.testing.assert_array_equal(load, result.series["load_counts"])
    # The value tables: heartbeats by NMT state name.
    beat = next(m for m in read_all(path) if m.arbitration_id == w.MASTER_HEARTBEAT_COB_ID)
    assert str(db.decode_message(beat.arbitration_id, beat.data)["master_nmt_state"]) == "operational"


def test_dbc_signals_sit_where_the_master_packs_them(cfg: Config) -> None:
    """The DBC is built from the master's layouts: a frame packed with the layout's struct decodes
    in cantools to the same values, for every PDO."""
    db = cia402_database(cfg)
    for d in w.planned_pdos(cfg):
        for layout in (d.rpdo1, d.tpdo1, d.tpdo2):
            if layout is None:
                continue
            values = [(-1) ** i * (1000 + 77 * i) for i in range(len(layout.objects))]
            values = [
                v if signed else abs(v) for v, (_o, _s, signed) in zip(values, layout.fields(), strict=True)
            ]
            decoded = db.decode_message(layout.cob_id, layout.codec.pack(*values), decode_choices=False)
            msg = db.get_message_by_frame_id(layout.cob_id)
            got = [decoded[s.name] for s in sorted(msg.signals, key=lambda s: s.start)]
            assert got == values, msg.name
    assert db.get_message_by_frame_id(w.SYNC_COB_ID).length == 0
    assert db.get_message_by_name("drive2_HEARTBEAT").frame_id == 0x702
    assert db.get_message_by_name("drive1_EMCY").frame_id == 0x081


def test_export_dbc_of_a_native_config_is_the_protocol_dbc(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "native.dbc"
    rc, text, _ = run_cli(["export-dbc", "--out", str(out)], capsys)
    assert rc == 0 and "native" in text
    names = {m.name for m in cantools.database.load_file(str(out)).messages}
    shipped = {m.name for m in cantools.database.load_file(str(shipped_file("dad_hil.dbc"))).messages}
    assert names == shipped


def test_export_dbc_bad_inputs_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cia = str(shipped_file("cia402.yaml"))
    exists = tmp_path / "exists.dbc"
    exists.write_text("keep me")
    bad_cfg = tmp_path / "bad.yaml"
    bad_cfg.write_text("control: {period_s: -1}\n")
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    cases = [
        (["--config", str(bad_cfg), "--out", str(tmp_path / "x.dbc")], "bad.yaml"),
        (["--config", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "y.dbc")], "missing.yaml"),
        (["--config", cia, "--out", str(exists)], "file exists"),
        (["--config", cia, "--out", str(tmp_path)], "is a directory"),
        (["--config", cia, "--out", str(tmp_path / "no" / "such" / "dir.dbc")], "cannot write"),
        (["--config", cia, "--out", str(exists / "under-a-file.dbc")], "cannot write"),
    ]
    if os.geteuid() != 0:  # root writes anywhere
        cases.append((["--config", cia, "--out", str(locked / "z.dbc")], "cannot write"))
    try:
        for argv, what in cases:
            rc, out, err = run_cli(["export-dbc", *argv], capsys)
            lines = err.strip().splitlines()
            assert rc != 0 and out == "", argv
            assert len(lines) == 1 and lines[0].startswith("dad-hil: error: ") and what in lines[0], (
                argv,
                err,
            )
    finally:
        locked.chmod(0o700)
    assert exists.read_text() == "keep me"
    rc, _, _ = run_cli(["export-dbc", "--config", cia, "--out", str(exists), "--force"], capsys)
    assert rc == 0 and "BO_ 385 drive1_TPDO1" in exists.read_text()


def test_export_dbc_names_an_eds_without_a_mapped_object(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    eds = tmp_path / "no-60e4.eds"
    sections = shipped_file("cia402_drive.eds").read_text().split("\n[")
    eds.write_text("\n[".join(s for s in sections if not s.upper().startswith("60E4")))
    conf = tmp_path / "vendor.yaml"
    conf.write_text(
        shipped_file("cia402.yaml")
        .read_text()
        .replace("    profile: cia402", f"    profile: cia402\n    eds: {eds}", 1)
    )
    rc, _out, err = run_cli(["export-dbc", "--config", str(conf), "--out", str(tmp_path / "v.dbc")], capsys)
    lines = err.strip().splitlines()
    assert rc != 0 and len(lines) == 1 and lines[0].startswith("dad-hil: error: ") and "0x60E4" in lines[0], (
        err
    )


# --- analyze and replay --controller ---------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".blf", ".log"])
def test_analyze_of_a_cia402_recording_gives_the_run_metrics_and_series(
    cfg: Config, runs: Callable[[str], Recording], suffix: str
) -> None:
    path, result, report = runs(suffix)
    a = analyze_log(path, cfg)
    assert a.ok and a.report["error"] is None and a.report["log"]["profile"] == "cia402"
    assert_metrics_equal(a.report, report)
    for key in SERIES:
        np.testing.assert_array_equal(a.series[key], result.series[key], err_msg=key)
    cyc = a.report["cycle_stats"]
    assert cyc["recorded"] == report["cycles"] and cyc["skipped_cycles"] == 0
    assert cyc["unanswered_cycles_dropped"] == 0 and cyc["setpoints_for_other_cycles"] == 0
    assert _only_the_lockstep_warning(a.report["warnings"])
    log = a.report["log"]
    assert log["malformed_frames"] == 0 and log["foreign_frames"] == 0
    assert log["messages"]["SYNC"] >= report["cycles"] and log["messages"]["MASTER_HEARTBEAT"] > 0
    assert a.report["drives"]["drive1"]["commands"] == {"DISABLE": 1}  # the shutdown's
    assert a.report["bus_load"]["schedule_worst_case"] == schedule_load_from_config(cfg).worst_load


def test_a_native_config_recognises_a_cia402_recording_by_its_sync(
    runs: Callable[[str], Recording], capsys: pytest.CaptureFixture[str]
) -> None:
    path, _, report = runs(".blf")
    native = load_config()
    assert native.profile is DriveProfile.NATIVE
    a = analyze_log(path, native)
    assert a.report["log"]["profile"] == "cia402" and "SYNC" in a.report["log"]["profile_from"]
    assert_metrics_equal(a.report, report)
    rc, out, _ = run_cli(["analyze", str(path), "--json"], capsys)
    assert rc == 0 and json.loads(out)["iae"] == pytest.approx(report["iae"])


def test_cli_analyze_and_replay_controller_with_the_cia402_config(
    runs: Callable[[str], Recording], capsys: pytest.CaptureFixture[str]
) -> None:
    path, _, report = runs(".log")
    cia = str(shipped_file("cia402.yaml"))
    rc, out, _ = run_cli(["analyze", "--config", cia, str(path), "--json"], capsys)
    assert rc == 0
    got = json.loads(out)
    assert_metrics_equal(got, report)
    rc, out, _ = run_cli(["replay", str(path), "--controller", "--config", cia, "--json"], capsys)
    check = json.loads(out)
    assert (
        rc == 0 and check["passed"] and check["equal"] == check["setpoints_compared"] == 2 * report["cycles"]
    )


def test_replay_controller_finds_an_altered_target_torque(
    cfg: Config, runs: Callable[[str], Recording], tmp_path: Path
) -> None:
    path, _, _ = runs(".blf")
    msgs = read_all(path)
    cycle, syncs, rpdo2 = 300, 0, w.RPDO1_BASE + 2
    for m in msgs:
        if m.arbitration_id == w.SYNC_COB_ID:
            syncs += 1
        elif m.arbitration_id == rpdo2 and syncs == cycle + 1:
            raw = int.from_bytes(m.data[2:4], "little", signed=True)
            m.data = bytearray(bytes(m.data[:2]) + (raw + 5).to_bytes(2, "little", signed=True))
            break
    bad = tmp_path / "altered.blf"
    with can.Logger(str(bad)) as writer:
        for m in msgs:
            writer.on_message_received(m)
    check = check_controller(bad, cfg)
    d = check.first_divergence
    assert not check.passed and d is not None and (d.cycle, d.drive, d.diff_lsb) == (cycle, "drive2", -5)
    assert check.equal == check.setpoints_compared - 1


def test_damaged_cia402_logs_give_the_readable_part(
    cfg: Config, runs: Callable[[str], Recording], tmp_path: Path
) -> None:
    path, result, _ = runs(".log")
    lines = path.read_text().splitlines(keepends=True)
    # A garbage line in the middle is skipped and the read goes on: every cycle but none lost.
    mid = len(lines) // 2
    garbled = tmp_path / "garbled.log"
    garbled.write_text("".join([*lines[:mid], "garbage !!! not a frame\n", *lines[mid:]]))
    a = analyze_log(garbled, cfg)
    assert a.error is not None and a.report["log"]["damage"]["damaged_units"] == 1
    assert a.report["cycles"] == len(result.series["t"])
    # A file cut short: the metrics of the cycles before the cut.
    cut = tmp_path / "cut.log"
    cut.write_text("".join(lines[: int(len(lines) * 0.6)]) + lines[int(len(lines) * 0.6)][:10])
    a = analyze_log(cut, cfg)
    n = a.report["cycles"]
    assert a.error is not None and 0 < n < len(result.series["t"])
    part = {k: np.asarray(v)[:n] for k, v in result.series.items()}
    want = compute_metrics(part, MetricSpec.from_config(cfg, None, w.current_lsb_a(cfg)))
    assert_metrics_equal(a.report, want)


# --- bus load ------------------------------------------------------------------------------------


def test_the_schedule_counts_the_master_heartbeat_and_the_planned_pdo_sizes(cfg: Config) -> None:
    with_master = schedule_load_from_config(cfg)
    without = cia402_schedule_load(0.001, 1e6, 2, 0.1, master_heartbeat=False)
    assert with_master.heartbeats == 3 and "3 heartbeats per 100 ms" in with_master.describe()
    one_beat = with_master.heartbeat_load / 3
    assert with_master.worst_load == pytest.approx(without.worst_load + one_beat)
    assert with_master.worst_load == pytest.approx(0.61195)  # README: 61.2 % at 1 kHz, 1 Mbit/s
    sizes = [d.rpdo1.size for d in w.planned_pdos(cfg)] + [d.tpdo1.size for d in w.planned_pdos(cfg)]
    tpdo2 = [d.tpdo2.size for d in w.planned_pdos(cfg) if d.tpdo2 is not None]
    assert sizes == [4, 4, 8, 8] and tpdo2 == [4]  # what cia402_schedule_load counts


def test_a_real_time_recording_counts_skipped_slots_from_the_sync_timestamps(
    cfg: Config, runs: Callable[[str], Recording], tmp_path: Path
) -> None:
    """The same frames re-timed as the real-time loop sends them (SYNC k on the grid t0 + k·T, small
    jitter) with two slots skipped after cycle 500: the cycle indices follow the grid."""
    path, result, _ = runs(".blf")
    period = cfg.control.period_s
    rng = np.random.default_rng(7)
    msgs = read_all(path)
    first = next(i for i, m in enumerate(msgs) if m.arbitration_id == w.SYNC_COB_ID)
    t0 = msgs[first].timestamp
    cycle, slot_offset = -1, 0.0
    for m in msgs[first:]:
        if m.arbitration_id == w.SYNC_COB_ID:
            cycle += 1
            slot = cycle + (2 if cycle > 500 else 0)
            base = t0 + slot * period + rng.uniform(0, 20e-6)
            slot_offset = 0.0
        slot_offset += 10e-6  # the frames of a cycle follow its SYNC within the period
        m.timestamp = base + slot_offset
    timed = tmp_path / "real-time.blf"
    with can.Logger(str(timed)) as writer:
        for m in msgs:
            writer.on_message_received(m)
    a = analyze_log(timed, cfg)
    n = len(result.series["t"])
    want_k = np.arange(n) + np.where(np.arange(n) > 500, 2, 0)
    np.testing.assert_array_equal(a.rows.k, want_k)
    assert a.report["cycle_stats"]["skipped_cycles"] == 2 and a.report["timing"]["gaps"] == 1
    np.testing.assert_array_equal(a.series["i1_cmd"], result.series["i1_cmd"])  # the same frames


def test_a_run_stopped_by_an_emcy_analyzes_to_its_own_series_and_names_the_emcy(
    cfg: Config, channel: str, tmp_path: Path
) -> None:
    """An EMCY mid-run: the master stops with an unanswered cycle and shuts down; the log's cycles
    are the run's (the stopped one left out, as the run leaves it out) and the report names the EMCY."""
    import threading

    from dad_hil.loop.controller import Controller, loop_link
    from dad_hil.loop.recording import Recorder
    from firmware_model.cia402 import Cia402Rig

    path = tmp_path / "emcy.blf"
    with Recorder(path) as recorder:
        rig = Cia402Rig(cfg, can.Bus(interface="virtual", channel=channel, receive_own_messages=False))
        bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        try:
            ctl = Controller(
                cfg,
                loop_link(bus, cfg, name="test bus", recorder=recorder, peer_in_process=True),
                lockstep=True,
            )

            def trip() -> None:
                if rig.wait_for_syncs(400, timeout=60.0):
                    with rig.lock:
                        rig.slaves[1].drive.trip(0x2310)

            t = threading.Thread(target=trip, daemon=True)
            t.start()
            result = ctl.run(5.0)
            t.join()
        finally:
            bus.shutdown()
            rig.close()
    assert result.stop_reason == "safety stop" and "EMCY 0x2310" in str(result.error)
    a = analyze_log(path, cfg)
    n = len(result.series["t"])
    assert a.report["cycles"] == n > 0
    for key in SERIES:
        np.testing.assert_array_equal(a.series[key], result.series[key], err_msg=key)
    emcy = a.report["log"]["cia402"]["drive2"]
    assert emcy["emcy_total"] >= 1 and emcy["emcy"][0]["code"] == "0x2310"
    assert emcy["emcy"][0]["meaning"] == "continuous over-current"
    assert any("drive2: " in line and "0x2310" in line for line in a.report["warnings"])
    assert a.report["log"]["cia402"]["drive1"]["rated_torque_from"].startswith("the recording's SDO answer")
    check = check_controller(path, cfg)
    assert check.passed and check.equal == check.setpoints_compared


@pytest.mark.parametrize("chunk_frames", [1, 5, 64])
def test_chunk_boundaries_anywhere_give_the_same_cycles(
    cfg: Config, runs: Callable[[str], Recording], chunk_frames: int
) -> None:
    """Rows held back across chunks (a SYNC whose first RPDO is in the next chunk): any chunking
    rebuilds the same cycles, the shutdown's included."""
    path, result, report = runs(".log")
    a = analyze_log(path, cfg, chunk_frames=chunk_frames)
    assert a.report["cycles"] == report["cycles"] and _only_the_lockstep_warning(a.report["warnings"])
    for key in SERIES:
        np.testing.assert_array_equal(a.series[key], result.series[key], err_msg=key)
    assert a.report["drives"]["drive1"]["commands"] == {"DISABLE": 1}
