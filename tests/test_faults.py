"""Faults injected on purpose (issue #11, items 1-3): the schema, the emulator's injection, the
controller's reaction to each class, and the ``dad-hil faults`` matrix.

Every run is a real lockstep run over python-can virtual buses against the embedded emulator
(no mocks, no timing assertions): the fault is injected at a fixed cycle, and each test checks
the reaction the README's Safety table states, within its number of cycles, that both drives
are at zero current within one cycle of a safe stop, and that the recording reads back with
every frame the controller sent and received.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from dad_hil import cli
from dad_hil.config import Config, ConfigError, load_config
from dad_hil.fault_spec import CIA402_FAULT_KINDS, FaultKind, parse_fault_arg
from dad_hil.loop.fault_matrix import FAULT_CYCLE, run_fault_matrix
from dad_hil.loop.plausibility import load_step_bound_counts, motor_step_bound_counts
from dad_hil.loop.run import RunOutcome, run_rig

START = 100
"""The cycle each fault starts at in these tests."""


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config()


def _run(cfg: Config, tmp_path: Path, *faults: dict[str, Any], cycles: int = 250) -> tuple[RunOutcome, int]:
    """A lockstep run with ``faults`` (each starting at START unless it says), recorded; the
    outcome and the number of frames the log reads back."""
    run_cfg = cfg.with_changes(faults=[{"start_cycle": START, **f} for f in faults])
    log = tmp_path / f"run{len(list(tmp_path.glob('run*.log')))}.log"  # one test may run several
    outcome = run_rig(run_cfg, duration=cycles * cfg.control.period_s, lockstep=True, log=str(log))
    with can.LogReader(str(log)) as reader:
        frames = sum(1 for _ in reader)
    return outcome, frames


def _complete(outcome: RunOutcome, frames: int) -> None:
    loop = outcome.report["loop"]
    assert frames == loop["frames_sent"] + loop["frames_received"] > 0


def _rode_through(outcome: RunOutcome, frames: int, cycles: int = 250) -> dict[str, Any]:
    result, report = outcome
    assert result.stop_reason == "completed" and result.error is None
    assert report["loop"]["cycles"] == cycles
    _complete(outcome, frames)
    return dict(report["loop"])


def _stopped(outcome: RunOutcome, frames: int, within: int, *words: str) -> int:
    """A safe stop within ``within`` cycles of START naming ``words``; both currents zero within
    one cycle of it (no SYNC after the stop cycle, both drives off at 0 A). The stop cycle."""
    result, report = outcome
    assert result.stop_reason == "safety stop"
    stop = report["loop"]["stop_cycle"]
    assert START <= stop <= START + within
    message = str(result.error)
    assert "\n" not in message and f"at cycle {stop}" in message
    for w in words:
        assert w in message
    emulator = report["emulator"]
    assert emulator["syncs"] == stop + 1  # no SYNC after the stop: no cycle under current
    for d in emulator["drives"]:
        assert d["state"] != "ENABLED" and d["applied_current_a"] == 0.0
    _complete(outcome, frames)
    return int(stop)


def _not_used(outcome: RunOutcome, first: int, end: int) -> None:
    """No cycle in [first, end) counted as good feedback: the controller never acted on it."""
    series = outcome.result.series
    k = np.rint(series["t"] / 1e-3).astype(int)
    window = (k >= first) & (k < end)
    assert window.any() and not (series["feedback_ok"][window] > 0.5).any()


# --- the schema --------------------------------------------------------------------------------


def test_a_fault_entry_is_validated_like_any_config_key(cfg: Config) -> None:
    f = cfg.with_changes(faults=[{"kind": "encoder-glitch", "drive": "drive2", "start_s": 0.2}]).faults[0]
    assert f.kind == FaultKind.ENCODER_GLITCH and f.window(cfg.control.period_s) == (200, 201)
    bad = [
        ({"kind": "nope"}, "faults[0].kind: must be one of drop-feedback"),
        ({"kind": "reboot", "drive": "drive9"}, "faults[0].drive: no drive named 'drive9'"),
        ({"kind": "stall", "probability": 2}, "faults[0].probability: must be in (0, 1]"),
        ({"kind": "stall", "start_cycle": 3, "start_s": 0.1}, "faults[0].start_s: give start_cycle or"),
        ({"kind": "supply-sag", "voltage_v": 30}, "faults[0].voltage_v: must be below the supply"),
        ({"kind": "babble", "colour": 1}, "faults[0].colour: unknown key"),
        ({"kind": "flip-bit", "bit": 64}, "faults[0].bit: must be a payload bit 0..63"),
    ]
    for entry, text in bad:
        with pytest.raises(ConfigError) as info:
            cfg.with_changes(faults=[entry])
        assert text in str(info.value) and "\n" not in str(info.value)
        assert str(info.value).startswith(cfg.source)


def test_the_command_line_form_reads_values_as_yaml() -> None:
    assert parse_fault_arg("drop-feedback:duration_cycles=20,probability=0.5, drive=drive2") == {
        "kind": "drop-feedback",
        "duration_cycles": 20,
        "probability": 0.5,
        "drive": "drive2",
    }
    with pytest.raises(ValueError, match="is not key=value"):
        parse_fault_arg("stall:forever")


def test_a_bad_fault_option_is_one_line_naming_it(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["run", "--lockstep", "--fault", "encoder-glitch:counts=many"]) == cli.EXIT_ERROR
    assert capsys.readouterr().err.strip().splitlines() == [
        "dad-hil: error: --fault encoder-glitch:counts=many: faults[0].counts: must be an integer, got str 'many'"
    ]
    assert cli.main(["run", "--bus", "vcan0", "--fault", "stall"]) == cli.EXIT_ERROR
    assert "--fault needs the embedded emulator" in capsys.readouterr().err
    # emulate checks its faults before it opens any bus.
    assert cli.main(["emulate", "--bus", "vcan0", "--fault", "reboot:drive=drive3"]) == cli.EXIT_ERROR
    assert capsys.readouterr().err.strip().splitlines() == [
        "dad-hil: error: --fault reboot:drive=drive3: faults[0].drive: no drive named 'drive3' (drives: drive1, drive2)"
    ]


def test_the_encoder_bound_comes_from_the_rig(cfg: Config) -> None:
    # Default rig: ~27 rad/s at most (no-load speed + the fall under gravity) x 1 ms, plus the
    # 1° gap, at 4000 counts/rev: a few tens of counts, far below a glitch of hundreds.
    bound = load_step_bound_counts(cfg)
    assert 20 < bound < 60
    assert load_step_bound_counts(cfg, periods=10) > bound
    slower = cfg.with_changes(**{"rig.drive.supply_voltage_v": 6.0})
    assert load_step_bound_counts(slower) < bound


# --- one test per fault class ------------------------------------------------------------------


def test_a_single_dropped_frame_is_held_and_counted(cfg: Config, tmp_path: Path) -> None:
    loop = _rode_through(*_run(cfg, tmp_path, {"kind": "drop-feedback"}))
    assert loop["missed_feedback"] == {"drive1": 1, "drive2": 0}


def test_a_burst_of_dropped_frames_stops_within_the_stale_limit(cfg: Config, tmp_path: Path) -> None:
    limit = cfg.realtime.stale_feedback_cycles
    outcome, frames = _run(cfg, tmp_path, {"kind": "drop-feedback", "drive": "drive2", "duration_cycles": 50})
    assert _stopped(outcome, frames, limit - 1, "drive2 (node 2)", "no fresh feedback") == START + limit - 1


def test_a_single_dropped_setpoint_is_held_by_the_drive(cfg: Config, tmp_path: Path) -> None:
    outcome, frames = _run(cfg, tmp_path, {"kind": "drop-setpoint", "drive": "drive2"})
    loop = _rode_through(outcome, frames)
    assert sum(loop["missed_feedback"].values()) == 0
    assert outcome.report["emulator"]["faults_injected"] == 1


def test_a_burst_of_dropped_setpoints_trips_the_watchdog_and_stops_the_rig(
    cfg: Config, tmp_path: Path
) -> None:
    watchdog = round(cfg.firmware.watchdog_s / cfg.control.period_s)
    burst = {"kind": "drop-setpoint", "drive": "drive2", "duration_cycles": watchdog + 20}
    outcome, frames = _run(cfg, tmp_path, burst, cycles=START + watchdog + 50)
    assert _stopped(outcome, frames, watchdog, "drive2 (node 2) reported fault WATCHDOG") == START + watchdog


def _drive_counters(outcome: RunOutcome, index: int) -> dict[str, int]:
    return dict(outcome.report["emulator"]["drives"][index]["counters"])


def test_a_delayed_setpoint_arrives_late_and_is_replaced_by_the_next(cfg: Config, tmp_path: Path) -> None:
    clean, _ = _run(cfg, tmp_path)
    outcome, frames = _run(cfg, tmp_path, {"kind": "delay-setpoint", "drive": "drive2"})
    _rode_through(outcome, frames)
    late = [_drive_counters(clean, i)["late_setpoints"] for i in (0, 1)]
    assert [_drive_counters(outcome, i)["late_setpoints"] for i in (0, 1)] == [late[0], late[1] + 1]
    assert _drive_counters(outcome, 1)["stale_setpoints"] == 0


def test_duplicated_setpoints_are_taken_twice_harmlessly(cfg: Config, tmp_path: Path) -> None:
    clean, _ = _run(cfg, tmp_path)
    outcome, frames = _run(cfg, tmp_path, {"kind": "duplicate-setpoint", "duration_cycles": 20})
    _rode_through(outcome, frames)
    assert _drive_counters(outcome, 0)["setpoints"] == _drive_counters(clean, 0)["setpoints"] + 20
    np.testing.assert_array_equal(outcome.result.series["true_theta"], clean.result.series["true_theta"])


def test_reordered_setpoints_never_apply_the_older_value(cfg: Config, tmp_path: Path) -> None:
    clean, _ = _run(cfg, tmp_path)
    outcome, frames = _run(cfg, tmp_path, {"kind": "reorder-setpoint", "drive": "drive1"})
    _rode_through(outcome, frames)
    counters = _drive_counters(outcome, 0)
    assert counters["stale_setpoints"] == 1
    assert counters["late_setpoints"] == _drive_counters(clean, 0)["late_setpoints"]


def test_the_drive_ignores_a_setpoint_older_than_one_it_took_since_the_sync() -> None:
    """Frame by frame on the emulator: after cycle 1's setpoint, cycle 0's (reordered) is ignored;
    after a stalled controller's gap the wrapped cycle field is not mistaken for an older one."""
    from dad_hil.wire.protocol import Command, Protocol
    from firmware_model.emulator import Emulator

    cfg = load_config()
    proto = Protocol.from_config(cfg)
    with can.Bus(interface="virtual", channel="stale-setpoint-bus") as bus:
        emu = Emulator(cfg, bus, lockstep=True)
        drive = emu.drives[0]
        emu.handle(proto.command(1, Command.ENABLE), 0.0)
        emu.handle(proto.sync(0), 0.0)
        emu.handle(proto.setpoint(1, 0.25, 0), 0.0)
        emu.handle(proto.sync(1), 0.0)
        assert drive.applied_current_a == 0.25
        emu.handle(proto.setpoint(1, 0.5, 1), 0.0)
        emu.handle(proto.setpoint(1, 0.125, 0), 0.0)  # cycle 0's again, after cycle 1's
        emu.handle(proto.sync(2), 0.0)
        assert drive.applied_current_a == 0.5
        assert drive.counters.stale_setpoints == 1
        emu.handle(proto.sync(11), 0.0)  # nine slots skipped: the next setpoint's cycle is 11
        emu.handle(
            proto.setpoint(1, 0.75, 11), 0.0
        )  # (1 - 11) mod 16 = 6: "older" if judged by the field alone
        emu.handle(proto.sync(12), 0.0)
        assert drive.applied_current_a == 0.75
        assert drive.counters.stale_setpoints == 1


