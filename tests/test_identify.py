"""``dad-hil identify``: commissioning experiments over the bus against the embedded emulator, in lockstep.

The emulator runs a rig that differs from the default (backlash 0.6°, Coulomb friction ×2, mass
0.4 kg, hanging). The controller side only sees the bus; each estimate is checked against the
emulator's true parameter (the config it simulates), the written config against ``check-config``
and ``compare``, and a pendulum that swings out of the window against the one safe stop.
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from dad_hil.config import Config, ConfigError, load_config
from dad_hil.config_layers import load_layers
from dad_hil.control import law
from dad_hil.errors import DadHilError, SafetyStop
from dad_hil.identify.experiments import VELOCITY_FILTER_HZ, Experiment, backlash_plan, check_servo
from dad_hil.identify.session import identify, parse_tests, rig_runner
from dad_hil.loop.run import run_rig
from dad_hil.sim.studies import compare
from firmware_model.embedded import EmbeddedEmulator  # the emulated rig (a test may use it)

TEST_RIG = {
    "rig": {
        "pendulum": {"configuration": "hanging", "initial_angle_rad": 0.0, "mass_kg": 0.4},
        "gear": {"backlash_deg": 0.6},
        "motor": {"coulomb_friction_nm": 0.6e-3},
    }
}


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "dad_hil", *args], capture_output=True, text=True, timeout=900
    )


@pytest.fixture(scope="module")
def rig_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rig") / "rig.yaml"
    path.write_text(yaml.safe_dump(TEST_RIG), encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def truth(rig_file: Path) -> Config:
    """The emulator's rig: the config it simulates."""
    return load_layers([str(rig_file)], ()).config


@pytest.fixture(scope="module")
def identified(tmp_path_factory: pytest.TempPathFactory, rig_file: Path) -> tuple[dict[str, Any], Path, Path]:
    out = tmp_path_factory.mktemp("identify")
    new = out.parent / "identified.yaml"
    res = _cli(
        "identify",
        "--lockstep",
        "--config",
        str(rig_file),
        "--json",
        "--out",
        str(out),
        "--write-config",
        str(new),
    )
    assert res.returncode == 0, res.stderr
    assert "wrote 11 files" in res.stderr
    return json.loads(res.stdout), out, new


def _within(estimate: dict[str, Any], true: float, rel: float = 0.05, floor: float = 0.0) -> None:
    err = abs(estimate["value"] - true)
    assert err <= max(rel * abs(true), floor), f"{estimate} vs truth {true:g}"
    assert math.isfinite(estimate["sigma"]) and estimate["sigma"] >= 0


def test_backlash_of_each_mesh_within_5_percent_or_one_load_count(identified, truth: Config) -> None:  # type: ignore[no-untyped-def]
    est = identified[0]["estimates"]["backlash"]
    one_count_deg = 360.0 / truth.rig.sensors.load_encoder_cpr
    for key in ("mesh1_backlash_deg", "mesh2_backlash_deg", "backlash_deg"):
        _within(est[key], truth.rig.gear.backlash_deg, floor=one_count_deg)
    assert "quantisation" in est["mesh1_backlash_deg"]["note"]


def test_friction_of_each_motor_and_the_load_within_5_percent(identified, truth: Config) -> None:  # type: ignore[no-untyped-def]
    est = identified[0]["estimates"]["friction"]
    mot, pend = truth.rig.motor, truth.rig.pendulum
    for m in (1, 2):
        _within(est[f"motor{m}_coulomb_friction_nm"], mot.coulomb_friction_nm)
        _within(est[f"motor{m}_viscous_friction_nms"], mot.viscous_friction_nms)
    _within(est["load_viscous_friction_nms"], pend.viscous_friction_nms)
    # The emulated load has no Coulomb friction: the estimate is small against the motors' (at the load).
    assert (
        abs(est["load_coulomb_friction_nm"]["value"]) < 0.05 * truth.rig.gear.ratio * mot.coulomb_friction_nm
    )


