"""Tests of the emulated rig on a real python-can ``virtual`` bus (firmware_model.emulator and
.embedded), of ``dad_hil.transport.bus`` and of ``dad-hil emulate``.

The test side builds and reads frames with cantools on the shipped DBC (loaded independently
of dad_hil.wire.protocol), never with the emulator's own encoder. The emulator is driven frame by
frame through ``Emulator.handle(msg, now)`` with an explicit clock, so nothing depends on
timing; only the EmbeddedEmulator tests run a thread, and they wait on frames, not on time.
"""

from __future__ import annotations

import json
import threading
import uuid
from collections.abc import Iterator, Mapping
from typing import Any, cast

import can
import cantools
import numpy as np
import pytest
from cantools.database.can import Database

from dad_hil import cli
from dad_hil.config import Config, load_config
from dad_hil.control import law
from dad_hil.control.law import control_step, make_controller_params, new_controller_state
from dad_hil.control.reference import make_reference_params
from dad_hil.errors import BusOpenError
from dad_hil.sim.offline import simulate
from dad_hil.transport.bus import EMBEDDED_INTERFACE, open_bus, resolve_bus
from dad_hil.wire.protocol import CURRENT_LSB_A, default_dbc_path
from firmware_model import emulator as emulator_module
from firmware_model.embedded import EmbeddedEmulator
from firmware_model.emulator import Emulator
from firmware_model.physics import initial_state

DISABLED, ENABLED, FAULT = 0, 1, 2  # DriveState values as the DBC's VAL_ table has them
ENABLE, DISABLE, FAULT_CLEAR = 1, 2, 3  # DriveCommand values
FAULT_NONE, FAULT_WATCHDOG = 0, 1  # FaultCode values
WAIT_S = 5.0  # generous upper bound for frames from the emulator thread (never a timing assertion)

CFG = load_config()
PERIOD = CFG.control.period_s


def load_dbc() -> Database:
    """The shipped DBC, loaded by cantools independently of dad_hil.wire.protocol."""
    loaded = cantools.database.load_file(str(default_dbc_path()))
    assert isinstance(loaded, Database)
    return loaded


@pytest.fixture(scope="module")
def db() -> Database:
    return load_dbc()


def decode(db: Database, frame_id: int, data: bytes | bytearray) -> dict[str, Any]:
    """Raw-valued signals of one frame (enums as their integers)."""
    return dict(cast(Mapping[str, Any], db.decode_message(frame_id, bytes(data), decode_choices=False)))


def unique_channel() -> str:
    return f"dad-hil-test-{uuid.uuid4().hex}-bus"  # no trailing digits (see conftest.channel)


class Bench:
    """A controller-side bus and an emulator on a fresh virtual channel, driven frame by frame."""

    def __init__(self, db: Database, cfg: Config = CFG, *, lockstep: bool = True, bus: Any = None) -> None:
        self.db = db
        self.channel = unique_channel()
        self.emu_bus = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        self.ctl = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        self.emulator = Emulator(cfg, bus if bus is not None else self.emu_bus, lockstep=lockstep)
        self.now = 0.0

    def close(self) -> None:
        self.ctl.shutdown()
        self.emu_bus.shutdown()

    def pump(self, now: float | None = None) -> None:
        """Hand every frame waiting at the emulator's bus to ``handle`` at time ``now``."""
        if now is not None:
            self.now = now
        while (msg := self.emu_bus.recv(0)) is not None:
            self.emulator.handle(msg, self.now)

    def send_raw(self, msg: can.Message, now: float | None = None) -> None:
        self.ctl.send(msg)
        self.pump(now)

    def send(self, name: str, now: float | None = None, *, strict: bool = True, **signals: Any) -> None:
        m = self.db.get_message_by_name(name)
        data = m.encode(signals, strict=strict)
        self.send_raw(can.Message(arbitration_id=m.frame_id, data=data, is_extended_id=False), now)

    def replies(self) -> list[tuple[str, dict[str, Any]]]:
        """Every frame the emulator sent since the last call, decoded by cantools."""
        out: list[tuple[str, dict[str, Any]]] = []
        while (msg := self.ctl.recv(0)) is not None:
            name = self.db.get_message_by_frame_id(msg.arbitration_id).name
            out.append((name, decode(self.db, msg.arbitration_id, msg.data)))
        return out

    def sync(self, counter: int, now: float | None = None) -> dict[str, dict[str, Any]]:
        """Send SYNC; return this SYNC's FEEDBACK per message name (other replies are dropped)."""
        self.send("SYNC", now, counter=counter % 256)
        return {name: sig for name, sig in self.replies() if name.startswith("FEEDBACK")}

    def enable_both(self) -> None:
        self.send("DRIVE_COMMAND_DRIVE1", command=ENABLE)
        self.send("DRIVE_COMMAND_DRIVE2", command=ENABLE)
        self.replies()


