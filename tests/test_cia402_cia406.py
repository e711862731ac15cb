"""The CiA 406 load encoder with the CiA 402 drive profile (``profile: cia402`` +
``load_encoder.profile: cia406``): the law's load angle from the encoder's TPDO1 (0x6004).

Real python-can virtual buses, canopen's real classes on both sides (the master's SDO client,
the encoder's and the drives' LocalNodes on the emulated rig's network), real log files read
back with the exported DBC in cantools. No mocks; nothing is timed.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from dad_hil import cli
from dad_hil.config import Config, load_config, shipped_file
from dad_hil.logs.analysis import analyze_log
from dad_hil.logs.controller_check import check_controller
from dad_hil.loop.controller import Controller, RunResult, loop_link
from dad_hil.loop.run import run_rig
from dad_hil.sim.offline import simulate
from dad_hil.wire import cia402 as w
from dad_hil.wire.busload import frame_time_s, schedule_load_from_config
from dad_hil.wire.dbc_export import dbc_text
from firmware_model.cia402 import Cia402Rig, State
from tests.test_cia402_master import rig_and_controller

CIA402_YAML = shipped_file("cia402.yaml")
ENC = 16
WITH_ENCODER = {"load_encoder.profile": "cia406", "load_encoder.node_id": ENC}
SET = ["--set", "load_encoder.profile=cia406", "--set", f"load_encoder.node_id={ENC}"]
SIGNALS = ("theta", "i1_cmd", "i2_cmd", "i1_meas", "i2_meas", "load_counts", "motor1_counts", "motor2_counts")


@pytest.fixture(scope="module")
def enc_cfg() -> Config:
    return load_config(CIA402_YAML).with_changes(**WITH_ENCODER)


def _wait_for(what: Callable[[], bool]) -> bool:
    """A state that crosses a thread (canopen's notifier): bounded, not timed."""
    end = time.monotonic() + 10.0
    while not what() and time.monotonic() < end:
        time.sleep(0.002)
    return what()


@pytest.mark.parametrize(
    ("allocation", "encoder"), [("dad-constant", True), ("single", True), ("single", False)]
)
def test_lockstep_run_equals_simulate_bit_for_bit(enc_cfg: Config, allocation: str, encoder: bool) -> None:
    """Also without the encoder for ``single``: the CiA 402 rig disengages motor 2 as the simulator does."""
    cfg = enc_cfg.with_changes(**{"control.allocation": allocation})
    if not encoder:
        cfg = cfg.with_changes(**{"load_encoder.profile": "none"})
    out = run_rig(cfg, lockstep=True, duration=2.0)
    assert out.result.error is None and out.result.stop_reason == "completed"
    assert out.result.stats.cycles == 2000 and out.result.stats.stale_feedback == 0
    sim = simulate(cfg, duration_s=2.0).as_dict()
    for name in (*SIGNALS, "true_theta"):
        np.testing.assert_array_equal(out.result.series[name], sim[name], err_msg=name)
    assert np.any(out.result.series["i1_cmd"] != 0.0)  # the law drove the motors
    assert np.any(out.result.series["load_counts"] < 0)  # the load swung below the encoder's zero


def test_startup_configures_the_encoder_and_the_first_drive_sends_no_tpdo2(
    enc_cfg: Config, channel: str
) -> None:
    with rig_and_controller(enc_cfg, channel) as (rig, ctl):
        result = ctl.run(0.2)
        assert result.error is None, result.error
        assert rig.wait_for_syncs(ctl.stats.cycles + 2)  # the shutdown's two SYNCs
        enc = rig.encoder
        assert enc is not None
        node = enc.node

        def u(index: int, sub: int = 0) -> int:
            return int.from_bytes(node.get_data(index, sub), "little")

        assert u(0x1A00, 0) == 1 and u(0x1A00, 1) == 0x60040020  # what the master mapped
        assert u(0x1800, 1) == 0x180 + ENC and u(0x1800, 2) == 1 and u(0x1017) == 100
        assert enc.tpdos == ctl.stats.cycles + 2  # one per SYNC while OPERATIONAL
        assert _wait_for(lambda: enc.state == "PRE-OPERATIONAL")  # the shutdown's NMT
        assert not any(c.valid for s in rig.slaves for c in s.tpdo.channels[1:])  # no drive sends TPDO2
        assert all(s.drive.state is State.SWITCH_ON_DISABLED for s in rig.slaves)
        assert ctl.stats.cycles == 200 and ctl.stats.stale_feedback == 0 and ctl.stats.foreign_frames == 0


def test_a_missing_encoder_is_refused_before_any_drive_is_touched(enc_cfg: Config, channel: str) -> None:
    cfg = enc_cfg.with_changes(**{"realtime.startup_timeout_s": 0.2})
    rig_cfg = enc_cfg.with_changes(**{"load_encoder.node_id": 17})  # on the bus as node 17
    with rig_and_controller(cfg, channel, rig_cfg) as (rig, ctl):
        result = ctl.run(0.05)
        assert all(
            s.nmt_state == "PRE-OPERATIONAL" and s.drive.state is not State.OPERATION_ENABLED
            for s in rig.slaves
        )
    line = str(result.error)
    assert line.startswith(
        f"load encoder (CiA 406 node {ENC}): device type 0x1000: no SDO answer on test bus"
    )
    assert line.endswith("is it powered and on this bus?") and "\n" not in line


def test_a_wrong_resolution_is_refused_naming_the_encoder(enc_cfg: Config, channel: str) -> None:
    with rig_and_controller(enc_cfg, channel) as (rig, ctl):
        assert rig.encoder is not None
        rig.encoder.node.set_data(0x6001, 0, (1024).to_bytes(4, "little"))
        result = ctl.run(0.05)
    assert str(result.error) == (
        f"load encoder (CiA 406 node {ENC}): measuring units per revolution 0x6001 = 1024, the config"
        " says 4000; start-up refused"
    )


def _at_sync(rig: Cia402Rig, k: int, act: Callable[[], None]) -> threading.Thread:
    """Run ``act`` once the rig has handled ``k`` SYNCs (from another thread)."""

    def wait() -> None:
        if rig.wait_for_syncs(k, timeout=60.0):
            act()

    t = threading.Thread(target=wait, daemon=True)
    t.start()
    return t


def _stopped(result: RunResult, ctl: Controller, rig: Cia402Rig) -> str:
    assert result.stop_reason == "safety stop"
    assert all(s.drive.current_a == 0.0 and s.drive.state is not State.OPERATION_ENABLED for s in rig.slaves)
    return str(result.error)


def test_an_emcy_of_the_load_encoder_is_a_safe_stop_naming_it(enc_cfg: Config, channel: str) -> None:
    with rig_and_controller(enc_cfg, channel) as (rig, ctl):
        enc = rig.encoder
        assert enc is not None
        t = _at_sync(rig, 100, lambda: enc._send(0x080 + ENC, bytes((0x00, 0x50, 0x01, 0, 0, 0, 0, 0))))
        result = ctl.run(5.0)
        t.join(10.0)
        line = _stopped(result, ctl, rig)
    assert line == (
        f"load encoder (CiA 406 node {ENC}) sent EMCY 0x5000 ({w.emcy_text(0x5000)}), error register 0x01;"
        f" stopped the rig at cycle {ctl.stats.stop_cycle}"
    )
    assert 99 <= ctl.stats.stop_cycle <= 110


def test_a_silent_load_encoder_is_a_safe_stop_naming_it(enc_cfg: Config, channel: str) -> None:
    """Its producer heartbeat (every 100 SYNCs) switched off at SYNC 150: the master stops three
    periods (300 SYNCs) after the last beat it heard, the one of about SYNC 100."""
    with rig_and_controller(enc_cfg, channel) as (rig, ctl):
        enc = rig.encoder
        assert enc is not None
        t = _at_sync(rig, 150, lambda: enc.node.set_data(0x1017, 0, (0).to_bytes(2, "little")))
        result = ctl.run(5.0)
        t.join(10.0)
        line = _stopped(result, ctl, rig)
    assert line.startswith(
        f"load encoder (CiA 406 node {ENC}) sent no heartbeat for 301 cycles (0x1017 = 100 ms;"
    )
    assert 390 <= ctl.stats.stop_cycle <= 420


# --- recordings: the exported DBC, analyze, replay --controller, bus load ----------------------


@pytest.fixture(scope="module")
def recording(
    enc_cfg: Config, tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, RunResult, dict[str, object]]:
    path = tmp_path_factory.mktemp("cia406") / "run.blf"
    out = run_rig(enc_cfg, lockstep=True, duration=1.0, log=str(path))
    assert out.result.error is None
    return path, out.result, out.report


def test_every_frame_decodes_with_the_exported_dbc(
    enc_cfg: Config, recording: tuple[Path, RunResult, dict[str, object]]
) -> None:
    path, result, _ = recording
    db = cantools.database.load_string(dbc_text(enc_cfg), database_format="dbc")
    known = {m.frame_id for m in db.messages}
    n = len(result.series["t"])
    positions, sdo, seen = [], 0, set()
    with can.LogReader(str(path)) as reader:
        for m in reader:
            assert m.arbitration_id in known, hex(m.arbitration_id)
            decoded = db.decode_message(m.arbitration_id, m.data, decode_choices=False)
            seen.add(m.arbitration_id)
            if m.arbitration_id == 0x180 + ENC:
                positions.append(int(decoded["load_encoder_position_value"]))
            sdo += m.arbitration_id in (0x580 + ENC, 0x600 + ENC)
    assert 0x281 not in seen and 0x700 + ENC in seen  # no TPDO2 of drive 1; the encoder's heartbeat
    assert sdo == 2 * 9  # the encoder's start-up: 2 uploads and 7 downloads, each answered
    wire = np.array(positions[:n], np.int64)
    np.testing.assert_array_equal((result.series["load_counts"].astype(np.int64)) % (1 << 32), wire)


def test_analyze_and_replay_controller_of_a_recording(
    enc_cfg: Config, recording: tuple[Path, RunResult, dict[str, object]]
) -> None:
    path, result, report = recording
    a = analyze_log(path, enc_cfg)
    assert a.ok and a.report["error"] is None
    for name in SIGNALS:
        np.testing.assert_array_equal(a.series[name], result.series[name], err_msg=name)
    log = a.report["log"]
    assert log["foreign_frames"] == 0 and log["malformed_frames"] == 0
    assert log["messages"]["load_encoder_TPDO1"] == report["cycles"] + 2  # + the shutdown's SYNCs
    enc = log["cia402"]["load_encoder"]
    assert enc["node_id"] == ENC and enc["emcy_total"] == 0 and enc["last_nmt_state"] == "OPERATIONAL"
    assert a.report["bus_load"]["schedule_worst_case"] == schedule_load_from_config(enc_cfg).worst_load
    check = check_controller(path, enc_cfg)
    assert check.passed and check.equal == check.setpoints_compared == 2 * report["cycles"]


def test_cli_analyze_and_replay_controller(
    recording: tuple[Path, RunResult, dict[str, object]], capsys: pytest.CaptureFixture[str]
) -> None:
    path, _, report = recording
    assert cli.main(["analyze", "--config", str(CIA402_YAML), *SET, str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["cycles"] == report["cycles"]
    assert cli.main(["replay", "--config", str(CIA402_YAML), *SET, str(path), "--controller"]) == 0
    capsys.readouterr()


def test_analyzing_it_without_the_encoder_in_the_config_is_one_error_naming_it(
    recording: tuple[Path, RunResult, dict[str, object]], capsys: pytest.CaptureFixture[str]
) -> None:
    """Without ``load_encoder`` in the config, drive 1's load angle (the encoder's TPDO1) is a
    foreign frame: no cycle has both feedbacks. That used to be a report of zeros and exit 0."""
    path, _, report = recording
    a = analyze_log(path, load_config(CIA402_YAML))
    line = a.report["error"]
    assert line is not None and f"none of its {report['cycles']} cycles has feedback from both drives" in line
    assert "drive1: none at all" in line
    assert f"--set load_encoder.profile=cia406 --set load_encoder.node_id={ENC}" in line
    assert cli.main(["analyze", "--config", str(CIA402_YAML), str(path)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("dad-hil: error:") and "load_encoder.node_id=16" in err[-1]


def test_the_bus_load_counts_the_encoder_in_place_of_tpdo2(enc_cfg: Config) -> None:
    without = schedule_load_from_config(load_config(CIA402_YAML))
    with_enc = schedule_load_from_config(enc_cfg)
    # The encoder's 4-byte TPDO1 replaces drive 1's 4-byte TPDO2; its 1-byte heartbeat is added.
    assert with_enc.frames_per_cycle == without.frames_per_cycle == 6
    assert with_enc.heartbeats == without.heartbeats + 1 == 4
    beat = frame_time_s(1, enc_cfg.bus.bitrate, worst_case=True) / enc_cfg.firmware.heartbeat_s
    assert with_enc.worst_load == pytest.approx(without.worst_load + beat, rel=1e-12)
    assert round(100 * with_enc.worst_load, 1) == 61.3


def wait_for_pre_operational(bus: can.BusABC, node: int) -> None:
    """After the run's shutdown: until the encoder's heartbeat says PRE-OPERATIONAL (0x7F), so the
    rig's canopen thread has handled the controller's NMT before emulate is stopped (bounded)."""
    end = time.monotonic() + 30.0
    while time.monotonic() < end:
        msg = bus.recv(0.1)
        if msg is not None and msg.arbitration_id == 0x700 + node and bytes(msg.data) == b"\x7f":
            return


def emulate_with_a_controller(
    cfg: Config, channel: str, config_file: Path, boot_ids: set[int]
) -> tuple[int, RunResult | None]:
    """``dad-hil emulate --lockstep`` of ``cfg`` on a virtual channel, a 200-cycle lockstep
    controller run against it from a thread once every id in ``boot_ids`` sent its boot-up, then
    SIGINT (emulate's handler stops it): (emulate's exit code, the controller's result)."""
    out: dict[str, RunResult] = {}
    # Open the controller's bus before emulate starts: opened in the thread, it could miss the
    # boot-ups on a loaded machine (a virtual bus delivers only to buses already open).
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)

    def controller() -> None:
        try:
            end = time.monotonic() + 60.0
            booted: set[int] = set()
            while booted != boot_ids and time.monotonic() < end:
                msg = bus.recv(0.1)
                if msg is not None and msg.arbitration_id in boot_ids and bytes(msg.data) == b"\x00":
                    booted.add(msg.arbitration_id)
            if booted == boot_ids:  # else emulate ends by its --duration
                link = loop_link(bus, cfg, name="test bus", peer_in_process=True)
                out["result"] = Controller(cfg, link, lockstep=True).run(0.2)
                wait_for_pre_operational(bus, ENC)
            os.kill(os.getpid(), signal.SIGINT)
        finally:
            bus.shutdown()

    t = threading.Thread(target=controller, daemon=True)
    t.start()
    args = ["emulate", "--config", str(config_file), *SET, "--interface", "virtual", "--bus", channel]
    rc = cli.main([*args, "--lockstep", "--json", "--duration", "120"])
    t.join(30.0)
    return rc, out.get("result")


def test_emulate_serves_the_encoder_beside_the_drives(
    channel: str, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = load_config(CIA402_YAML).with_changes(**WITH_ENCODER)
    rc, result = emulate_with_a_controller(cfg, channel, CIA402_YAML, {0x701, 0x702, 0x700 + ENC})
    assert rc == 0 and result is not None and result.error is None and result.stats.cycles == 200
    captured = capsys.readouterr()
    data = json.loads(captured.out)
    assert f"CiA 406 load encoder (node {ENC})" in captured.err
    assert (
        data["load_encoder"]["tpdos"] == data["syncs"] == 202
        and data["load_encoder"]["nmt_state"] == "PRE-OPERATIONAL"
    )
