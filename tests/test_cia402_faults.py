"""Faults injected into the emulated CiA 402 drives (``profile: cia402``) and the controller's reactions.

Real lockstep runs over python-can virtual buses against the embedded CiA 402 rig (canopen's
real LocalNodes, no mocks, no timing assertions): the fault matrix of ``config/cia402.yaml`` has
no unsafe row for either allocation, a random fault is the same on every run, the drive's own
RPDO deadline trips it with EMCY 0x8250 when setpoints stop arriving, its protections send their
EMCY, a reboot is seen by its boot-up message, and the kinds a CiA 402 drive cannot carry out are
refused in one line naming the kind and the profile.
"""

from __future__ import annotations

import pytest

from dad_hil.config import Config, ConfigError, load_config, shipped_file
from dad_hil.fault_spec import CIA402_FAULT_KINDS, FaultKind
from dad_hil.loop.fault_matrix import FAULT_CYCLE
from tests.fault_runs import (
    assert_a_random_fault_is_the_same_on_every_run,
    assert_a_safe_fault_matrix,
    faults_json,
    run_with_faults,
)

CIA402_YAML = shipped_file("cia402.yaml")


@pytest.fixture(scope="module")
def cia402_yaml_cfg() -> Config:
    return load_config(CIA402_YAML)


@pytest.mark.parametrize("allocation", ["single", "dad-constant"])
def test_the_cia402_fault_matrix_has_no_unsafe_row(cia402_yaml_cfg: Config, allocation: str) -> None:
    rows = assert_a_safe_fault_matrix(cia402_yaml_cfg, allocation, CIA402_FAULT_KINDS, "drop 1 TPDO")
    # The drives' own reactions are named with the drive and the EMCY code.
    assert "drive1 (node 1) sent EMCY 0x8250 (RPDO timeout)" in rows["drop RPDO burst (deadline)"].reaction
    assert "EMCY 0x2310 (continuous over-current)" in rows["overcurrent"].reaction
    assert "EMCY 0x3220 (DC link under-voltage)" in rows["supply sag"].reaction
    assert "left NMT OPERATIONAL (heartbeat: boot-up)" in rows["reboot"].reaction
    assert "sent no heartbeat" in rows["heartbeat silent"].reaction
    assert "reported an unknown state (statusword 0x" in rows["corrupt statusword"].reaction
    assert "duplicate feedback 20" in rows["duplicate TPDO"].reaction
    assert "malformed frames 1" in rows["corrupt dlc"].reaction
    assert "implausible feedback 1" in rows["flip bit (position)"].reaction


def test_a_random_fault_is_the_same_on_every_run(cia402_yaml_cfg: Config) -> None:
    assert_a_random_fault_is_the_same_on_every_run(cia402_yaml_cfg)


def test_the_drive_trips_on_its_rpdo_deadline_when_setpoints_stop_arriving(cia402_yaml_cfg: Config) -> None:
    cfg = cia402_yaml_cfg
    deadline = round(cfg.firmware.watchdog_s / cfg.control.period_s)
    fault = {"kind": "drop-setpoint", "drive": "drive2", "duration_cycles": 250}
    out = run_with_faults(cfg, 500, fault)
    assert out.result.stop_reason == "safety stop"
    error = str(out.result.error)
    assert error.startswith("drive2 (node 2) sent EMCY 0x8250 (RPDO timeout)") and "\n" not in error
    # The last RPDO drive2 heard was cycle FAULT_CYCLE - 1's; its deadline passes 100 ms later.
    assert out.report["loop"]["stop_cycle"] == FAULT_CYCLE + deadline + 1
    emu = out.report["emulator"]
    assert emu["drive2"]["error_code"] == 0x8250 and emu["drive1"]["error_code"] == 0
    for d in ("drive1", "drive2"):
        assert emu[d]["state"] != "OPERATION ENABLED" and emu[d]["applied_current_a"] == 0.0
    # Until the trip drive2 held its last target torque: in plant truth its current stayed on.
    series = out.result.series
    assert abs(series["true_i2"][FAULT_CYCLE + deadline - 1]) > 1e-3


def test_an_overcurrent_trips_the_drive_with_its_emcy_and_zero_current(cia402_yaml_cfg: Config) -> None:
    out = run_with_faults(
        cia402_yaml_cfg, 300, {"kind": "overcurrent", "drive": "drive2", "duration_cycles": 50}
    )
    assert str(out.result.error).startswith("drive2 (node 2) sent EMCY 0x2310 (continuous over-current)")
    emu = out.report["emulator"]
    assert emu["drive2"]["state"] == "FAULT" and emu["drive2"]["error_code"] == 0x2310
    assert emu["drive2"]["applied_current_a"] == 0.0


@pytest.mark.parametrize("kind", sorted(k.value for k in FaultKind if k not in CIA402_FAULT_KINDS))
def test_kinds_a_cia402_drive_has_not_are_refused_in_one_line(cia402_yaml_cfg: Config, kind: str) -> None:
    with pytest.raises(ConfigError) as err:
        cia402_yaml_cfg.with_changes(faults=[{"kind": kind}])
    message = str(err.value)
    assert f"faults[0].kind: profile cia402 does not inject {kind}" in message and "\n" not in message


def test_faults_json_for_the_cia402_config_exits_zero(capsys: pytest.CaptureFixture[str]) -> None:
    matrix = faults_json(str(CIA402_YAML), capsys)
    assert {r["kind"] for r in matrix["rows"]} - {"none"} == {k.value for k in CIA402_FAULT_KINDS}