@pytest.fixture
def bench(db: Database) -> Iterator[Bench]:
    b = Bench(db)
    yield b
    b.close()


def statuses(replies: list[tuple[str, dict[str, Any]]], name: str) -> list[dict[str, Any]]:
    return [sig for n, sig in replies if n == name]


# --- enable, setpoints, watchdog --------------------------------------------------------------


def test_boot_status_and_enable_handshake(bench: Bench) -> None:
    bench.emulator.poll(0.0)
    boot = bench.replies()
    for name in ("STATUS_DRIVE1", "STATUS_DRIVE2"):
        assert statuses(boot, name) == [{"state": DISABLED, "fault_code": FAULT_NONE, "rx_errors": 0}]
    bench.send("DRIVE_COMMAND_DRIVE1", command=ENABLE)
    replies = bench.replies()
    assert statuses(replies, "STATUS_DRIVE1") == [
        {"state": ENABLED, "fault_code": FAULT_NONE, "rx_errors": 0}
    ]
    assert statuses(replies, "STATUS_DRIVE2") == []
    # A repeated ENABLE is still acknowledged, so a controller can confirm it either way.
    bench.send("DRIVE_COMMAND_DRIVE1", command=ENABLE)
    assert statuses(bench.replies(), "STATUS_DRIVE1")[0]["state"] == ENABLED


def test_feedback_on_every_sync_with_cycle_and_state(bench: Bench) -> None:
    bench.send("DRIVE_COMMAND_DRIVE2", command=ENABLE)
    bench.replies()
    fb = bench.sync(19)
    assert set(fb) == {"FEEDBACK_DRIVE1", "FEEDBACK_DRIVE2"}
    assert fb["FEEDBACK_DRIVE1"]["cycle"] == fb["FEEDBACK_DRIVE2"]["cycle"] == 19 % 16
    assert fb["FEEDBACK_DRIVE1"]["state"] == DISABLED
    assert fb["FEEDBACK_DRIVE2"]["state"] == ENABLED
    # Both report the load encoder; each its own motor encoder (at rest, centred: equal here).
    assert fb["FEEDBACK_DRIVE1"]["load_position"] == fb["FEEDBACK_DRIVE2"]["load_position"]
    theta0 = CFG.rig.pendulum.initial_angle_rad
    expected_load = int(np.floor(theta0 * CFG.rig.sensors.load_encoder_cpr / (2 * np.pi)))
    assert fb["FEEDBACK_DRIVE1"]["load_position"] == expected_load


def test_setpoint_applied_one_sync_later(bench: Bench) -> None:
    bench.enable_both()
    fb0 = bench.sync(0)
    assert fb0["FEEDBACK_DRIVE1"]["current_measured"] == 0.0
    bench.send("SETPOINT_DRIVE1", current_setpoint=1.0, cycle=0)
    bench.send("SETPOINT_DRIVE2", current_setpoint=-0.5, cycle=0)
    fb1 = bench.sync(1)
    # Sampled before the setpoint is applied: still no current.
    assert fb1["FEEDBACK_DRIVE1"]["current_measured"] == 0.0
    assert fb1["FEEDBACK_DRIVE2"]["current_measured"] == 0.0
    bench.send("SETPOINT_DRIVE1", current_setpoint=1.0, cycle=1)
    bench.send("SETPOINT_DRIVE2", current_setpoint=-0.5, cycle=1)
    fb2 = bench.sync(2)
    # One period under the setpoint: the current loop (1.5 kHz) has moved most of the way.
    assert 0.5 < fb2["FEEDBACK_DRIVE1"]["current_measured"] <= 1.0
    assert -0.5 <= fb2["FEEDBACK_DRIVE2"]["current_measured"] < -0.25
    drives = bench.emulator.stats.drives
    assert [d.applied_current_a for d in drives] == [1.0, -0.5]
    assert [d.counters.late_setpoints for d in drives] == [0, 0]


def test_late_setpoint_is_counted_and_still_applied(bench: Bench) -> None:
    bench.enable_both()
    bench.sync(5)
    bench.send("SETPOINT_DRIVE1", current_setpoint=0.7, cycle=4)  # answers an older SYNC
    bench.sync(6)
    d1 = bench.emulator.stats.drives[0]
    assert d1.counters.late_setpoints == 1
    assert d1.applied_current_a == pytest.approx(0.7, abs=1e-12)


def test_setpoint_over_the_limit_is_clamped(bench: Bench) -> None:
    bench.enable_both()
    bench.sync(0)
    bench.send("SETPOINT_DRIVE1", current_setpoint=7.5, cycle=0)
    bench.sync(1)
    d1 = bench.emulator.stats.drives[0]
    assert d1.applied_current_a == CFG.rig.drive.current_limit_a
    assert d1.counters.clamps == 1