def test_random_drops_are_deterministic_in_lockstep(cfg: Config, tmp_path: Path) -> None:
    fault = {"kind": "drop-feedback", "duration_cycles": 100, "probability": 0.05, "seed": 7}
    first = _rode_through(*_run(cfg, tmp_path, fault))
    second = _rode_through(*_run(cfg, tmp_path, fault))
    assert first["missed_feedback"] == second["missed_feedback"]
    assert 0 < first["missed_feedback"]["drive1"] < 20


def test_a_late_frame_is_counted_stale_and_never_used(cfg: Config, tmp_path: Path) -> None:
    outcome, frames = _run(cfg, tmp_path, {"kind": "delay-feedback"})
    loop = _rode_through(outcome, frames)
    assert loop["stale_feedback"] == 1 and loop["missed_feedback"]["drive1"] == 1
    _not_used(outcome, START, START + 1)


def test_two_swapped_cycles_ride_through_the_old_frame_stale(cfg: Config, tmp_path: Path) -> None:
    # START's frame goes out after START+1's own: START missed, the late one stale, never used.
    outcome, frames = _run(cfg, tmp_path, {"kind": "reorder-feedback", "drive": "drive2"})
    loop = _rode_through(outcome, frames)
    assert loop["stale_feedback"] == 1 and loop["missed_feedback"] == {"drive1": 0, "drive2": 1}
    _not_used(outcome, START, START + 1)


