"""The controller as a CiA 402 master (``profile: cia402``) against the emulated CiA 402 rig.

Real python-can virtual buses, canopen's real classes on both sides, no mocks: the start-up walk
(SDO checks, PDO mapping, mode, state machine), a lockstep run that equals ``simulate`` bit for
bit and settles, the start-up refusals (wrong device type, no CST, an SDO abort, an object the
EDS lacks), an EMCY during the run, and what the shutdown leaves on the drives. Assertions are
on values and states only; nothing is timed.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import can
import numpy as np
import pytest
from canopen.sdo import SdoAbortedError

from dad_hil.config import Config, DriveProfile, load_config, shipped_file
from dad_hil.loop.controller import Controller, RunResult, loop_link
from dad_hil.loop.run import run_rig
from dad_hil.sim.offline import simulate
from dad_hil.wire.busload import schedule_load_from_config
from firmware_model.cia402 import Cia402Rig, State
from firmware_model.cia402 import objects as obj

CIA402_YAML = shipped_file("cia402.yaml")


@contextmanager
def rig_and_controller(
    cfg: Config, channel: str, rig_cfg: Config | None = None
) -> Iterator[tuple[Cia402Rig, Controller]]:
    """The emulated rig (built from ``rig_cfg``, default ``cfg``) and a lockstep controller on
    two virtual buses of one channel."""
    rig = Cia402Rig(rig_cfg or cfg, can.Bus(interface="virtual", channel=channel, receive_own_messages=False))
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        yield rig, Controller(cfg, loop_link(bus, cfg, name="test bus", peer_in_process=True), lockstep=True)
    finally:
        bus.shutdown()
        rig.close()


def test_config_selects_the_profile_and_refuses_a_mix(cfg_with: Callable[..., Config]) -> None:
    cfg = load_config(CIA402_YAML)
    assert cfg.profile is DriveProfile.CIA402
    assert all(d.eds_path == shipped_file("cia402_drive.eds") for d in cfg.drives)
    assert load_config().profile is DriveProfile.NATIVE
    with pytest.raises(ValueError, match="drives: all drives must share one profile, got cia402, native"):
        cfg_with(drives=[{"name": "a", "node_id": 1, "profile": "cia402"}, {"name": "b", "node_id": 2}])
    with pytest.raises(ValueError, match=r"drives\[0\].eds: no such EDS file"):
        cfg_with(
            drives=[
                {"name": "a", "node_id": 1, "profile": "cia402", "eds": "/nonexistent.eds"},
                {"name": "b", "node_id": 2, "profile": "cia402"},
            ]
        )


def test_lockstep_run_equals_simulate_bit_for_bit_and_settles() -> None:
    cfg = load_config(CIA402_YAML)
    out = run_rig(cfg, lockstep=True, duration=3.0)
    assert out.result.error is None and out.result.stop_reason == "completed"
    sim = simulate(cfg, duration_s=3.0).as_dict()
    series = out.result.series
    for name in (
        "theta",
        "i1_cmd",
        "i2_cmd",
        "i1_meas",
        "i2_meas",
        "load_counts",
        "motor1_counts",
        "motor2_counts",
        "true_theta",
    ):
        np.testing.assert_array_equal(series[name], sim[name], err_msg=name)
    truth = out.report["truth"]
    assert truth["available"]
    assert truth["settling_time_5pct_s"] is not None  # the D-AD regulation settles (plant truth)
    assert truth["rms_error_steady_rad"] < 1.5e-3


def test_startup_walk_configures_the_drives_and_shutdown_leaves_them_off(
    cia402_cfg: Config, channel: str
) -> None:
    with rig_and_controller(cia402_cfg, channel) as (rig, ctl):
        result = ctl.run(0.2)
        assert result.error is None, result.error
        assert rig.wait_for_syncs(ctl.stats.cycles + 2)  # the two shutdown SYNCs
        for slave in rig.slaves:
            rpdo1, tpdo1 = slave.rpdo.channels[0], slave.tpdo.channels[0]
            assert [(e.index, e.subindex) for e in rpdo1.entries] == [(0x6040, 0), (0x6071, 0)]
            assert [(e.index, e.subindex) for e in tpdo1.entries] == [(0x6041, 0), (0x6064, 0), (0x6077, 0)]
            assert rpdo1.trans_type == tpdo1.trans_type == 1
            assert not any(c.valid for c in slave.rpdo.channels[1:] + slave.tpdo.channels[2:])
            assert slave.drive.mode == obj.MODE_CST and slave.drive.abort_option == 1
            # Shutdown: torque 0, then disabled through the controlword, then NMT pre-operational.
            assert slave.drive.target_torque == 0 and slave.drive.current_a == 0.0
            assert slave.drive.state is State.SWITCH_ON_DISABLED
            end = time.monotonic() + 5.0  # the NMT command crosses a thread: bounded, not timed
            while slave.nmt_state != "PRE-OPERATIONAL" and time.monotonic() < end:
                time.sleep(0.002)
            assert slave.nmt_state == "PRE-OPERATIONAL"
        # The load encoder comes from the first drive only (both latch the same one).
        first, second = (s.tpdo.channels[1] for s in rig.slaves)
        assert [(e.index, e.subindex) for e in first.entries] == [(0x60E4, 1)]
        assert first.valid and first.trans_type == 1 and not second.valid
        assert ctl.stats.cycles == 200 and ctl.stats.stale_feedback == 0


def _refused(cfg: Config, channel: str, spoil: Callable[[Cia402Rig], None]) -> RunResult:
    with rig_and_controller(cfg, channel) as (rig, ctl):
        spoil(rig)
        result = ctl.run(0.05)
        for slave in rig.slaves:  # a refused start-up leaves every drive without torque
            assert slave.drive.state is not State.OPERATION_ENABLED and slave.drive.current_a == 0.0
        return result


def _refuse_mode(index: int, subindex: int, od: object, data: bytes) -> None:
    if index == obj.MODES_OF_OPERATION:
        raise SdoAbortedError(obj.ABORT_VALUE_RANGE)


@pytest.mark.parametrize(
    ("spoil", "line"),
    [
        (
            lambda rig: rig.slaves[0].node.set_data(obj.DEVICE_TYPE, 0, (0x00020191).to_bytes(4, "little")),
            "drive1 (node 1): device type 0x1000 = 0x00020191 is device profile 401, not CiA 402 (a drive); start-up refused",
        ),
        (
            lambda rig: rig.slaves[1].node.set_data(obj.SUPPORTED_MODES, 0, (1 << 7).to_bytes(4, "little")),
            "drive2 (node 2): supported drive modes 0x6502 = 0x00000080: cyclic synchronous torque (bit 9) not supported; start-up refused",
        ),
        (
            lambda rig: rig.slaves[1].node.add_write_callback(_refuse_mode),
            "drive2 (node 2): modes of operation 0x6060: SDO abort 0x06090030 (Value range of parameter exceeded); start-up refused",
        ),
    ],
    ids=["wrong-device-type", "no-cst", "sdo-abort"],
)
def test_startup_refusals_give_one_line(
    cia402_cfg: Config, channel: str, spoil: Callable[[Cia402Rig], None], line: str
) -> None:
    result = _refused(cia402_cfg, channel, spoil)
    assert result.stop_reason == "error"
    assert str(result.error) == line


def test_an_eds_without_the_load_angle_object_is_refused(
    cia402_cfg: Config, channel: str, tmp_path: Path
) -> None:
    text = shipped_file("cia402_drive.eds").read_text()
    eds = tmp_path / "vendor.eds"
    eds.write_text(text.replace("[60E4]", "[60E5]").replace("[60E4sub", "[60E5sub"))
    drives = [
        {"name": "drive1", "node_id": 1, "profile": "cia402", "eds": str(eds)},
        {"name": "drive2", "node_id": 2, "profile": "cia402"},
    ]
    cfg = cia402_cfg.with_changes(drives=drives)
    result = _refused(cfg, channel, lambda rig: None)
    assert str(result.error) == (
        "drive1 (node 1): its EDS has no object 0x60E4:1 to map into TPDO2;"
        " a CiA 402 CST drive must offer it; start-up refused"
    )


def test_an_emcy_during_the_run_is_a_safe_stop_naming_the_drive(cia402_cfg: Config, channel: str) -> None:
    with rig_and_controller(cia402_cfg, channel) as (rig, ctl):

        def trip() -> None:
            if rig.wait_for_syncs(50, timeout=30.0):
                with rig.lock:
                    rig.slaves[1].drive.trip(0x2310)

        t = threading.Thread(target=trip, daemon=True)
        t.start()
        result = ctl.run(5.0)
        t.join()
        assert result.stop_reason == "safety stop"
        assert str(result.error) == (
            "drive2 (node 2) sent EMCY 0x2310 (continuous over-current), error register 0x01;"
            f" stopped the rig at cycle {ctl.stats.stop_cycle}"
        )
        assert ctl.stats.cycles < 5000
        assert rig.wait_for_syncs(rig.syncs)  # the shutdown has gone out
        for slave in rig.slaves:
            assert slave.drive.current_a == 0.0 and slave.drive.state is not State.OPERATION_ENABLED


def _fault(rig: Cia402Rig) -> None:
    with rig.lock:
        rig.slaves[0].drive.trip(0x2310)
        rig.slaves[0].drive.begin_cycle()  # FAULT REACTION ACTIVE -> FAULT


def test_a_drive_in_fault_is_refused_unless_clear_faults(cia402_cfg: Config, channel: str) -> None:
    result = _refused(cia402_cfg, channel, _fault)
    assert str(result.error) == (
        "drive1 (node 1) is in FAULT at start-up (error code 0x603F = 0x2310: continuous over-current);"
        " clear it with --clear-faults once the cause is fixed"
    )
    with rig_and_controller(cia402_cfg, channel) as (rig, _ctl):
        _fault(rig)
        bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        try:
            link = loop_link(bus, cia402_cfg, name="test bus", peer_in_process=True)
            ctl = Controller(cia402_cfg, link, lockstep=True, clear_faults=True)
            result = ctl.run(0.05)
        finally:
            bus.shutdown()
        assert result.error is None, result.error
        assert rig.slaves[0].drive.error_code == 0


def test_bus_load_of_the_cia402_schedule(cfg_with: Callable[..., Config]) -> None:
    """1 kHz at 1 Mbit/s: SYNC 55 + 2 x (RPDO 95 + TPDO1 135) + TPDO2 95 = 610 bits worst case
    per cycle, plus three 65-bit heartbeats (both drives' and the master's) every 100 ms: 61.195 %;
    500 kbit/s cannot carry it."""
    load = schedule_load_from_config(load_config(CIA402_YAML))
    assert load.frames_per_cycle == 6
    assert load.cycle_time_worst_s == pytest.approx(610e-6)
    assert load.worst_load == pytest.approx(0.61195)
    slow = load_config(CIA402_YAML).with_changes(**{"bus.bitrate": 500_000})
    with pytest.raises(ValueError, match=r"122\.4 % of 500 kbit/s"):
        run_rig(slow, lockstep=True, duration=0.1)