def run_until_watchdog(bench: Bench) -> tuple[int, int]:
    """Enable drive 1, feed setpoints for 5 cycles, then only SYNCs; return (last fed k, trip k)."""
    bench.send("DRIVE_COMMAND_DRIVE1", command=ENABLE)
    bench.replies()
    last_fed = 4
    for k in range(200):
        bench.send("SYNC", counter=k % 256)
        replies = bench.replies()
        if statuses(replies, "STATUS_DRIVE1") and statuses(replies, "STATUS_DRIVE1")[-1]["state"] == FAULT:
            return last_fed, k
        if k <= last_fed:
            bench.send("SETPOINT_DRIVE1", current_setpoint=1.0, cycle=k % 16)
    raise AssertionError("the watchdog never tripped")


def test_watchdog_trips_when_setpoints_stop(bench: Bench) -> None:
    last_fed, tripped_at = run_until_watchdog(bench)
    # Lockstep time is SYNC count x period: deterministic. The setpoint answering SYNC k is
    # stamped with SYNC k's time; the drive trips at the first SYNC more than watchdog_s later.
    periods = round(CFG.firmware.watchdog_s / PERIOD)
    assert tripped_at == last_fed + periods + 1
    d1 = bench.emulator.stats.drives[0]
    assert (d1.state, d1.fault, d1.applied_current_a) == ("FAULT", "WATCHDOG", 0.0)
    assert d1.counters.watchdog_trips == 1
    # The current decays to zero: FEEDBACK reports FAULT and, a few periods on, 0 A.
    for k in range(tripped_at + 1, tripped_at + 5):
        fb = bench.sync(k)
    assert fb["FEEDBACK_DRIVE1"]["state"] == FAULT
    assert fb["FEEDBACK_DRIVE1"]["current_measured"] == 0.0
    # Setpoints are ignored in FAULT.
    bench.send("SETPOINT_DRIVE1", current_setpoint=1.0, cycle=0)
    assert bench.emulator.stats.drives[0].counters.ignored_setpoints == 1


def test_fault_clear_then_enable(bench: Bench) -> None:
    run_until_watchdog(bench)
    bench.send("DRIVE_COMMAND_DRIVE1", command=ENABLE)
    refused = statuses(bench.replies(), "STATUS_DRIVE1")
    assert refused == [{"state": FAULT, "fault_code": FAULT_WATCHDOG, "rx_errors": 1}]
    bench.send("DRIVE_COMMAND_DRIVE1", command=FAULT_CLEAR)
    cleared = statuses(bench.replies(), "STATUS_DRIVE1")
    assert cleared[-1]["state"] == DISABLED
    assert cleared[-1]["fault_code"] == FAULT_NONE
    bench.send("DRIVE_COMMAND_DRIVE1", command=ENABLE)
    assert statuses(bench.replies(), "STATUS_DRIVE1")[-1]["state"] == ENABLED
    assert bench.emulator.stats.drives[0].counters.refused_commands == 1


def test_lockstep_wall_watchdog_cuts_a_silent_controller(bench: Bench) -> None:
    bench.enable_both()
    for k in range(3):
        bench.sync(k, now=0.0)
        bench.send("SETPOINT_DRIVE1", current_setpoint=1.0, cycle=k)
        bench.send("SETPOINT_DRIVE2", current_setpoint=-1.0, cycle=k)
    # The controller dies: no SYNC, so lockstep time stands still; only the wall clock moves.
    bench.emulator.poll(0.3)
    assert all(d.state == "ENABLED" for d in bench.emulator.stats.drives)
    bench.emulator.poll(0.6)
    replies = bench.replies()
    for name in ("STATUS_DRIVE1", "STATUS_DRIVE2"):
        assert statuses(replies, name)[-1]["state"] == FAULT
        assert statuses(replies, name)[-1]["fault_code"] == FAULT_WATCHDOG
    st = bench.emulator.stats
    assert st.wall_watchdog_trips == 2
    assert [d.applied_current_a for d in st.drives] == [0.0, 0.0]


def test_realtime_watchdog_uses_the_given_clock(db: Database) -> None:
    b = Bench(db, lockstep=False)
    try:
        b.send("DRIVE_COMMAND_DRIVE1", now=100.0, command=ENABLE)
        b.sync(0, now=100.0)
        b.send("SETPOINT_DRIVE1", now=100.0005, current_setpoint=0.5, cycle=0)
        b.emulator.poll(100.0005 + CFG.firmware.watchdog_s - 1e-4)
        assert b.emulator.stats.drives[0].state == "ENABLED"
        b.emulator.poll(100.0005 + CFG.firmware.watchdog_s + 1e-4)
        assert b.emulator.stats.drives[0].fault == "WATCHDOG"
        assert statuses(b.replies(), "STATUS_DRIVE1")[-1]["fault_code"] == FAULT_WATCHDOG
    finally:
        b.close()