# A corrupted sender: which bit flips decides what the controller can see (bits as the DBC's:
# load 0-15, motor 16-39, current 40-55, cycle 56-59, state 60-63; drive1 is ENABLED = 1).
FLIPS = [
    (14, "implausible_feedback"),  # a load jump of 16384 counts: beyond the rig's reach
    (57, "stale_feedback"),  # the cycle field no longer this cycle's
    (62, "malformed_frames"),  # the state field undefined
    (2, None),  # a load error of 4 counts: plausible, used, cannot be told apart
    (30, "implausible_feedback"),  # a motor jump of 16384 counts: beyond the motor bound
    (20, None),  # a motor error of 16 counts: within the motor bound, used
    (54, None),  # the current's high bits: within the signal range, used
]


@pytest.mark.parametrize(("bit", "counter"), FLIPS)
def test_a_flipped_bit_is_counted_or_passes_within_bounds(
    cfg: Config, tmp_path: Path, bit: int, counter: str | None
) -> None:
    outcome, frames = _run(cfg, tmp_path, {"kind": "flip-bit", "bit": bit})
    loop = _rode_through(outcome, frames)
    counted = {c: loop[c] for c in ("implausible_feedback", "stale_feedback", "malformed_frames")}
    assert counted == {c: int(c == counter) for c in counted}
    assert loop["missed_feedback"]["drive1"] == (counter is not None)
    if counter:
        _not_used(outcome, START, START + 1)
    assert np.nanmax(np.abs(np.diff(outcome.result.series["load_counts"]))) < load_step_bound_counts(cfg)