def test_gravity_and_inertia_within_5_percent(identified, truth: Config) -> None:  # type: ignore[no-untyped-def]
    est = identified[0]["estimates"]
    pend = truth.rig.pendulum
    _within(est["gravity"]["mgl_nm"], pend.mass_kg * 9.80665 * pend.com_distance_m)
    _within(est["gravity"]["mass_kg"], pend.mass_kg)
    _within(est["inertia"]["inertia_kgm2"], pend.inertia_kgm2)
    _within(est["inertia"]["mass_kg"], pend.mass_kg)
    _within(est["inertia"]["length_m"], pend.length_m)


def test_rig_seconds_are_reported_per_experiment(identified) -> None:  # type: ignore[no-untyped-def]
    secs = identified[0]["rig_seconds"]
    assert set(secs) == {"backlash-motor1", "backlash-motor2", "sweep-motor1", "sweep-motor2", "swing"}
    assert all(0 < v <= load_config().identify.max_time_s for v in secs.values())


def test_raw_data_has_units_in_the_columns_and_one_figure_per_test(identified) -> None:  # type: ignore[no-untyped-def]
    _, out, _ = identified
    with (out / "identify.backlash-motor1.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert {"t_s", "load_counts", "load_rad", "motor1_over_ratio_rad", "i1_meas_a", "i2_cmd_a"} <= set(
        rows[0]
    )
    assert len(rows) > 10_000
    assert max(abs(float(r["i2_cmd_a"])) for r in rows) == 0.0  # the other motor stays unpowered
    for test in ("backlash", "friction", "gravity", "inertia"):
        assert (out / f"identify.{test}.png").stat().st_size > 10_000


def test_written_config_passes_check_config_and_holds_the_estimates(identified) -> None:  # type: ignore[no-untyped-def]
    summary, _, new = identified
    res = _cli("check-config", str(new))
    assert res.returncode == 0, res.stderr
    cfg = load_config(new)
    assert cfg.rig.gear.backlash_deg == pytest.approx(
        summary["estimates"]["backlash"]["backlash_deg"]["value"]
    )
    assert cfg.rig.pendulum.mass_kg == pytest.approx(summary["estimates"]["inertia"]["mass_kg"]["value"])


def test_compare_with_the_written_config_settles_as_the_emulated_rig(identified, truth: Config) -> None:  # type: ignore[no-untyped-def]
    new = load_config(identified[2])
    runs = [compare(cfg, ["regulation"], 8.0).scenarios["regulation"].runs for cfg in (truth, new)]
    for alloc, run in runs[0].items():
        true_s = run.metrics["truth"]["settling_time_2pct_s"]
        got_s = runs[1][alloc].metrics["truth"]["settling_time_2pct_s"]
        assert true_s is not None and got_s is not None
        assert abs(got_s - true_s) <= 0.05 * true_s, (alloc, got_s, true_s)


def _swinging(window: float = 0.1) -> Config:
    """The test rig with the pendulum swinging (not at rest) and a narrow window."""
    cfg = load_layers([], ()).config.with_changes(
        **{
            "rig.pendulum.configuration": "hanging",
            "rig.pendulum.initial_angle_rad": 0.0,
            "rig.pendulum.initial_velocity_rad_s": 1.0,
            "identify.window_rad": window,
            "identify.sweep_amplitude_rad": 0.05,
            "identify.swing_angle_rad": 0.05,
        }
    )
    return cfg


def test_leaving_the_window_is_a_safe_stop_with_both_currents_zero() -> None:
    cfg = _swinging()
    plan = backlash_plan(cfg, 0)
    outcome = run_rig(cfg, lockstep=True, duration=plan.duration_s, step=Experiment(cfg, plan))
    res = outcome.result
    assert isinstance(res.error, SafetyStop) and "identify.window_rad" in str(res.error)
    assert res.stop_reason == "safety stop"
    assert res.series["t"][-1] < plan.duration_s / 2
    assert res.shutdown is not None and set(res.shutdown) == {"drive1", "drive2"}
    # In truth the pendulum really left the window (the controller saw it on the load encoder).
    assert abs(res.series["true_theta"][-1]) > 0.09
    assert res.shutdown == {"drive1": "zeroed and disabled", "drive2": "zeroed and disabled"}