def test_heartbeat_every_n_syncs_in_lockstep(bench: Bench) -> None:
    bench.emulator.poll(0.0)  # boot-up STATUS at lockstep time 0
    bench.replies()
    every = round(CFG.firmware.heartbeat_s / PERIOD)
    seen = []
    for k in range(1, 3 * every + 1):
        bench.send("SYNC", counter=k % 256)
        if statuses(bench.replies(), "STATUS_DRIVE1"):
            seen.append(k)
    assert seen == [every, 2 * every, 3 * every]


# --- malformed and foreign traffic ------------------------------------------------------------


def _frames(db: Database) -> dict[str, tuple[can.Message, str, bool]]:
    """name -> (frame, stats counter that must count it, counts in drive 1's rx_errors)."""
    sp = db.get_message_by_name("SETPOINT_DRIVE1")
    cmd = db.get_message_by_name("DRIVE_COMMAND_DRIVE1")
    sync = db.get_message_by_name("SYNC")
    good_sp = sp.encode({"current_setpoint": 2.0, "cycle": 0})
    return {
        "setpoint short DLC": (
            can.Message(arbitration_id=sp.frame_id, data=good_sp[:2], is_extended_id=False),
            "malformed_frames",
            True,
        ),
        "setpoint long DLC": (
            can.Message(arbitration_id=sp.frame_id, data=good_sp + b"\0", is_extended_id=False),
            "malformed_frames",
            True,
        ),
        "setpoint out of range": (
            can.Message(
                arbitration_id=sp.frame_id,
                data=sp.encode({"current_setpoint": 10.001, "cycle": 0}, strict=False),
                is_extended_id=False,
            ),
            "malformed_frames",
            True,
        ),
        "undefined command": (
            can.Message(
                arbitration_id=cmd.frame_id,
                data=cmd.encode({"command": 7}, strict=False),
                is_extended_id=False,
            ),
            "malformed_frames",
            True,
        ),
        "command zero": (
            can.Message(arbitration_id=cmd.frame_id, data=b"\0", is_extended_id=False),
            "malformed_frames",
            True,
        ),
        "remote setpoint": (
            can.Message(
                arbitration_id=sp.frame_id, is_remote_frame=True, dlc=sp.length, is_extended_id=False
            ),
            "malformed_frames",
            True,
        ),
        "FD setpoint on a classical bus": (
            can.Message(arbitration_id=sp.frame_id, data=good_sp, is_fd=True, is_extended_id=False),
            "malformed_frames",
            True,
        ),
        "SYNC wrong DLC": (
            can.Message(arbitration_id=sync.frame_id, data=b"\0\0", is_extended_id=False),
            "malformed_frames",
            False,
        ),
        "error frame": (can.Message(is_error_frame=True, arbitration_id=0x20000004), "error_frames", False),
        "foreign id": (
            can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False),
            "foreign_frames",
            False,
        ),
        "foreign extended id": (
            can.Message(arbitration_id=0x1ABCDE00, data=b"\x01", is_extended_id=True),
            "foreign_frames",
            False,
        ),
    }


@pytest.mark.parametrize("case", list(_frames(load_dbc())))
def test_bad_frames_are_counted_and_change_nothing(bench: Bench, db: Database, case: str) -> None:
    msg, counter, per_drive = _frames(db)[case]
    bench.enable_both()
    bench.sync(0)
    bench.send("SETPOINT_DRIVE1", current_setpoint=0.5, cycle=0)
    bench.replies()
    before = bench.emulator.stats
    bench.send_raw(msg)
    after = bench.emulator.stats
    assert getattr(after, counter) == getattr(before, counter) + 1
    assert after.drives[0].counters.rx_errors == (1 if per_drive else 0)
    assert after.drives[1].counters.rx_errors == 0
    assert [d.state for d in after.drives] == ["ENABLED", "ENABLED"]
    assert after.syncs == before.syncs
    assert bench.emulator.drives[0].pending_current_a == 0.5, "the good setpoint still stands"
    fb = bench.sync(1)
    assert fb["FEEDBACK_DRIVE1"]["state"] == ENABLED
    assert bench.emulator.stats.drives[0].applied_current_a == 0.5


def test_rx_errors_reported_in_status(bench: Bench, db: Database) -> None:
    sp = db.get_message_by_name("SETPOINT_DRIVE2")
    bench.send_raw(can.Message(arbitration_id=sp.frame_id, data=b"\0", is_extended_id=False))
    bench.send("SETPOINT_DRIVE2", current_setpoint=0.1, cycle=0)  # ignored: disabled
    bench.send("DRIVE_COMMAND_DRIVE2", command=DISABLE)  # acknowledged with a STATUS
    assert statuses(bench.replies(), "STATUS_DRIVE2")[-1]["rx_errors"] == 2


def test_own_feedback_ids_from_another_device_are_flagged(bench: Bench) -> None:
    bench.send("FEEDBACK_DRIVE1", load_position=1, motor_position=2, current_measured=0.0, cycle=0, state=0)
    assert bench.emulator.stats.unexpected_frames == 1


# --- transmission failures --------------------------------------------------------------------