def test_a_flipped_state_bit_that_reads_disabled_stops_the_rig(cfg: Config, tmp_path: Path) -> None:
    # ENABLED (1) with bit 60 flipped reads DISABLED, a defined state: the controller stops.
    outcome, frames = _run(cfg, tmp_path, {"kind": "flip-bit", "bit": 60})
    _stopped(outcome, frames, 0, "drive1 (node 1) left ENABLED (state DISABLED)")


def test_a_random_flipped_bit_is_deterministic_in_lockstep(cfg: Config, tmp_path: Path) -> None:
    fault = {"kind": "flip-bit", "seed": 3, "duration_cycles": 5}
    first = _rode_through(*_run(cfg, tmp_path, fault))
    second = _rode_through(*_run(cfg, tmp_path, fault))
    keys = ("implausible_feedback", "stale_feedback", "malformed_frames", "missed_feedback")
    assert [first[c] for c in keys] == [second[c] for c in keys]


def test_duplicated_frames_are_counted(cfg: Config, tmp_path: Path) -> None:
    loop = _rode_through(*_run(cfg, tmp_path, {"kind": "duplicate-feedback", "duration_cycles": 10}))
    assert loop["duplicate_feedback"] == 10 and loop["missed_feedback"]["drive1"] == 0


@pytest.mark.parametrize("mode", ["dlc", "value"])
def test_a_corrupted_frame_is_malformed_and_never_acted_on(cfg: Config, tmp_path: Path, mode: str) -> None:
    outcome, frames = _run(cfg, tmp_path, {"kind": "corrupt-feedback", "mode": mode})
    loop = _rode_through(outcome, frames)
    assert loop["malformed_frames"] == 1
    _not_used(outcome, START, START + 1)