def test_leaving_the_window_is_one_error_line_on_the_command_line(tmp_path: Path) -> None:
    overlay = tmp_path / "swinging.yaml"
    raw = {
        "rig": {
            "pendulum": {"configuration": "hanging", "initial_angle_rad": 0.0, "initial_velocity_rad_s": 1.0}
        },
        "identify": {"window_rad": 0.1, "sweep_amplitude_rad": 0.05, "swing_angle_rad": 0.05},
    }
    overlay.write_text(yaml.safe_dump(raw), encoding="utf-8")
    res = _cli(
        "identify",
        "--lockstep",
        "--config",
        str(overlay),
        "--tests",
        "backlash",
        "--out",
        str(tmp_path / "o"),
    )
    assert res.returncode == 1
    errors = [line for line in res.stderr.splitlines() if line.startswith("dad-hil: error:")]
    assert (
        len(errors) == 1 and "left its angle window" in errors[0] and "both currents set to zero" in errors[0]
    )
    assert "Traceback" not in res.stderr


def test_an_inverted_pendulum_is_refused_in_one_line(tmp_path: Path) -> None:
    res = _cli("identify", "--lockstep", "--out", str(tmp_path / "o"))
    assert res.returncode == 1
    assert (
        res.stderr.strip().splitlines()[-1].startswith("dad-hil: error: identify: rig.pendulum.configuration")
    )


def test_a_period_too_slow_for_the_servo_is_refused_before_any_run(rig_file: Path, tmp_path: Path) -> None:
    """At 200 Hz the servo's stiffness (bounded by the one-period delay, ∝ 1/T²) leaves the motor
    behind its target by more than it can travel past the flank: the backlash run would find no
    encoder edge. That is refused up front, naming the period and what would do."""
    res = _cli(
        "identify",
        "--lockstep",
        "--config",
        str(rig_file),
        "--set",
        "control.period_s=0.005",
        "--tests",
        "backlash",
        "--out",
        str(tmp_path / "o"),
    )
    assert res.returncode == 1 and "Traceback" not in res.stderr
    errors = [line for line in res.stderr.splitlines() if line.startswith("dad-hil: error:")]
    assert len(errors) == 1 and "control.period_s = 0.005 s is too slow" in errors[0], res.stderr
    assert "use a period below" in errors[0]
    assert "rig time" not in res.stderr  # no experiment ran
    cfg = load_layers([str(rig_file)], ()).config
    check_servo(cfg)  # the shipped 1 kHz passes; so does the VM test's 500 Hz
    check_servo(cfg.with_changes(**{"control.period_s": 0.002}))
    substep = cfg.rig.substep_s  # a period must hold whole physics substeps
    # The hints are right: the period named passes; on the default rig (whose following motor
    # still fits its gap at 200 Hz) the longer travel named passes too.
    lines = []
    for rig in (cfg, load_layers([], ()).config):
        with pytest.raises(ConfigError, match=r"use a period below") as err:
            check_servo(rig.with_changes(**{"control.period_s": 0.005}))
        lines.append(err.value.args[0])
        fastest = float(lines[-1].split("use a period below ")[1].split(" s")[0])
        check_servo(rig.with_changes(**{"control.period_s": substep * math.floor(0.98 * fastest / substep)}))
    # The test rig's following motor would leave its gap too: a longer travel would not help.
    assert "backlash_travel_rad above" not in lines[0]
    line = lines[1]
    assert "identify.backlash_travel_rad above" in line
    travel = float(line.split("above ")[1].split(" rad")[0])
    check_servo(rig.with_changes(**{"control.period_s": 0.005, "identify.backlash_travel_rad": travel}))