class FlakyBus:
    """Wraps a bus; ``send`` raises CanOperationError (like ENOBUFS) for the next ``fail`` calls."""

    def __init__(self, inner: can.BusABC, fail: int) -> None:
        self.inner = inner
        self.fail = fail

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.fail > 0:
            self.fail -= 1
            raise can.CanOperationError("Failed to transmit: No buffer space available", 105)
        self.inner.send(msg, timeout)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.inner.recv(timeout)


def test_send_errors_are_retried_then_counted(db: Database) -> None:
    b = Bench(db)
    try:
        flaky = FlakyBus(b.emu_bus, fail=1)
        b.emulator.bus = flaky  # type: ignore[assignment]
        fb = b.sync(0)
        assert set(fb) == {"FEEDBACK_DRIVE1", "FEEDBACK_DRIVE2"}, "one failure is retried"
        assert b.emulator.stats.tx_retries == 1
        flaky.fail = 10**6
        b.sync(1)  # must not raise
        st = b.emulator.stats
        assert st.tx_errors >= 2
        assert "No buffer space" in st.last_tx_error
    finally:
        b.close()


# --- lockstep determinism and equality with the offline simulator ----------------------------


def drive_with_law(db: Database, cfg: Config, n: int, *, lockstep: bool = True) -> dict[str, list[float]]:
    """Close the loop over the bus with the project's control law on the test side."""
    c = make_controller_params(cfg, CURRENT_LSB_A, allocation=cfg.control.allocation)
    s = new_controller_state()
    q = make_reference_params(cfg.control.reference)
    out = np.zeros(law.N_OUT)
    rec: dict[str, list[float]] = {k: [] for k in ("load", "m1", "m2", "i1m", "i2m", "i1", "i2")}
    b = Bench(db, cfg, lockstep=lockstep)
    try:
        b.enable_both()
        for k in range(n):
            fb = b.sync(k, now=k * cfg.control.period_s)
            f1, f2 = fb["FEEDBACK_DRIVE1"], fb["FEEDBACK_DRIVE2"]
            assert f1["state"] == f2["state"] == ENABLED
            control_step(
                c,
                s,
                q,
                float(k),
                float(f1["load_position"]),
                float(f1["motor_position"]),
                float(f2["motor_position"]),
                out,
            )
            b.send("SETPOINT_DRIVE1", current_setpoint=float(out[law.O_I1]), cycle=k % 16)
            b.send("SETPOINT_DRIVE2", current_setpoint=float(out[law.O_I2]), cycle=k % 16)
            for key, value in (
                ("load", f1["load_position"]),
                ("m1", f1["motor_position"]),
                ("m2", f2["motor_position"]),
                ("i1m", f1["current_measured"]),
                ("i2m", f2["current_measured"]),
                ("i1", out[law.O_I1]),
                ("i2", out[law.O_I2]),
            ):
                rec[key].append(float(value))
        assert b.emulator.stats.malformed_frames == 0
    finally:
        b.close()
    return rec


@pytest.mark.parametrize("allocation", ["dad-constant", "single"])
def test_lockstep_over_the_bus_equals_offline_simulator(db: Database, allocation: str) -> None:
    cfg = CFG.with_changes(**{"control.allocation": allocation})
    n = 400
    bus_run = drive_with_law(db, cfg, n)
    sim = simulate(cfg, duration_s=n * cfg.control.period_s)
    assert sim["t"].size == n
    pairs = {
        "load": "load_counts",
        "m1": "motor1_counts",
        "m2": "motor2_counts",
        "i1m": "i1_meas",
        "i2m": "i2_meas",
        "i1": "i1_cmd",
        "i2": "i2_cmd",
    }
    for ours, theirs in pairs.items():
        np.testing.assert_array_equal(np.array(bus_run[ours]), sim[theirs], err_msg=ours)
    assert np.ptp(sim["i1_meas"]) > 0.0, "the run must actually move current"


def test_realtime_with_exact_sync_times_equals_lockstep(db: Database) -> None:
    n = 120
    lock = drive_with_law(db, CFG, n, lockstep=True)
    real = drive_with_law(db, CFG, n, lockstep=False)
    assert real == lock


def test_two_lockstep_emulators_fed_the_same_frames_agree(db: Database) -> None:
    rng = np.random.default_rng(7)
    script: list[tuple[str, dict[str, Any]]] = [
        ("DRIVE_COMMAND_DRIVE1", {"command": ENABLE}),
        ("DRIVE_COMMAND_DRIVE2", {"command": ENABLE}),
    ]
    for k in range(150):
        script.append(("SYNC", {"counter": k % 256}))
        script.append(
            ("SETPOINT_DRIVE1", {"current_setpoint": round(float(rng.uniform(-3, 3)), 3), "cycle": k % 16})
        )
        script.append(
            ("SETPOINT_DRIVE2", {"current_setpoint": round(float(rng.uniform(-3, 3)), 3), "cycle": k % 16})
        )
    runs = []
    for _ in range(2):
        b = Bench(db)
        try:
            frames: list[tuple[int, bytes]] = []
            for name, sig in script:
                b.send(name, **sig)
                while (msg := b.ctl.recv(0)) is not None:
                    frames.append((msg.arbitration_id, bytes(msg.data)))
            runs.append(frames)
        finally:
            b.close()
    assert len(runs[0]) > 300
    assert runs[0] == runs[1]