def test_frozen_feedback_stops_within_the_stale_limit(cfg: Config, tmp_path: Path) -> None:
    limit = cfg.realtime.stale_feedback_cycles
    outcome, frames = _run(cfg, tmp_path, {"kind": "frozen-feedback", "duration_cycles": 200})
    # The first frozen frame is still this cycle's; the counter stands still from the next one.
    _stopped(outcome, frames, limit, "drive1 (node 1)", "no fresh feedback")
    assert outcome.report["loop"]["stale_feedback"] == limit


def test_a_transient_encoder_glitch_is_rejected_as_implausible(cfg: Config, tmp_path: Path) -> None:
    outcome, frames = _run(cfg, tmp_path, {"kind": "encoder-glitch", "counts": 300})
    loop = _rode_through(outcome, frames)
    assert loop["implausible_feedback"] == 1
    _not_used(outcome, START, START + 1)
    assert np.nanmax(np.abs(np.diff(outcome.result.series["load_counts"]))) < load_step_bound_counts(cfg)


def test_an_encoder_offset_that_stays_stops_the_rig(cfg: Config, tmp_path: Path) -> None:
    limit = cfg.realtime.stale_feedback_cycles
    outcome, frames = _run(cfg, tmp_path, {"kind": "encoder-glitch", "counts": -800, "duration_cycles": 200})
    stop = _stopped(outcome, frames, limit - 1, "implausible load encoder", "drive1 (node 1)")
    _not_used(outcome, START, stop)


def test_the_motor_bound_comes_from_the_rig(cfg: Config) -> None:
    # Default rig: N x the load's ~27 rad/s plus the bare rotor's gain in one period at the
    # current limit, x 1 ms, plus the gap at the motor (66°): ~3 rad, at 4096 counts/rev.
    bound = motor_step_bound_counts(cfg)
    assert 1500 < bound < 2500
    assert motor_step_bound_counts(cfg, periods=10) > bound
    heavier_rotor = cfg.with_changes(**{"rig.motor.rotor_inertia_kgm2": 1e-4})
    assert motor_step_bound_counts(heavier_rotor) < bound


