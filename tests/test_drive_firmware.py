"""Tests of one drive's firmware logic (firmware_model.drive) with an injected clock: the
enable/fault state machine, pending setpoints applied at SYNC, the current clamp, the watchdog
and the heartbeat schedule. No bus and no wall clock: every time is passed in."""

from __future__ import annotations

import pytest

from dad_hil.config import load_config
from dad_hil.wire.protocol import Command, DriveState, FaultCode
from firmware_model.drive import DriveFirmware

WATCHDOG_S = 0.02
HEARTBEAT_S = 0.1
LIMIT_A = 3.0


def make_drive() -> DriveFirmware:
    return DriveFirmware(
        1, watchdog_s=WATCHDOG_S, heartbeat_s=HEARTBEAT_S, current_limit_a=LIMIT_A, name="d1"
    )


def enabled_drive(now: float = 0.0) -> DriveFirmware:
    d = make_drive()
    assert d.on_command(Command.ENABLE, now)
    assert d.state == DriveState.ENABLED
    return d


def test_starts_disabled_and_announces_itself() -> None:
    d = make_drive()
    assert d.state == DriveState.DISABLED
    assert d.fault == FaultCode.NONE
    assert d.applied_current_a == 0.0
    assert d.status_due(0.0), "boot-up STATUS"
    d.mark_status_sent(0.0)
    assert not d.status_due(0.0)


def test_from_config_takes_firmware_and_limit() -> None:
    cfg = load_config()
    d = DriveFirmware.from_config(cfg, cfg.drives[1])
    assert (d.node_id, d.name) == (cfg.drives[1].node_id, cfg.drives[1].name)
    assert d.watchdog_s == cfg.firmware.watchdog_s
    assert d.heartbeat_s == cfg.firmware.heartbeat_s
    assert d.current_limit_a == cfg.rig.drive.current_limit_a
    assert DriveFirmware.from_config(cfg, cfg.drives[0], heartbeat_s=0.5).heartbeat_s == 0.5


def test_setpoint_is_pending_until_sync() -> None:
    d = enabled_drive()
    assert d.on_sync(0.001) == 0.0, "no setpoint yet: zero current"
    assert d.on_setpoint(1.25, 0.0015)
    assert d.pending_current_a == 1.25
    assert d.applied_current_a == 0.0, "not applied before the SYNC"
    assert d.on_sync(0.002) == 1.25
    assert d.applied_current_a == 1.25
    # Held: a missed setpoint repeats the last one (until the watchdog).
    assert d.on_sync(0.003) == 1.25
    assert d.counters.setpoints == 1


def test_setpoints_ignored_unless_enabled() -> None:
    d = make_drive()
    assert not d.on_setpoint(1.0, 0.0)
    assert d.counters.ignored_setpoints == 1
    assert d.on_sync(0.001) == 0.0
    # Enabling does not resurrect a setpoint sent while disabled.
    d.on_command(Command.ENABLE, 0.001)
    assert d.pending_current_a == 0.0
    assert d.on_sync(0.002) == 0.0
    assert d.status_rx_errors == 1, "STATUS.rx_errors counts ignored frames too (DBC)"


@pytest.mark.parametrize(("request_a", "applied_a"), [(4.5, LIMIT_A), (-7.0, -LIMIT_A), (2.999, 2.999)])
def test_current_limit_clamps_and_counts(request_a: float, applied_a: float) -> None:
    d = enabled_drive()
    d.on_setpoint(request_a, 0.0)
    assert d.on_sync(0.001) == applied_a
    assert d.counters.clamps == (0 if request_a == applied_a else 1)


def test_disable_zeroes_current_at_once() -> None:
    d = enabled_drive()
    d.on_setpoint(2.0, 0.0)
    d.on_sync(0.001)
    d.mark_status_sent(0.001)
    assert d.on_command(Command.DISABLE, 0.0015)
    assert d.state == DriveState.DISABLED
    assert d.applied_current_a == 0.0
    assert d.pending_current_a == 0.0
    assert d.status_due(0.0015), "state change: STATUS at once"
    assert d.on_sync(0.002) == 0.0