def test_new_session_resets_the_plant(bench: Bench) -> None:
    bench.enable_both()
    first = bench.sync(0)
    for k in range(50):
        bench.send("SETPOINT_DRIVE1", current_setpoint=2.0, cycle=k % 16)
        bench.send("SETPOINT_DRIVE2", current_setpoint=2.0, cycle=k % 16)
        moved = bench.sync(k + 1)
    assert moved["FEEDBACK_DRIVE1"]["motor_position"] != first["FEEDBACK_DRIVE1"]["motor_position"]
    bench.send("DRIVE_COMMAND_DRIVE1", command=DISABLE)
    bench.send("DRIVE_COMMAND_DRIVE2", command=DISABLE)
    bench.send("DRIVE_COMMAND_DRIVE1", command=ENABLE)  # all were disabled: a new session
    np.testing.assert_array_equal(bench.emulator.plant_state, initial_state(CFG.rig))
    assert not bench.emulator.physics_running
    bench.send("DRIVE_COMMAND_DRIVE2", command=ENABLE)
    again = bench.sync(0)
    assert again == first
    assert bench.emulator.stats.sessions == 2


def test_physics_held_until_the_first_sync(db: Database) -> None:
    b = Bench(db, lockstep=False)
    try:
        b.enable_both()
        b.emulator.poll(5.0)  # wall time passes, no SYNC yet
        np.testing.assert_array_equal(b.emulator.plant_state, initial_state(CFG.rig))
        b.sync(0, now=5.0)
        b.emulator.poll(5.0 + 10 * PERIOD)
        assert b.emulator.stats.physics_substeps == 10 * CFG.substeps_per_period
    finally:
        b.close()


# --- the embedded emulator (a real thread) ----------------------------------------------------


def wait_for(bus: can.BusABC, db: Database, name: str, **want: int) -> dict[str, Any]:
    """The first frame ``name`` whose signals include ``want`` (fails after WAIT_S of silence)."""
    frame_id = db.get_message_by_name(name).frame_id
    while (msg := bus.recv(WAIT_S)) is not None:
        if msg.arbitration_id == frame_id:
            sig = decode(db, frame_id, msg.data)
            if all(sig[k] == v for k, v in want.items()):
                return sig
    raise AssertionError(f"no {name} with {want}")


def test_embedded_emulator_round_trip_and_clean_exit(db: Database) -> None:
    channel = unique_channel()
    ctl = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        with EmbeddedEmulator(CFG, channel, lockstep=True) as emu:
            for name in ("DRIVE_COMMAND_DRIVE1", "DRIVE_COMMAND_DRIVE2"):
                m = db.get_message_by_name(name)
                ctl.send(
                    can.Message(
                        arbitration_id=m.frame_id, data=m.encode({"command": ENABLE}), is_extended_id=False
                    )
                )
            wait_for(ctl, db, "STATUS_DRIVE1", state=ENABLED)
            sync = db.get_message_by_name("SYNC")
            ctl.send(
                can.Message(
                    arbitration_id=sync.frame_id, data=sync.encode({"counter": 3}), is_extended_id=False
                )
            )
            assert wait_for(ctl, db, "FEEDBACK_DRIVE2", cycle=3)["state"] == ENABLED
            assert emu.alive
            emu.check()
        assert not emu.alive
        # Stopping powers the drives off and says so.
        wait_for(ctl, db, "STATUS_DRIVE1", state=DISABLED)
        assert [d.state for d in emu.stats.drives] == ["DISABLED", "DISABLED"]
        assert [d.applied_current_a for d in emu.stats.drives] == [0.0, 0.0]
    finally:
        ctl.shutdown()


def test_embedded_emulator_reraises_the_thread_error(monkeypatch: pytest.MonkeyPatch) -> None:
    def broken_run(
        self: Emulator, stop_event: threading.Event, duration_s: float | None = None, **_: Any
    ) -> None:
        raise RuntimeError("emulator blew up")

    monkeypatch.setattr(emulator_module.Emulator, "run", broken_run)
    with (
        pytest.raises(RuntimeError, match="emulator blew up"),
        EmbeddedEmulator(CFG, unique_channel(), lockstep=False),
    ):
        pass
    # When the body fails too, its error wins and carries a note about the emulator's.
    with pytest.raises(KeyError) as info, EmbeddedEmulator(CFG, unique_channel(), lockstep=False):
        raise KeyError("body")
    assert any("emulator blew up" in note for note in info.value.__notes__)


