"""The controller over ODrive CAN Simple (``profile: odrive``) against the emulated ODrive axes.

Real python-can virtual buses, the real emulated axes and physics, real log files decoded by
cantools with the shipped ``config/odrive.dbc``; no mocks. Lockstep equals ``simulate`` bit for
bit (both allocations), the start-up refusals are one line naming the axis and the error, an
axis error during the run is a safe stop naming it, the axis watchdog trips without frames,
and the shutdown leaves both axes IDLE with no current. Nothing is timed.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from dad_hil.config import Config, ConfigError, load_config, shipped_file
from dad_hil.loop.controller import Controller, RunResult, loop_link
from dad_hil.loop.run import run_rig
from dad_hil.sim.offline import simulate
from dad_hil.wire import odrive as w
from dad_hil.wire.busload import BusLoadError, schedule_load_from_config
from dad_hil.wire.odrive import AxisState
from firmware_model.odrive.embedded import EmbeddedOdriveRig
from firmware_model.odrive.rig import OdriveRig

ODRIVE_YAML = shipped_file("odrive.yaml")


@pytest.fixture(scope="module")
def odrive_cfg() -> Config:
    return load_config(ODRIVE_YAML)


@contextmanager
def rig_and_controller(
    cfg: Config, channel: str, rig_cfg: Config | None = None
) -> Iterator[tuple[EmbeddedOdriveRig, Controller]]:
    """The emulated axes (built from ``rig_cfg``, default ``cfg``) and a lockstep controller."""
    with EmbeddedOdriveRig(rig_cfg or cfg, channel, lockstep=True) as emu:
        bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        try:
            link = loop_link(bus, cfg, name="test bus", service=emu.service, peer_in_process=True)
            yield emu, Controller(cfg, link, lockstep=True)
        finally:
            bus.shutdown()


SIGNALS = ("theta", "i1_cmd", "i2_cmd", "i1_meas", "i2_meas", "load_counts", "motor1_counts", "motor2_counts")


@pytest.mark.parametrize(
    ("allocation", "encoder"), [("dad-constant", "cia406"), ("single", "cia406"), ("dad-constant", "none")]
)
def test_lockstep_run_equals_simulate_bit_for_bit(odrive_cfg: Config, allocation: str, encoder: str) -> None:
    cfg = odrive_cfg.with_changes(**{"control.allocation": allocation, "load_encoder.profile": encoder})
    out = run_rig(cfg, lockstep=True, duration=2.0)
    assert out.result.error is None and out.result.stop_reason == "completed"
    assert out.result.stats.cycles == 2000 and out.result.stats.stale_feedback == 0
    sim = simulate(cfg, duration_s=2.0).as_dict()
    series = out.result.series
    for name in (*SIGNALS, "true_theta"):
        np.testing.assert_array_equal(series[name], sim[name], err_msg=name)
    assert np.any(series["i1_cmd"] != 0.0)  # the law drove the motors (not a trivially equal run)
    # The currents are float32 torques over K_t, not a 1 mA grid.
    kt = cfg.rig.motor.torque_constant_nm_per_a
    i1 = series["i1_cmd"]
    assert np.array_equal(i1, np.float32(i1 * kt).astype(np.float64) / kt)
    assert out.result.shutdown == {"drive1": "IDLE", "drive2": "IDLE"}


def _refused(
    cfg: Config, channel: str, spoil: Callable[[OdriveRig], None], rig_cfg: Config | None = None
) -> RunResult:
    with rig_and_controller(cfg, channel, rig_cfg) as (emu, ctl):
        assert emu.rig is not None
        spoil(emu.rig)
        result = ctl.run(0.05)
        for axis in emu.rig.axes:  # a refused start-up leaves every axis without current
            assert axis.current_a() == 0.0 and not axis.closed_loop
        return result


def _axis_error(rig: OdriveRig) -> None:
    rig.axes[1].axis_error = 0x40  # MOTOR_FAILED
    rig.axes[1].motor_error = 0x1000  # CURRENT_LIMIT_VIOLATION


def _wrong_state(rig: OdriveRig) -> None:
    rig.axes[0].state = AxisState.CLOSED_LOOP_CONTROL


def test_an_axis_error_at_start_is_refused_naming_axis_and_errors(odrive_cfg: Config, channel: str) -> None:
    result = _refused(odrive_cfg, channel, _axis_error)
    assert result.stop_reason == "safety stop"
    assert str(result.error) == (
        "drive2 (ODrive node 1) reports axis error MOTOR_FAILED (0x40), motor error"
        " CURRENT_LIMIT_VIOLATION, encoder error NONE, at start-up; clear it with --clear-faults"
        " once the cause is fixed"
    )


def test_clear_faults_clears_the_axis_error_and_runs(odrive_cfg: Config, channel: str) -> None:
    with rig_and_controller(odrive_cfg, channel) as (emu, ctl):
        assert emu.rig is not None
        _axis_error(emu.rig)
        ctl.clear_faults = True
        result = ctl.run(0.05)
        assert result.error is None and result.stats.cycles == 50
        assert emu.rig.axes[1].axis_error == 0 and emu.rig.axes[1].state is AxisState.IDLE


def test_a_wrong_axis_state_at_start_is_refused(odrive_cfg: Config, channel: str) -> None:
    result = _refused(odrive_cfg, channel, _wrong_state)
    assert str(result.error) == (
        "drive1 (ODrive node 0) is in axis state CLOSED_LOOP_CONTROL at start-up, expected IDLE"
        " (wrong axis state: another master driving it, or a calibration running?)"
    )
    assert "\n" not in str(result.error)


def test_a_missing_heartbeat_is_refused_naming_the_axis(odrive_cfg: Config, channel: str) -> None:
    # The bus has axes 0 and 7; the controller expects 0 and 1: axis 1 never beats.
    rig_cfg = odrive_cfg.with_changes(
        drives=[
            {"name": "drive1", "node_id": 0, "profile": "odrive"},
            {"name": "x", "node_id": 7, "profile": "odrive"},
        ]
    )
    cfg = odrive_cfg.with_changes(**{"realtime.startup_timeout_s": 0.3})
    result = _refused(cfg, channel, lambda rig: None, rig_cfg)
    assert str(result.error) == (
        "no heartbeat within 0.3 s from drive2 (ODrive node 1) on test bus (missing heartbeat);"
        " is the ODrive powered, on this bus, with this node id?"
    )


def test_an_axis_error_during_the_run_is_a_safe_stop_naming_axis_and_errors(
    odrive_cfg: Config, channel: str
) -> None:
    with rig_and_controller(odrive_cfg, channel) as (emu, ctl):
        rig = emu.rig
        assert rig is not None
        serve = emu.service

        def service() -> None:  # the rig's own service, with an encoder failure at tick 300
            serve()
            if rig.ticks == 300 and rig.axes[0].closed_loop:
                rig.axes[0].axis_error, rig.axes[0].encoder_error = 0x100, 0x4
                rig.axes[0].fail()

        ctl.link.service = service  # type: ignore[attr-defined]
        result = ctl.run(5.0)
        assert result.stop_reason == "safety stop"
        assert str(result.error) == (
            "drive1 (ODrive node 0) left CLOSED_LOOP_CONTROL (heartbeat: IDLE, axis error ENCODER_FAILED"
            " (0x100)); stopped the rig (drive1 (ODrive node 0): motor error NONE, encoder error"
            f" NO_RESPONSE) at cycle {ctl.stats.stop_cycle}"
        )
        assert 300 <= ctl.stats.stop_cycle <= 300 + 100  # at the next heartbeat (tick clock, 100 ms)
        assert all(a.current_a() == 0.0 and a.state is AxisState.IDLE for a in rig.axes)


def test_the_axis_watchdog_trips_without_frames_and_the_heartbeat_says_so(
    odrive_cfg: Config, channel: str
) -> None:
    sniffer = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    rig = OdriveRig(odrive_cfg, can.Bus(interface="virtual", channel=channel), lockstep=False)
    try:
        t0 = 100.0
        rig.handle(_frame(0, w.SET_CONTROLLER_MODE, w.pack_controller_mode(1, 1)), t0)
        rig.handle(_frame(0, w.SET_AXIS_STATE, w.pack_u32(AxisState.CLOSED_LOOP_CONTROL)), t0)
        rig.handle(_frame(0, w.SET_INPUT_TORQUE, w.pack_torque(0.05)), t0 + 0.05)
        assert rig.axes[0].closed_loop and rig.axes[0].current_a() == pytest.approx(0.05 / 0.0234, rel=1e-6)
        rig.poll(t0 + 0.05 + 0.099)  # fed 99 ms ago: still running
        assert rig.axes[0].closed_loop
        rig.poll(t0 + 0.05 + 0.101)
        assert rig.axes[0].state is AxisState.IDLE and rig.axes[0].current_a() == 0.0
        assert rig.axes[0].axis_error == 0x800 and rig.axes[0].counters.watchdog_trips == 1
        rig.poll(t0 + 1.0)  # the next heartbeat
        beats = [m for m in iter(lambda: sniffer.recv(0.0), None) if m.arbitration_id == w.frame_id(0, 1)]
        last = w.Heartbeat.unpack(beats[-1].data)
        assert last.axis_error == 0x800 and last.axis_state == AxisState.IDLE
        assert w.error_names(last.axis_error, w.AXIS_ERRORS) == "WATCHDOG_TIMER_EXPIRED"
    finally:
        rig.bus.shutdown()
        sniffer.shutdown()


def test_the_current_limit_bounds_the_torque(odrive_cfg: Config, channel: str) -> None:
    rig = OdriveRig(odrive_cfg, can.Bus(interface="virtual", channel=channel), lockstep=False)
    try:
        rig.handle(_frame(1, w.SET_CONTROLLER_MODE, w.pack_controller_mode(1, 1)), 1.0)
        rig.handle(_frame(1, w.SET_AXIS_STATE, w.pack_u32(AxisState.CLOSED_LOOP_CONTROL)), 1.0)
        rig.handle(_frame(1, w.SET_INPUT_TORQUE, w.pack_torque(-1.0)), 1.0)
        assert rig.axes[1].current_a() == pytest.approx(-3.0, rel=1e-6)
        rig.handle(_frame(1, w.SET_CONTROLLER_MODE, w.pack_controller_mode(2, 1)), 1.0)  # velocity mode
        assert rig.axes[1].current_a() == 0.0
    finally:
        rig.bus.shutdown()


def _frame(node: int, cmd: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=w.frame_id(node, cmd), data=data, is_extended_id=False)


def test_the_recording_decodes_frame_by_frame_with_the_odrive_dbc(odrive_cfg: Config, tmp_path: Path) -> None:
    log = tmp_path / "odrive.log"
    out = run_rig(odrive_cfg, lockstep=True, duration=0.3, log=str(log))
    assert out.result.error is None
    cycles = out.result.stats.cycles
    from dad_hil.wire.dbc_export import dbc_text

    db = cantools.database.load_file(str(shipped_file("odrive.dbc")))
    mixed = cantools.database.load_string(dbc_text(odrive_cfg), database_format="dbc")  # + the encoder's
    enc = odrive_cfg.load_encoder.node_id
    syncs, positions = 0, []
    torques: dict[int, list[float]] = {0: [], 1: []}
    estimates = {0: 0, 1: 0}
    with can.LogReader(str(log)) as reader:
        frames = list(reader)
    limit = float(
        np.float32(odrive_cfg.rig.drive.current_limit_a * odrive_cfg.rig.motor.torque_constant_nm_per_a)
    )
    for msg in frames:
        if msg.arbitration_id in (
            0x000,
            0x080,
            0x080 + enc,
            0x180 + enc,
            0x700 + enc,
            0x580 + enc,
            0x600 + enc,
        ):
            decoded = mixed.decode_message(msg.arbitration_id, msg.data, decode_choices=False)
            syncs += msg.arbitration_id == 0x080
            if msg.arbitration_id == 0x180 + enc:
                positions.append(decoded["Position_Value"])
            continue
        node, cmd = w.split_id(msg.arbitration_id)
        assert node in (0, 1), hex(msg.arbitration_id)
        if msg.is_remote_frame:
            assert cmd in (w.GET_IQ, w.GET_MOTOR_ERROR, w.GET_ENCODER_ERROR)
            continue
        decoded = db.decode_message(msg.arbitration_id, msg.data, decode_choices=False)
        if cmd == w.SET_INPUT_TORQUE:
            assert abs(decoded["Input_Torque"]) <= limit
            torques[node].append(decoded["Input_Torque"])
        elif cmd == w.ENCODER_ESTIMATES:
            estimates[node] += 1
            assert abs(decoded["Pos_Estimate"]) < 100.0  # motor turns: the pendulum swings a few degrees
        elif cmd == w.HEARTBEAT:
            assert decoded["Axis_Error"] == 0
            assert decoded["Axis_State"] in (AxisState.IDLE, AxisState.CLOSED_LOOP_CONTROL)
    for node in (0, 1):
        # One per cycle, plus the start-up's zero (the first tick) and the shutdown's zero.
        assert len(torques[node]) == cycles + 2
        assert torques[node][0] == 0.0 and torques[node][-1] == 0.0
        assert estimates[node] >= cycles
    assert any(t != 0.0 for t in torques[0])
    # One SYNC per cycle, each answered by the encoder's position value (counts of 0x6001 = 4000 per turn).
    assert syncs == cycles and len(positions) == cycles
    assert positions[0] == int(odrive_cfg.rig.pendulum.initial_angle_rad / (2 * np.pi) * 4000)


def test_bus_load_of_the_odrive_schedule(odrive_cfg: Config) -> None:
    load = schedule_load_from_config(odrive_cfg.with_changes(**{"load_encoder.profile": "none"}))
    # Per cycle 4 × 135 bits + Get_Iq polling (2 × (55 + 135) / 10), + 2 × 135 bits / 100 ms.
    assert load.worst_load == pytest.approx((540 + 38) / 1000 + 2 * 135 / 1e5)
    assert load.frames_per_cycle == 4
    # With the CiA 406 encoder: + SYNC (55) + TPDO1 of 4 bytes (95) per cycle, + its 65-bit heartbeat.
    mixed = schedule_load_from_config(odrive_cfg)
    assert mixed.worst_load == pytest.approx((540 + 38 + 55 + 95) / 1000 + (2 * 135 + 65) / 1e5)
    assert mixed.frames_per_cycle == 6 and mixed.worst_load > 0.7
    with pytest.raises(BusLoadError, match="worst case"):
        mixed.check(0.7)


def test_odrive_node_ids_are_0_to_63_and_node_0_only_for_odrive(odrive_cfg: Config) -> None:
    with pytest.raises(ConfigError, match=r"drives\[1\]\.node_id: must be an ODrive node id 0\.\.63, got 64"):
        odrive_cfg.with_changes(
            drives=[
                {"name": "a", "node_id": 0, "profile": "odrive"},
                {"name": "b", "node_id": 64, "profile": "odrive"},
            ]
        )
    with pytest.raises(ConfigError, match=r"drives\[0\]\.node_id: must be a CAN node id 1\.\.127, got 0"):
        odrive_cfg.with_changes(drives=[{"name": "a", "node_id": 0}, {"name": "b", "node_id": 1}])


def test_run_cli_works_out_of_the_box_and_export_dbc_matches_the_shipped_dbc(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from dad_hil import cli

    log = tmp_path / "run.log"
    argv = ["run", "--config", str(ODRIVE_YAML), "--lockstep", "--duration", "0.2", "--log", str(log)]
    assert cli.main(argv) == 0
    captured = capsys.readouterr()
    assert "shutdown (completed): drive1 IDLE; drive2 IDLE" in captured.out + captured.err
    assert log.stat().st_size > 0
    out = tmp_path / "odrive.dbc"
    assert cli.main(["export-dbc", "--config", str(ODRIVE_YAML), "--out", str(out)]) == 0
    exported = cantools.database.load_file(str(out))
    shipped = cantools.database.load_file(str(shipped_file("odrive.dbc")))
    # The mixed schedule: every CAN Simple message of the shipped DBC, plus the CiA 406 encoder's
    # (NMT, SYNC, EMCY, TPDO1, heartbeat, and its start-up's SDO response and request).
    assert {m.frame_id for m in exported.messages} == {m.frame_id for m in shipped.messages} | {
        0x000,
        0x080,
        0x090,
        0x190,
        0x710,
        0x590,
        0x610,
    }
    capsys.readouterr()
    # analyze reads the recording (tests/test_odrive_log.py checks its numbers against the run's).
    assert cli.main(["analyze", "--config", str(ODRIVE_YAML), str(log), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["cycles"] == 200


def _controller_then_silence(cfg: Config, channel: str, out: dict[str, object]) -> None:
    """Run a lockstep controller against ``emulate``, then start the axes again and fall silent
    (a master killed in closed loop); note the heartbeats until the watchdog trips, then SIGINT."""
    import os
    import signal
    import time

    from dad_hil.loop.controller import LoopStats
    from dad_hil.loop.odrive import OdriveDrives

    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        end = time.monotonic() + 60.0  # a virtual bus hears only what is sent after it opened:
        while time.monotonic() < end:  # the emulator is up once an axis beats
            msg = bus.recv(0.1)
            if msg is not None and msg.arbitration_id == w.frame_id(0, w.HEARTBEAT):
                break
        link = loop_link(bus, cfg, name="test bus", peer_in_process=True)
        out["result"] = Controller(cfg, link, lockstep=True).run(0.2)
        OdriveDrives(cfg, link, LoopStats()).startup()  # closed loop, then no frame at all
        end = link.clock() + 10.0
        while link.clock() < end and "tripped" not in out:
            msg = bus.recv(0.1)
            if msg is not None and msg.arbitration_id == w.frame_id(0, w.HEARTBEAT):
                hb = w.Heartbeat.unpack(msg.data)
                if hb.axis_error:
                    out["tripped"] = hb
        os.kill(os.getpid(), signal.SIGINT)
    finally:
        bus.shutdown()


def test_emulate_serves_odrive_and_its_watchdog_trips_when_the_master_falls_silent(
    odrive_cfg: Config, channel: str, capsys: pytest.CaptureFixture[str]
) -> None:
    import json
    import threading

    from dad_hil import cli

    out: dict[str, object] = {}
    t = threading.Thread(target=_controller_then_silence, args=(odrive_cfg, channel, out), daemon=True)
    t.start()
    args = ["emulate", "--config", str(ODRIVE_YAML), "--interface", "virtual", "--bus", channel]
    rc = cli.main([*args, "--lockstep", "--json", "--duration", "120"])
    t.join(30.0)
    assert rc == 0
    result = out["result"]
    assert isinstance(result, RunResult)
    assert result.error is None and result.stats.cycles == 200, (result.error, result.stats.cycles)
    tripped = out["tripped"]
    assert isinstance(tripped, w.Heartbeat)
    assert tripped.axis_state == AxisState.IDLE and tripped.axis_error == 0x800  # WATCHDOG_TIMER_EXPIRED
    captured = capsys.readouterr()
    data = json.loads(captured.out)
    assert "ODrive axes drive1 (node 0), drive2 (node 1)" in captured.err
    assert data["profile"] == "odrive" and data["sessions"] == 2
    assert (
        data["ticks"] == 1 + 200 + 1 + 1
    )  # start-up zero, the cycles, the shutdown zero; the second start-up's zero
    for d in ("drive1", "drive2"):
        assert data[d]["watchdog_trips"] == 1 and data[d]["state"] == "IDLE"
        assert data[d]["axis_error"] == "WATCHDOG_TIMER_EXPIRED"


def test_the_cia406_encoder_is_configured_by_sdo_and_a_wrong_resolution_is_refused(
    odrive_cfg: Config, channel: str
) -> None:
    def spoil(rig: OdriveRig) -> None:
        assert rig.encoder is not None
        rig.encoder.node.set_data(0x6001, 0, (1024).to_bytes(4, "little"))

    result = _refused(odrive_cfg, channel, spoil)
    assert str(result.error) == (
        "load encoder (CiA 406 node 16): measuring units per revolution 0x6001 = 1024, the config says 4000;"
        " start-up refused"
    )
    with rig_and_controller(odrive_cfg, channel) as (emu, ctl):
        assert ctl.run(0.05).error is None
        assert emu.rig is not None and emu.rig.encoder is not None
        node = emu.rig.encoder.node
        assert int.from_bytes(node.get_data(0x1A00, 1), "little") == 0x60040020  # what the master mapped
        assert int.from_bytes(node.get_data(0x1800, 2), "little") == 1  # every SYNC
        assert int.from_bytes(node.get_data(0x1017, 0), "little") == 100  # producer heartbeat, ms
        assert (
            emu.rig.encoder.tpdos == 50 and emu.rig.encoder.state == "PRE-OPERATIONAL"
        )  # after the shutdown


def test_a_missing_cia406_encoder_is_refused_in_one_line(odrive_cfg: Config, channel: str) -> None:
    cfg = odrive_cfg.with_changes(**{"realtime.startup_timeout_s": 0.2})
    rig_cfg = odrive_cfg.with_changes(**{"load_encoder.node_id": 17})  # on the bus as node 17, not 16
    result = _refused(cfg, channel, lambda rig: None, rig_cfg)
    assert (
        str(result.error)
        == "load encoder (CiA 406 node 16): no SDO answer for device type 0x1000; is it on this bus?"
    )


def test_an_emcy_of_the_load_encoder_is_a_safe_stop_naming_it(odrive_cfg: Config, channel: str) -> None:
    with rig_and_controller(odrive_cfg, channel) as (emu, ctl):
        rig = emu.rig
        assert rig is not None and rig.encoder is not None
        encoder, serve = rig.encoder, emu.service

        def service() -> None:  # the rig's own service; the encoder reports a fault at tick 200
            serve()
            if rig.ticks == 200 and encoder.tpdos == 200:
                encoder._send(0x080 + encoder.node_id, bytes((0x00, 0x50, 0x01, 0, 0, 0, 0, 0)))
                encoder.tpdos += 1  # once

        ctl.link.service = service  # type: ignore[attr-defined]
        result = ctl.run(5.0)
    assert result.stop_reason == "safety stop"
    assert str(result.error) == (
        f"load encoder (CiA 406 node 16) sent EMCY 0x5000, error register 0x01; stopped the rig at cycle {ctl.stats.stop_cycle}"
    )
    assert 199 <= ctl.stats.stop_cycle <= 201
    assert all(a.current_a() == 0.0 and a.state is AxisState.IDLE for a in rig.axes)


@pytest.mark.parametrize(
    ("changes", "line"),
    [
        (
            {"load_encoder.counts_per_turn": 1024},
            "load_encoder.counts_per_turn: must equal rig.sensors.load_encoder_cpr (4000, the law's resolution) or be 0, got 1024",
        ),
        ({"load_encoder.node_id": 0}, "load_encoder.node_id: must be a CANopen node id 1..127, got 0"),
        (
            {"drives": [{"name": "a", "node_id": 1}, {"name": "b", "node_id": 16}]},
            "load_encoder.node_id: 16 is a native drive's node id (its FEEDBACK and STATUS ids); choose another",
        ),
        (
            {
                "drives": [
                    {"name": "a", "node_id": 0, "profile": "odrive"},
                    {"name": "b", "node_id": 12, "profile": "odrive"},
                ]
            },
            "drives[1].node_id: ODrive node 12 command 0x10 has id 0x190",
        ),
    ],
)
def test_load_encoder_config_refusals_are_one_line(
    odrive_cfg: Config, changes: dict[str, object], line: str
) -> None:
    with pytest.raises(ConfigError) as err:
        odrive_cfg.with_changes(**changes)
    assert line in str(err.value) and "\n" not in str(err.value)


def test_real_time_truth_is_the_latch_each_cycle_took(odrive_cfg: Config) -> None:
    # Real time: the rig latches on its own clock from CLOSED_LOOP_CONTROL on (during the
    # start-up too), so its latch count runs tens of latches ahead of the cycle index. The truth
    # row of cycle k must be the plant at the latch whose estimate cycle k used: its true motor 1
    # angle gives, to the count, the encoder value the controller read.
    out = run_rig(odrive_cfg, lockstep=False, duration=2.0)
    assert out.result.error is None, out.result.error
    series = out.result.series
    ok = series["feedback_ok"] > 0.5
    assert np.count_nonzero(ok) > 100
    cpr = odrive_cfg.rig.sensors.motor_encoder_cpr
    counts = np.floor(series["true_motor1_rad"][ok] * cpr / (2 * np.pi))
    np.testing.assert_array_equal(counts, series["motor1_counts"][ok])
    assert len(np.unique(series["motor1_counts"][ok])) > 10  # the motor moved: not a constant match
    assert "missing_cycles" not in out.report["truth"]  # every cycle has its truth row
