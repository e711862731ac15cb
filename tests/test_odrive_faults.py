"""Faults injected into the emulated ODrive axes (``profile: odrive``) and the controller's reactions.

Real lockstep runs over python-can virtual buses against the embedded ODrive rig (no mocks, no
timing assertions): the fault matrix of ``config/odrive.yaml`` has no unsafe row for either
allocation, a random fault is the same on every run, the axis watchdog trips on the rig's clock
when the torques stop reaching an axis, and the kinds an ODrive axis cannot carry out are refused
in one line naming the kind and the profile.
"""

from __future__ import annotations

import numpy as np
import pytest

from dad_hil.config import Config, ConfigError, load_config, shipped_file
from dad_hil.fault_spec import ODRIVE_FAULT_KINDS, FaultKind
from tests.fault_runs import (
    assert_a_random_fault_is_the_same_on_every_run,
    assert_a_safe_fault_matrix,
    faults_json,
    run_with_faults,
)

ODRIVE_YAML = shipped_file("odrive.yaml")


@pytest.fixture(scope="module")
def odrive_cfg() -> Config:
    return load_config(ODRIVE_YAML)


@pytest.mark.parametrize("allocation", ["single", "dad-constant"])
def test_the_odrive_fault_matrix_has_no_unsafe_row(odrive_cfg: Config, allocation: str) -> None:
    rows = assert_a_safe_fault_matrix(odrive_cfg, allocation, ODRIVE_FAULT_KINDS, "drop 1 estimate")
    # The axis's own protections are named with the axis and its errors.
    assert "WATCHDOG_TIMER_EXPIRED" in rows["drop torque burst (watchdog)"].reaction
    assert "CURRENT_LIMIT_VIOLATION" in rows["overcurrent"].reaction
    assert "SYSTEM_LEVEL" in rows["supply sag (DC bus)"].reaction
    assert "heartbeat: IDLE" in rows["reboot"].reaction
    assert "sent no heartbeat" in rows["heartbeat silent"].reaction
    assert "malformed frames 1" in rows["corrupt value (NaN)"].reaction  # a NaN is never a count


def test_a_random_fault_is_the_same_on_every_run(odrive_cfg: Config) -> None:
    assert_a_random_fault_is_the_same_on_every_run(odrive_cfg)


def test_the_axis_watchdog_trips_on_the_rig_clock_when_torques_stop_arriving(odrive_cfg: Config) -> None:
    watchdog = round(odrive_cfg.firmware.watchdog_s / odrive_cfg.control.period_s)
    start = 150  # the trip then falls between two heartbeats: the axis zeroes before the controller knows
    fault = {"kind": "drop-setpoint", "drive": "drive2", "duration_cycles": 250, "start_cycle": start}
    out = run_with_faults(odrive_cfg, 500, fault)
    assert out.result.stop_reason == "safety stop"
    assert "drive2 (ODrive node 1)" in str(out.result.error)
    assert "WATCHDOG_TIMER_EXPIRED" in str(out.result.error) and "\n" not in str(out.result.error)
    axes = out.report["emulator"]
    assert axes["drive2"]["watchdog_trips"] == 1 and axes["drive1"]["watchdog_trips"] == 0
    assert axes["drive2"]["axis_error"] == "WATCHDOG_TIMER_EXPIRED"
    # The last frame drive2 heard was cycle start - 1's torque: it trips at latch start + W and
    # applies nothing from then on (in plant truth its current is gone while the law still
    # commands one); its next Heartbeat stops the run.
    trip = start + watchdog
    stop = out.report["loop"]["stop_cycle"]
    assert trip < stop <= trip + round(odrive_cfg.firmware.heartbeat_s / odrive_cfg.control.period_s)
    series = out.result.series
    assert abs(series["true_i2"][trip - 1]) > 1e-3 and abs(series["i2_cmd"][stop - 1]) > 1e-3
    assert np.all(np.abs(series["true_i2"][trip + 2 : stop]) < 1e-6)
    for axis in ("drive1", "drive2"):
        assert axes[axis]["state"] == "IDLE" and axes[axis]["applied_current_a"] == 0.0


@pytest.mark.parametrize(
    "kind",
    sorted(k.value for k in FaultKind if k not in ODRIVE_FAULT_KINDS),
)
def test_kinds_an_odrive_axis_has_not_are_refused_in_one_line(odrive_cfg: Config, kind: str) -> None:
    with pytest.raises(ConfigError) as err:
        odrive_cfg.with_changes(faults=[{"kind": kind}])
    message = str(err.value)
    assert f"faults[0].kind: profile odrive does not inject {kind}" in message and "\n" not in message


def test_a_load_glitch_without_a_load_encoder_is_refused(odrive_cfg: Config) -> None:
    with pytest.raises(ConfigError, match=r"faults\[0\]\.encoder: profile odrive without a load encoder"):
        odrive_cfg.with_changes(**{"load_encoder.profile": "none"}, faults=[{"kind": "encoder-glitch"}])


def test_faults_json_for_the_odrive_config_exits_zero(capsys: pytest.CaptureFixture[str]) -> None:
    faults_json(str(ODRIVE_YAML), capsys)