def test_run_raises_when_the_bus_keeps_failing(db: Database) -> None:
    class DeadBus(FlakyBus):
        def recv(self, timeout: float | None = None) -> can.Message | None:
            raise can.CanOperationError("Error receiving: Network is down")

    b = Bench(db)
    try:
        b.emulator.bus = DeadBus(b.emu_bus, fail=0)  # type: ignore[assignment]
        b.emulator.poll_interval_s = 1e-4
        with pytest.raises(can.CanOperationError):
            b.emulator.run(threading.Event())
        assert b.emulator.stats.recv_errors == emulator_module.MAX_CONSECUTIVE_RECV_ERRORS
        assert [d.state for d in b.emulator.stats.drives] == ["DISABLED", "DISABLED"]
    finally:
        b.close()


def test_arrival_time_trusts_only_plausible_receive_stamps() -> None:
    offset = 1_700_000_000.0  # time.time() - run clock
    now = 50.0
    fresh = can.Message(timestamp=offset + now - 0.004)
    assert emulator_module.arrival_time(fresh, now, offset) == pytest.approx(now - 0.004)
    future = can.Message(timestamp=offset + now + 0.001)  # software stamp jitter
    assert emulator_module.arrival_time(future, now, offset) == now
    other_epoch = can.Message(timestamp=12.5)  # e.g. boot-relative hardware stamps
    assert emulator_module.arrival_time(other_epoch, now, offset) == now
    stale = can.Message(timestamp=offset + now - 10 * emulator_module.MAX_RX_AGE_S)
    assert emulator_module.arrival_time(stale, now, offset) == now


# --- bus selection and the command ------------------------------------------------------------


def test_resolve_bus() -> None:
    spec = resolve_bus(CFG, "vcan0", None)
    assert (spec.interface, spec.channel) == ("socketcan", "vcan0")
    assert spec.bitrate == CFG.bus.bitrate
    assert resolve_bus(CFG, "x", "virtual").interface == "virtual"
    default = resolve_bus(CFG, None, None)
    assert (
        (default.interface, default.channel)
        == (CFG.bus.interface, CFG.bus.channel)
        == (EMBEDDED_INTERFACE, "dad-hil")
    )
    with pytest.raises(BusOpenError):
        resolve_bus(CFG, " ", None)


def test_open_bus_failures_are_one_line_bus_open_errors() -> None:
    with pytest.raises(BusOpenError, match="interface nosuchdriver channel c0") as info:
        open_bus("nosuchdriver", "c0", 1_000_000)
    assert "\n" not in str(info.value)
    with pytest.raises(BusOpenError, match="interface socketcan channel dadhilnosuch0"):
        # Fails on every machine: no AF_CAN here, no such device where SocketCAN exists.
        open_bus("socketcan", "dadhilnosuch0", 1_000_000)
    with pytest.raises(BusOpenError, match="channel"):
        open_bus("virtual", "v", 1_000_000, options={"channel": "other"})
    with pytest.raises(BusOpenError):
        open_bus(EMBEDDED_INTERFACE, "dad-hil", 1_000_000)
    bus = open_bus("virtual", unique_channel(), 1_000_000)
    bus.shutdown()


