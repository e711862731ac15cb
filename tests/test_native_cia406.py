"""The CiA 406 load encoder with the native drive profile (``profile: native`` +
``load_encoder.profile: cia406``): the law's load angle from the encoder's TPDO1 (0x6004) on the
native SYNC, in place of drive 1's FEEDBACK load field.

Real python-can virtual buses, the encoder a real canopen LocalNode inside the native emulator,
real log files read back with the exported DBC in cantools. No mocks; nothing is timed.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable, Iterator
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
from dad_hil.wire.busload import frame_time_s, schedule_load_from_config
from dad_hil.wire.dbc_export import dbc_text
from firmware_model.cia406 import Cia406Encoder
from firmware_model.embedded import InlineEmulator
from tests.test_cia402_cia406 import emulate_with_a_controller

DEFAULT_YAML = shipped_file("default.yaml")
ENC = 16
WITH_ENCODER = {"load_encoder.profile": "cia406", "load_encoder.node_id": ENC}
SET = ["--set", "load_encoder.profile=cia406", "--set", f"load_encoder.node_id={ENC}"]
SIGNALS = ("theta", "i1_cmd", "i2_cmd", "i1_meas", "i2_meas", "load_counts", "motor1_counts", "motor2_counts")


@pytest.fixture(scope="module")
def enc_cfg() -> Config:
    return load_config(DEFAULT_YAML).with_changes(**WITH_ENCODER)


@pytest.mark.parametrize("allocation", ["dad-constant", "single"])
def test_lockstep_run_equals_simulate_bit_for_bit(enc_cfg: Config, allocation: str) -> None:
    cfg = enc_cfg.with_changes(**{"control.allocation": allocation})
    out = run_rig(cfg, lockstep=True, duration=2.0)
    assert out.result.error is None and out.result.stop_reason == "completed", out.result.error
    assert out.result.stats.cycles == 2000 and out.result.stats.stale_feedback == 0
    sim = simulate(cfg, duration_s=2.0).as_dict()
    for name in (*SIGNALS, "true_theta"):
        np.testing.assert_array_equal(out.result.series[name], sim[name], err_msg=name)
    assert np.any(out.result.series["i1_cmd"] != 0.0)  # the law drove the motors
    assert np.any(out.result.series["load_counts"] < 0)  # the load swung below the encoder's zero


@contextlib.contextmanager
def _inline(
    cfg: Config, channel: str, rig_cfg: Config | None = None
) -> Iterator[tuple[InlineEmulator, Controller]]:
    """The native emulator (of ``rig_cfg``, default ``cfg``) serviced inline, and a lockstep
    controller of ``cfg`` on the same virtual channel."""
    with InlineEmulator(rig_cfg or cfg, channel, lockstep=True) as emu:
        bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        try:
            link = loop_link(bus, cfg, name="test bus", service=emu.service)
            yield emu, Controller(cfg, link, lockstep=True)
        finally:
            bus.shutdown()


def _at_sync(emu: InlineEmulator, k: int, act: Callable[[Cia406Encoder], None]) -> None:
    """Call ``act(encoder)`` right after the emulator handled its ``k``-th SYNC (same thread)."""
    emulator = emu.emulator
    handle = emulator.handle

    def hooked(msg: can.Message, now: float) -> None:
        handle(msg, now)
        if msg.arbitration_id == 0x080 and emulator.stats.syncs == k:
            act(emulator._encoder)

    emulator.handle = hooked  # type: ignore[method-assign]


def test_startup_configures_the_encoder_for_the_native_sync(enc_cfg: Config, channel: str) -> None:
    with _inline(enc_cfg, channel) as (emu, ctl):
        result = ctl.run(0.2)
        enc = emu.emulator._encoder
    assert result.error is None, result.error
    node = enc.node

    def u(index: int, sub: int = 0) -> int:
        return int.from_bytes(node.get_data(index, sub), "little")

    assert u(0x1A00, 0) == 1 and u(0x1A00, 1) == 0x60040020  # what the start-up mapped
    assert u(0x1800, 1) == 0x180 + ENC and u(0x1800, 2) == 1 and u(0x1017) == 100
    assert u(0x1019) == 240  # it takes the native SYNC's counter byte
    assert enc.tpdos == ctl.stats.cycles == 200 and enc.emcys == 0
    assert enc.state == "PRE-OPERATIONAL"  # the shutdown's NMT
    assert ctl.stats.stale_feedback == 0 and ctl.stats.foreign_frames == 0 and ctl.stats.malformed_frames == 0
    assert all(d.state.name == "DISABLED" for d in emu.emulator.drives)


def test_a_missing_encoder_is_refused_before_any_drive_is_enabled(enc_cfg: Config, channel: str) -> None:
    cfg = enc_cfg.with_changes(**{"realtime.startup_timeout_s": 0.2})
    with _inline(cfg, channel, enc_cfg.with_changes(**{"load_encoder.node_id": 17})) as (emu, ctl):
        result = ctl.run(0.05)
    assert emu.stats.commands == 2  # only the shutdown's two DISABLEs: no ENABLE was sent
    line = str(result.error)
    assert line == (
        f"load encoder (CiA 406 node {ENC}): no SDO answer for device type 0x1000; is it on this bus?"
    )


def _stop_line(result: RunResult, emu: InlineEmulator) -> str:
    assert result.stop_reason == "safety stop"
    assert all(d.state.name != "ENABLED" and d.applied_current_a == 0.0 for d in emu.emulator.drives)
    return str(result.error)


def test_an_emcy_of_the_encoder_is_a_safe_stop_naming_it(enc_cfg: Config, channel: str) -> None:
    with _inline(enc_cfg, channel) as (emu, ctl):
        # After the 100th SYNC's frames (cycle 99 complete): read in cycle 100.
        _at_sync(emu, 100, lambda enc: enc._send(0x080 + ENC, bytes((0x00, 0x50, 0x01, 0, 0, 0, 0, 0))))
        result = ctl.run(5.0)
        line = _stop_line(result, emu)
    assert line == (
        f"load encoder (CiA 406 node {ENC}) sent EMCY 0x5000, error register 0x01; stopped the rig at cycle 100"
    )


def test_an_encoder_that_refuses_the_counter_sync_stops_the_run(enc_cfg: Config, channel: str) -> None:
    """0x1019 set back to 0 after the start-up: the encoder takes the native SYNC's counter byte as
    an unexpected length (CiA 301: EMCY 0x8240) and sends no more TPDOs."""
    with _inline(enc_cfg, channel) as (emu, ctl):
        _at_sync(emu, 50, lambda enc: enc.node.set_data(0x1019, 0, b"\x00"))
        result = ctl.run(5.0)
        line = _stop_line(result, emu)
    assert line == (
        f"load encoder (CiA 406 node {ENC}) sent EMCY 0x8240, error register 0x11; stopped the rig at cycle 50"
    )


def test_a_silent_encoder_is_a_safe_stop_naming_it(enc_cfg: Config, channel: str) -> None:
    with _inline(enc_cfg, channel) as (emu, ctl):
        _at_sync(emu, 150, lambda enc: enc.node.set_data(0x1017, 0, (0).to_bytes(2, "little")))
        result = ctl.run(5.0)
        line = _stop_line(result, emu)
    assert line.startswith(f"load encoder (CiA 406 node {ENC}) sent no heartbeat for 301 cycles (limit 300)")
    assert 390 <= ctl.stats.stop_cycle <= 420


# --- recordings, the exported DBC, bus load -------------------------------------------------------


@pytest.fixture(scope="module")
def recording(enc_cfg: Config, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, RunResult]:
    path = tmp_path_factory.mktemp("native406") / "run.blf"
    out = run_rig(enc_cfg, lockstep=True, duration=1.0, log=str(path))
    assert out.result.error is None
    return path, out.result


def test_every_frame_decodes_with_the_exported_dbc(
    enc_cfg: Config, recording: tuple[Path, RunResult]
) -> None:
    path, result = recording
    db = cantools.database.load_string(dbc_text(enc_cfg), database_format="dbc")
    known = {m.frame_id for m in db.messages}
    positions, fb1_load, sdo, beats = [], [], 0, 0
    with can.LogReader(str(path)) as reader:
        for m in reader:
            assert m.arbitration_id in known, hex(m.arbitration_id)
            decoded = db.decode_message(m.arbitration_id, m.data, decode_choices=False)
            if m.arbitration_id == 0x180 + ENC:
                positions.append(int(decoded["Position_Value"]))
            elif m.arbitration_id == 0x181:
                fb1_load.append(int(decoded["load_position"]))
            sdo += m.arbitration_id in (0x580 + ENC, 0x600 + ENC)
            beats += m.arbitration_id == 0x700 + ENC
    n = len(result.series["t"])
    assert sdo == 2 * 10  # the start-up: 2 uploads and 8 downloads (0x1019 too), each answered
    assert beats >= 10 and len(positions) == n
    assert set(fb1_load) == {0}  # the drives have no encoder on the load: the law read the TPDO1
    wire = np.array(positions, np.int64)
    np.testing.assert_array_equal(result.series["load_counts"].astype(np.int64) % (1 << 32), wire)


@pytest.mark.parametrize("chunk_frames", [1 << 16, 7])  # 7: pairs straddle the chunks
def test_analyze_and_replay_controller_of_a_recording(
    enc_cfg: Config, recording: tuple[Path, RunResult], chunk_frames: int
) -> None:
    path, result = recording
    a = analyze_log(path, enc_cfg, chunk_frames=chunk_frames)
    assert a.ok and a.report["error"] is None
    for name in SIGNALS:
        np.testing.assert_array_equal(a.series[name], result.series[name], err_msg=name)
    log = a.report["log"]
    assert log["foreign_frames"] == 0 and log["malformed_frames"] == 0
    assert log["messages"][f"Encoder{ENC}_TPDO1"] == log["messages"]["FEEDBACK_DRIVE1"] == result.stats.cycles
    assert a.report["bus_load"]["schedule_worst_case"] == schedule_load_from_config(enc_cfg).worst_load
    check = check_controller(path, enc_cfg)
    assert check.passed and check.equal == check.setpoints_compared == 2 * result.stats.cycles


def test_a_high_resolution_encoder_far_from_its_zero_reads_back_whole(
    enc_cfg: Config, tmp_path: Path
) -> None:
    """A 20-bit encoder with the load 0.5 rad from its zero: 83 443 counts, beyond what drive 1's
    16-bit FEEDBACK field holds. The log reader carries the whole UNSIGNED32, as the controller
    read it (with the low 16 bits alone ``analyze`` read 0.107 rad instead of 0.5)."""
    cfg = enc_cfg.with_changes(
        **{"rig.sensors.load_encoder_cpr": 1 << 20, "rig.pendulum.initial_angle_rad": 0.5}
    )
    path = tmp_path / "run.blf"
    result = run_rig(cfg, lockstep=True, duration=0.5, log=str(path)).result
    assert result.error is None
    assert result.series["load_counts"][0] > 1 << 15
    a = analyze_log(path, cfg, chunk_frames=7)
    assert a.ok and a.report["error"] is None
    for name in SIGNALS:
        np.testing.assert_array_equal(a.series[name], result.series[name], err_msg=name)
    check = check_controller(path, cfg)
    assert check.passed and check.equal == check.setpoints_compared == 2 * result.stats.cycles


def test_cli_analyze_and_replay_controller(
    recording: tuple[Path, RunResult], capsys: pytest.CaptureFixture[str]
) -> None:
    path, result = recording
    assert cli.main(["analyze", "--config", str(DEFAULT_YAML), *SET, str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["cycles"] == result.stats.cycles
    assert cli.main(["replay", "--config", str(DEFAULT_YAML), *SET, str(path), "--controller"]) == 0
    capsys.readouterr()


def test_the_bus_load_counts_the_encoder(enc_cfg: Config) -> None:
    without = schedule_load_from_config(load_config(DEFAULT_YAML))
    with_enc = schedule_load_from_config(enc_cfg)
    assert with_enc.frames_per_cycle == without.frames_per_cycle + 1 == 6
    assert with_enc.heartbeats == without.heartbeats + 1 == 3
    bits = enc_cfg.bus.bitrate
    extra = frame_time_s(4, bits, worst_case=True) / enc_cfg.control.period_s
    extra += frame_time_s(1, bits, worst_case=True) / enc_cfg.firmware.heartbeat_s
    assert with_enc.worst_load == pytest.approx(without.worst_load + extra, rel=1e-12)
    assert round(100 * with_enc.worst_load, 1) == 60.3


def test_emulate_serves_the_encoder_beside_the_drives(
    enc_cfg: Config, channel: str, capsys: pytest.CaptureFixture[str]
) -> None:
    rc, result = emulate_with_a_controller(enc_cfg, channel, DEFAULT_YAML, {0x700 + ENC})
    assert rc == 0 and result is not None and result.error is None and result.stats.cycles == 200
    data = json.loads(capsys.readouterr().out)
    enc = data["load_encoder"]
    assert (
        enc["tpdos"] == data["syncs"] == 200 and enc["nmt_state"] == "PRE-OPERATIONAL" and enc["emcys"] == 0
    )