def test_a_swinging_load_is_refused_not_read_as_backlash(tmp_path: Path) -> None:
    """A hanging pendulum started at 0.1 rad swings: read as a hysteresis loop it gave 0.40° for
    a 1° gap. The settle phase (no current) sees the load move and stops in one line."""
    overlay = tmp_path / "swinging.yaml"
    overlay.write_text(
        yaml.safe_dump({"rig": {"pendulum": {"configuration": "hanging", "initial_angle_rad": 0.1}}}),
        encoding="utf-8",
    )
    res = _cli(
        "identify",
        "--lockstep",
        "--config",
        str(overlay),
        "--tests",
        "backlash",
        "--out",
        str(tmp_path / "o"),
    )
    assert res.returncode == 1 and "Traceback" not in res.stderr
    errors = [line for line in res.stderr.splitlines() if line.startswith("dad-hil: error:")]
    assert len(errors) == 1 and "the load is not at rest" in errors[0], res.stderr
    assert "both currents set to zero" in errors[0]


def test_bad_tests_and_bad_identify_config_are_one_clear_error() -> None:
    assert parse_tests("inertia,backlash") == ("backlash", "inertia")
    with pytest.raises(DadHilError, match="unknown test chirp"):
        parse_tests("backlash,chirp")
    cfg = load_config()
    with pytest.raises(
        ConfigError, match=r"identify\.sweep_amplitude_rad: must be inside identify\.window_rad"
    ):
        cfg.with_changes(**{"identify.sweep_amplitude_rad": 0.8})
    with pytest.raises(ConfigError, match=r"identify\.current_limit_a"):
        cfg.with_changes(**{"identify.current_limit_a": 5.0})
    with pytest.raises(ConfigError, match=r"identify\.max_time_s"):
        backlash_plan(cfg.with_changes(**{"identify.max_time_s": 5.0}), 0)


def test_against_a_separate_emulator_on_a_bus_as_against_hardware(truth: Config, channel: str) -> None:
    """The emulator as its own peer on a python-can bus (its own thread; no truth reaches the
    controller side): the same experiments over ``--bus``/``--interface``, the same estimate."""
    cfg = truth.with_changes(**{"identify.backlash_speed_rad_s": 0.04})  # half the rig time
    with EmbeddedEmulator(cfg, channel, lockstep=True):
        ident = identify(cfg, ("backlash",), rig_runner(bus=channel, interface="virtual", lockstep=True))
    assert set(ident.runs) == {"backlash-motor1", "backlash-motor2"}
    assert "true_theta" not in ident.runs["backlash-motor1"].series
    est = ident.estimates["backlash"]["backlash_deg"]
    assert abs(est.value - truth.rig.gear.backlash_deg) <= 360.0 / truth.rig.sensors.load_encoder_cpr


def test_an_experiment_takes_the_interval_from_the_sync_counter_after_skipped_slots(truth: Config) -> None:
    """Real time may skip slots: the velocity the servo damps is Δangle / ((k − k_prev)·T)."""
    exp = Experiment(truth, backlash_plan(truth, 0))
    out, none = np.zeros(law.N_OUT), np.zeros(1)
    exp(none, none, none, 0.0, 0.0, 0.0, 0.0, out)
    counts_per_rad = truth.rig.sensors.motor_encoder_cpr / (2 * math.pi)
    exp(none, none, none, 5.0, 0.0, 10.0 * 0.005 * counts_per_rad, 0.0, out)  # 10 rad/s over 5 slots
    a = 1.0 - math.exp(-2.0 * math.pi * VELOCITY_FILTER_HZ * truth.control.period_s)
    assert exp.w[0] == pytest.approx(a * 10.0)
    assert out[law.O_I2] == 0.0  # the other motor is not powered in a reversal of motor 1