def test_a_motor_encoder_glitch_is_rejected_as_implausible(cfg: Config, tmp_path: Path) -> None:
    # The fused estimator takes the load angle from the motor encoders: a motor glitch would
    # be acted on as surely as a load one.
    glitch = {"kind": "encoder-glitch", "encoder": "motor", "counts": 20_000, "drive": "drive2"}
    outcome, frames = _run(cfg, tmp_path, glitch)
    loop = _rode_through(outcome, frames)
    assert loop["implausible_feedback"] == 1
    assert loop["missed_feedback"] == {"drive1": 0, "drive2": 1}
    _not_used(outcome, START, START + 1)
    assert np.nanmax(np.abs(np.diff(outcome.result.series["motor2_counts"]))) < motor_step_bound_counts(cfg)


def test_a_motor_encoder_offset_that_stays_stops_the_rig(cfg: Config, tmp_path: Path) -> None:
    limit = cfg.realtime.stale_feedback_cycles
    glitch = {"kind": "encoder-glitch", "encoder": "motor", "counts": -30_000, "duration_cycles": 200}
    outcome, frames = _run(cfg, tmp_path, glitch)
    stop = _stopped(outcome, frames, limit - 1, "implausible motor encoder", "drive1 (node 1)")
    _not_used(outcome, START, stop)


def test_the_order_of_the_drives_within_a_cycle_changes_nothing(cfg: Config, tmp_path: Path) -> None:
    # The bus arbitrates by id: the order of the two FEEDBACK frames of one cycle is not the
    # drives' choice, and the controller takes a cycle's feedback by node. Bit for bit the same.
    clean, _ = _run(cfg, tmp_path)
    swapped, frames = _run(cfg, tmp_path, {"kind": "reorder-drives", "duration_cycles": 100})
    _rode_through(swapped, frames)
    assert swapped.report["emulator"]["faults_injected"] == 100
    for key in ("i1_cmd", "i2_cmd", "load_counts", "true_theta"):
        np.testing.assert_array_equal(swapped.result.series[key], clean.result.series[key])


def test_a_drive_that_goes_bus_off_zeroes_itself_and_the_rig_stops(cfg: Config, tmp_path: Path) -> None:
    limit = cfg.realtime.stale_feedback_cycles
    outcome, frames = _run(cfg, tmp_path, {"kind": "bus-off", "drive": "drive2", "recover": False})
    _stopped(outcome, frames, limit - 1, "no fresh feedback from drive2 (node 2)")
    drive2 = outcome.report["emulator"]["drives"][1]
    assert drive2["state"] == "FAULT" and drive2["fault"] == "BUS_OFF"
    # It heard nothing after going off: neither the zero setpoints nor the DISABLE of the stop.
    assert outcome.report["emulator"]["drives"][0]["state"] == "DISABLED"


def test_a_drive_that_rejoins_after_bus_off_reports_it(cfg: Config, tmp_path: Path) -> None:
    outcome, frames = _run(cfg, tmp_path, {"kind": "bus-off", "drive": "drive2", "duration_cycles": 3})
    # Off for 3 cycles (held), back at START + 3 in FAULT: its FEEDBACK says so.
    stop = _stopped(outcome, frames, 3, "drive2 (node 2)", "BUS_OFF")
    assert stop == START + 3


def test_overcurrent_trips_the_drive_and_stops_the_rig(cfg: Config, tmp_path: Path) -> None:
    from firmware_model.faults import OVERCURRENT_SAMPLES

    outcome, frames = _run(cfg, tmp_path, {"kind": "overcurrent", "drive": "drive2", "duration_cycles": 50})
    _stopped(outcome, frames, OVERCURRENT_SAMPLES - 1, "drive2 (node 2) reported fault OVERCURRENT")


def test_a_supply_sag_below_threshold_trips_undervoltage(cfg: Config, tmp_path: Path) -> None:
    outcome, frames = _run(cfg, tmp_path, {"kind": "supply-sag", "voltage_v": 12.0, "duration_cycles": 50})
    _stopped(outcome, frames, 0, "reported fault UNDERVOLTAGE")
    assert [d["fault"] for d in outcome.report["emulator"]["drives"]] == ["UNDERVOLTAGE"] * 2