def test_emulate_refuses_the_embedded_interface(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["emulate", "--duration", "0.1"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("dad-hil: error:") and "embedded" in err and "--bus" in err
    assert "\n" not in err


def test_emulate_reports_a_bus_that_will_not_open(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["emulate", "--bus", "dadhilnosuch0", "--duration", "0.1"]) == 1
    err = capsys.readouterr().err.strip()
    assert "socketcan" in err and "dadhilnosuch0" in err and "\n" not in err


def test_emulate_json_stats(capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli.main(
        ["emulate", "--interface", "virtual", "--bus", unique_channel(), "--duration", "0.1", "--json"]
    )
    assert rc == 0
    captured = capsys.readouterr()
    data = json.loads(captured.out)
    assert data["interface"] == "virtual"
    assert data["lockstep"] is False
    assert [d["state"] for d in data["drives"]] == ["DISABLED", "DISABLED"]
    assert data["status_frames"] >= 2, "boot-up STATUS of both drives"
    assert "virtual" in captured.err


# --- lockstep follows the SYNC counter (a controller that skipped slots) ----------------------


def _hold_then_sync(db: Database, counters: list[int], setpoints_until: int) -> tuple[dict[str, Any], Any]:
    """Enable, then SYNC at each counter; setpoints (1.0 / -0.4 A) answer the SYNCs up to
    ``setpoints_until``. Returns the last SYNC's FEEDBACK and the emulator's stats."""
    b = Bench(db)
    try:
        b.enable_both()
        fb: dict[str, Any] = {}
        for c in counters:
            fb = b.sync(c)
            if c <= setpoints_until:
                b.send("SETPOINT_DRIVE1", current_setpoint=1.0, cycle=c % 16)
                b.send("SETPOINT_DRIVE2", current_setpoint=-0.4, cycle=c % 16)
                b.replies()
        return fb, (b.emulator.stats, b.emulator.firmware_time(0.0), b.emulator.plant_state)
    finally:
        b.close()


def test_skipped_slots_advance_the_lockstep_plant_under_the_held_setpoints(db: Database) -> None:
    # SYNC 0, 1, then the controller stalls and the counter jumps to 7 -- against a controller
    # that sent every SYNC but no new setpoint: the drives held the same currents either way.
    # (While no SYNC comes a drive keeps the current it applied at the last one; a setpoint
    # received since waits for the next SYNC, as ever. Same setpoints at 0 and 1: same currents.)
    jumped, (st_j, t_j, x_j) = _hold_then_sync(db, [0, 1, 7, 8], setpoints_until=1)
    steady, (st_s, t_s, x_s) = _hold_then_sync(db, list(range(9)), setpoints_until=1)
    assert jumped == steady
    np.testing.assert_array_equal(x_j, x_s)
    assert t_j == t_s == pytest.approx(9 * PERIOD), "the lockstep clock moves by the counter's steps"
    assert st_j.physics_substeps == st_s.physics_substeps == 9 * CFG.substeps_per_period
    assert (st_j.syncs, st_s.syncs) == (4, 9)
    # Across a counter wrap: 250 → 3 is 9 slots.
    wrapped, (st_w, _, _) = _hold_then_sync(db, [250, 251, 3], setpoints_until=251)
    assert st_w.physics_substeps == (1 + 1 + 8) * CFG.substeps_per_period
    assert wrapped["FEEDBACK_DRIVE1"]["cycle"] == 3


def test_a_stall_longer_than_the_watchdog_trips_it_during_the_skip(db: Database) -> None:
    periods = round(CFG.firmware.watchdog_s / PERIOD)
    jump = periods + 20
    jumped, (st_j, _, x_j) = _hold_then_sync(db, [0, 1, jump], setpoints_until=1)
    steady, (_, _, x_s) = _hold_then_sync(db, list(range(jump + 1)), setpoints_until=1)
    assert jumped["FEEDBACK_DRIVE1"]["state"] == FAULT
    assert jumped == steady
    np.testing.assert_array_equal(x_j, x_s)
    assert [d.fault for d in st_j.drives] == ["WATCHDOG", "WATCHDOG"]


def test_truth_is_recorded_at_each_latch_keyed_by_the_unwrapped_counter(db: Database) -> None:
    b = Bench(db)
    try:
        b.emulator.record_truth()
        assert b.emulator.truth() is not None
        b.enable_both()
        states, loads = [], []
        for c in (254, 255, 0, 5, 6):  # wraps, and a jump of 5
            states.append(b.emulator.plant_state)
            loads.append(b.sync(c)["FEEDBACK_DRIVE1"]["load_position"])
            b.send("SETPOINT_DRIVE1", current_setpoint=2.0, cycle=c % 16)
            b.send("SETPOINT_DRIVE2", current_setpoint=-1.0, cycle=c % 16)
        truth = b.emulator.truth()
    finally:
        b.close()
    assert truth is not None
    ticks, rows = truth
    assert ticks.tolist() == [254, 255, 256, 261, 262]
    assert set(rows) == set(emulator_module.TRUTH_SIGNALS)
    # At the latch: the state the SYNC found (after a jump, after the skipped slots' motion),
    # the very sample the load encoder reported.
    no_jump = [0, 1, 2, 4]
    np.testing.assert_array_equal(rows["true_theta"][no_jump], [states[i][0] for i in no_jump])
    np.testing.assert_array_equal(rows["true_omega"][no_jump], [states[i][1] for i in no_jump])
    assert rows["true_theta"][3] != states[3][0]
    cpr = CFG.rig.sensors.load_encoder_cpr
    assert np.floor(rows["true_theta"] * cpr / (2 * np.pi)).tolist() == loads
    for name in ("true_gap_open_fraction", "true_saturated_fraction"):
        assert ((rows[name] >= 0.0) & (rows[name] <= 1.0)).all(), name
    # No current in the first two periods (setpoints apply at the next SYNC), then the meshes load.
    assert (rows["true_peak_mesh_tau"][:2] == 0.0).all() and (rows["true_peak_mesh_tau"][2:] > 0.0).all()


def test_truth_is_off_unless_asked_and_a_new_session_starts_it_afresh(bench: Bench) -> None:
    assert bench.emulator.truth() is None
    bench.emulator.record_truth()
    bench.enable_both()
    for k in range(3):
        bench.sync(k)
    bench.send("DRIVE_COMMAND_DRIVE1", command=DISABLE)
    bench.send("DRIVE_COMMAND_DRIVE2", command=DISABLE)
    bench.enable_both()
    bench.sync(0)
    truth = bench.emulator.truth()
    assert truth is not None
    assert truth[0].tolist() == [0]