def test_watchdog_trips_after_silence_measured_from_last_setpoint() -> None:
    d = enabled_drive(0.0)
    d.on_setpoint(1.0, 0.005)
    d.on_sync(0.006)
    deadline = 0.005 + WATCHDOG_S
    assert d.watchdog_deadline() == pytest.approx(deadline)
    assert not d.check_watchdog(deadline), "exactly at the limit is not 'more than'"
    assert d.state == DriveState.ENABLED
    d.mark_status_sent(deadline)
    assert d.check_watchdog(deadline + 1e-6)
    assert d.state == DriveState.FAULT
    assert d.fault == FaultCode.WATCHDOG
    assert d.applied_current_a == 0.0, "current cut at once"
    assert d.counters.watchdog_trips == 1
    assert d.status_due(deadline + 1e-6)
    assert d.on_sync(deadline + 0.001) == 0.0


def test_watchdog_measured_from_enable_when_no_setpoint_came() -> None:
    d = make_drive()
    d.on_setpoint(1.0, 0.0)  # ignored: disabled; must not feed the watchdog
    d.on_command(Command.ENABLE, 1.0)
    assert not d.check_watchdog(1.0 + WATCHDOG_S)
    assert d.check_watchdog(1.0 + WATCHDOG_S + 1e-4)


def test_on_sync_checks_the_watchdog_first() -> None:
    d = enabled_drive(0.0)
    d.on_setpoint(1.0, 0.0)
    assert d.on_sync(WATCHDOG_S + 0.001) == 0.0
    assert d.state == DriveState.FAULT


def test_repeated_enable_does_not_feed_the_watchdog() -> None:
    d = enabled_drive(0.0)
    assert d.on_command(Command.ENABLE, 0.015)  # harmless no-op
    assert d.check_watchdog(WATCHDOG_S + 1e-4)


def test_fault_only_leaves_by_fault_clear() -> None:
    d = enabled_drive(0.0)
    d.trip(FaultCode.WATCHDOG)
    assert not d.on_command(Command.ENABLE, 1.0)
    assert not d.on_command(Command.DISABLE, 1.0)
    assert d.state == DriveState.FAULT
    assert d.counters.refused_commands == 2
    assert not d.on_setpoint(1.0, 1.0)
    assert d.counters.ignored_setpoints == 1
    assert d.on_command(Command.FAULT_CLEAR, 1.1)
    assert (d.state, d.fault) == (DriveState.DISABLED, FaultCode.NONE)
    assert d.on_command(Command.ENABLE, 1.2)
    assert d.state == DriveState.ENABLED
    assert not d.check_watchdog(1.2 + WATCHDOG_S), "watchdog restarts at the new enable"


def test_noop_commands_are_accepted_without_state_change() -> None:
    d = make_drive()
    d.mark_status_sent(0.0)
    assert d.on_command(Command.DISABLE, 0.0)
    assert d.on_command(Command.FAULT_CLEAR, 0.0)
    assert d.state == DriveState.DISABLED
    assert not d.status_due(0.0)
    assert d.counters.commands == 2
    assert d.counters.refused_commands == 0


def test_heartbeat_schedule() -> None:
    d = make_drive()
    d.mark_status_sent(0.0)
    assert not d.status_due(HEARTBEAT_S / 2)
    assert d.status_due(HEARTBEAT_S)
    d.mark_status_sent(HEARTBEAT_S)
    assert not d.status_due(HEARTBEAT_S * 1.5)
    d.request_status()
    assert d.status_due(HEARTBEAT_S * 1.5)


def test_rx_errors_change_nothing_else() -> None:
    d = enabled_drive()
    d.on_setpoint(1.0, 0.0)
    d.on_rx_error()
    assert d.counters.rx_errors == 1
    assert d.state == DriveState.ENABLED
    assert d.pending_current_a == 1.0


def test_power_off_and_trip_arguments() -> None:
    d = enabled_drive()
    d.trip(FaultCode.OVERCURRENT)
    assert d.counters.watchdog_trips == 0
    d.power_off()
    assert (d.state, d.fault, d.applied_current_a) == (DriveState.DISABLED, FaultCode.NONE, 0.0)
    with pytest.raises(ValueError):
        d.trip(FaultCode.NONE)
    with pytest.raises(ValueError):
        DriveFirmware(1, watchdog_s=0.0, heartbeat_s=0.1, current_limit_a=1.0)


def test_snapshot_is_a_frozen_copy() -> None:
    d = enabled_drive()
    snap = d.snapshot()
    d.on_setpoint(9.0, 0.0)
    assert snap.state == "ENABLED"
    assert snap.counters.setpoints == 0
    assert d.counters.setpoints == 1