def test_a_mild_sag_only_lowers_the_voltage_limit(cfg: Config, tmp_path: Path) -> None:
    _rode_through(*_run(cfg, tmp_path, {"kind": "supply-sag", "voltage_v": 20.0, "duration_cycles": 50}))


def test_a_drive_that_reboots_mid_run_stops_the_rig(cfg: Config, tmp_path: Path) -> None:
    outcome, frames = _run(cfg, tmp_path, {"kind": "reboot", "drive": "drive2"})
    _stopped(outcome, frames, 0, "drive2 (node 2) left ENABLED (state DISABLED)")


def test_a_short_stall_is_ridden_through(cfg: Config, tmp_path: Path) -> None:
    limit = cfg.realtime.stale_feedback_cycles
    loop = _rode_through(*_run(cfg, tmp_path, {"kind": "stall", "duration_cycles": limit - 1}))
    assert loop["missed_feedback"] == {"drive1": limit - 1, "drive2": limit - 1}


def test_a_long_stall_stops_the_rig_and_the_drives_still_obey(cfg: Config, tmp_path: Path) -> None:
    limit = cfg.realtime.stale_feedback_cycles
    outcome, frames = _run(cfg, tmp_path, {"kind": "stall", "duration_cycles": 100})
    _stopped(outcome, frames, limit - 1, "no fresh feedback")


def test_a_babbling_node_is_counted_and_ignored(cfg: Config, tmp_path: Path) -> None:
    loop = _rode_through(*_run(cfg, tmp_path, {"kind": "babble", "frames": 5, "duration_cycles": 20}))
    assert loop["foreign_frames"] == 100 and sum(loop["missed_feedback"].values()) == 0


def test_error_frames_are_counted_and_never_decoded(cfg: Config, tmp_path: Path) -> None:
    loop = _rode_through(*_run(cfg, tmp_path, {"kind": "error-frames", "frames": 3, "duration_cycles": 20}))
    assert loop["error_frames"] == 60 and loop["malformed_frames"] == 0


def test_no_fault_configured_means_no_injector(cfg: Config, tmp_path: Path) -> None:
    outcome, frames = _run(cfg, tmp_path)
    loop = _rode_through(outcome, frames)
    assert outcome.report["emulator"]["faults_injected"] == 0
    assert loop["implausible_feedback"] == loop["duplicate_feedback"] == 0
    assert sum(loop["missed_feedback"].values()) == 0


# --- the matrix ----------------------------------------------------------------------------------


@pytest.mark.parametrize("allocation", ["single", "dad-constant"])
def test_the_fault_matrix_has_no_unsafe_row(cfg: Config, allocation: str) -> None:
    matrix = run_fault_matrix(cfg, allocation=allocation)
    assert [(r.name, r.problems) for r in matrix.unsafe] == []
    rows = {r.name: r for r in matrix.rows}
    assert not rows["none"].detected and rows["drop 1 frame"].detect_cycles == 0
    assert all(r.recording_complete for r in matrix.rows)
    assert all(r.max_current_a <= cfg.rig.drive.current_limit_a for r in matrix.rows)
    for r in matrix.rows:
        if r.expected.startswith("stop"):
            assert r.zero_cycles is not None and r.detect_cycles is not None
            assert r.zero_cycles == r.detect_cycles + 1  # zero within one cycle of the stop


def test_the_faults_command_prints_json_and_exits_zero(
    cfg: Config, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["faults", "--json", "--allocation", "single"]) == 0
    (matrix,) = json.loads(capsys.readouterr().out)
    assert matrix["allocation"] == "single" and all(r["safe"] for r in matrix["rows"])
    native = {k.value for k in FaultKind if k not in CIA402_FAULT_KINDS}  # the matrix is native
    assert {r["kind"] for r in matrix["rows"]} >= native
    assert FAULT_CYCLE > 0
