"""Physics truths no one here chose: pendulum period, energy conservation, gear kinematics,
backlash gap and mesh compliance. None of these tolerances is tuned to the model's output."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dad_hil.config import Config
from firmware_model import physics
from firmware_model.physics import Rig, advance, energy, make_params, mesh_torque

G = physics.G


def _free_pendulum(cfg: Config, configuration: str, angle: float, kind: str = "point") -> Config:
    """Pendulum alone: friction off; the motors are disengaged by the caller."""
    return cfg.with_changes(
        **{
            "rig.pendulum.configuration": configuration,
            "rig.pendulum.kind": kind,
            "rig.pendulum.initial_angle_rad": angle,
            "rig.pendulum.viscous_friction_nms": 0.0,
            "rig.motor.viscous_friction_nms": 0.0,
            "rig.motor.coulomb_friction_nm": 0.0,
        }
    )


def _crossing_times(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Upward zero crossings, linearly interpolated."""
    idx = np.nonzero((y[:-1] < 0) & (y[1:] >= 0))[0]
    return t[idx] - y[idx] * (t[idx + 1] - t[idx]) / (y[idx + 1] - y[idx])


@pytest.mark.parametrize("kind", ["point", "rod"])
def test_small_angle_hanging_period(default_cfg: Config, kind: str) -> None:
    cfg = _free_pendulum(default_cfg, "hanging", 0.01, kind)
    rig = Rig.from_config(cfg.rig, cfg.control.period_s, engaged=(False, False))
    n = 20_000  # 20 s of 1 ms periods, ~18 swings
    t = np.arange(n) * cfg.control.period_s
    theta = np.empty(n)
    for k in range(n):
        theta[k] = rig.state[0]
        rig.step(0.0, 0.0)
    period = float(np.mean(np.diff(_crossing_times(t, theta))))
    pend = cfg.rig.pendulum
    expected = 2 * math.pi * math.sqrt(pend.inertia_kgm2 / (pend.mass_kg * G * pend.com_distance_m))
    assert period == pytest.approx(expected, rel=0.005)


@pytest.mark.parametrize(("configuration", "angle"), [("hanging", 1.0), ("inverted", 2.5)])
def test_energy_conserved_without_friction(default_cfg: Config, configuration: str, angle: float) -> None:
    cfg = _free_pendulum(default_cfg, configuration, angle)
    p = make_params(cfg.rig, engaged=(False, False))
    x = physics.initial_state(cfg.rig)
    diag = np.zeros(physics.N_DIAG)
    e0 = energy(x, p)
    mgl = cfg.rig.pendulum.mass_kg * G * cfg.rig.pendulum.com_distance_m
    # Energy above the rest state (bottom of the swing), so the bound is relative to what moves.
    e_rest = -mgl
    worst = 0.0
    for _ in range(60):  # 60 s at the default substep, checked every second
        advance(x, p, 0.0, 0.0, round(1.0 / cfg.rig.substep_s), diag)
        worst = max(worst, abs(energy(x, p) - e0))
    assert worst / (e0 - e_rest) < 1e-3


def _locked_load_contact_angles(cfg: Config) -> tuple[int, int, list[float]]:
    """Drive motor 1 slowly against a locked load in each direction from the gap centre.

    Returns the motor encoder counts at first contact on the + and − flanks and every mesh
    torque seen before contact.
    """
    quiet = cfg.with_changes(**{"rig.motor.coulomb_friction_nm": 0.0, "rig.motor.viscous_friction_nms": 0.0})
    before: list[float] = []
    result = []
    for sign in (1.0, -1.0):
        rig = Rig.from_config(quiet.rig, quiet.control.period_s, engaged=(True, False), load_locked=True)
        p, x, d = rig.params, rig.state, rig.diag
        hit = None
        for _ in range(200_000):
            advance(x, p, sign * 2e-5, 0.0, 1, d)
            if d[physics.D_TAU1] != 0.0:
                hit = rig.counts()[1]
                break
            before.append(d[physics.D_TAU1])
        assert hit is not None, "motor never reached the flank"
        result.append(hit)
    return result[0], result[1], before


def test_motor_turns_through_the_gap_before_torque_reaches_load(default_cfg: Config) -> None:
    plus, minus, before = _locked_load_contact_angles(default_cfg)
    gear = default_cfg.rig.gear
    expected_counts = (
        math.radians(gear.backlash_deg)
        * gear.ratio
        * default_cfg.rig.sensors.motor_encoder_cpr
        / (2 * math.pi)
    )
    assert abs((plus - minus) - expected_counts) <= 1.0
    assert all(v == 0.0 for v in before)  # inside the gap, exactly no torque


def test_in_contact_load_follows_motor_within_compliance(default_cfg: Config) -> None:
    current = 0.2
    pend0, gear0, mot0 = default_cfg.rig.pendulum, default_cfg.rig.gear, default_cfg.rig.motor
    tau_static = mot0.torque_constant_nm_per_a * current * gear0.ratio
    cfg = default_cfg.with_changes(
        **{
            "rig.pendulum.configuration": "hanging",
            # start near the static equilibrium; extra load friction damps the swing out
            "rig.pendulum.initial_angle_rad": math.asin(tau_static / (pend0.mass_kg * G * pend0.length_m)),
            "rig.pendulum.viscous_friction_nms": 0.05,
            "rig.motor.coulomb_friction_nm": 0.0,
        }
    )
    rig = Rig.from_config(cfg.rig, cfg.control.period_s, engaged=(True, False))
    for _ in range(15_000):  # 15 s: the damped swing settles at the static equilibrium
        rig.step(current, 0.0)
    gear, mot = cfg.rig.gear, cfg.rig.motor
    x = rig.state
    tau = mot.torque_constant_nm_per_a * current * gear.ratio  # what the mesh must carry at rest
    deflection = x[2] / gear.ratio - x[0]
    assert deflection - gear.half_gap_rad == pytest.approx(tau / gear.stiffness_nm_per_rad, rel=1e-3)
    assert rig.diag[physics.D_TAU1] == pytest.approx(tau, rel=1e-3)
    # ... and gravity balances it: m g l sin θ = τ (gear kinematics end to end).
    pend = cfg.rig.pendulum
    assert pend.mass_kg * G * pend.length_m * math.sin(x[0]) == pytest.approx(tau, rel=1e-3)


def test_mesh_never_pulls() -> None:
    alpha, k, c = 0.01, 300.0, 0.2
    rng = np.random.default_rng(1)
    for delta, ddelta in rng.uniform([-0.03, -100.0], [0.03, 100.0], size=(2000, 2)):
        tau = mesh_torque(delta, ddelta, alpha, k, c)
        if abs(delta) <= alpha:
            assert tau == 0.0
        elif delta > alpha:
            assert 0.0 <= tau <= 2 * k * (delta - alpha) + 1e-12
        else:
            assert 2 * k * (delta + alpha) - 1e-12 <= tau <= 0.0


def test_physics_is_deterministic(default_cfg: Config) -> None:
    runs = []
    for _ in range(2):
        rig = Rig.from_config(default_cfg.rig, default_cfg.control.period_s)
        for k in range(2000):
            rig.step(0.3 * math.sin(k * 0.01), -0.2)
        runs.append(rig.state.copy())
    np.testing.assert_array_equal(runs[0], runs[1])


def test_current_limit_and_voltage_limit_saturate(default_cfg: Config) -> None:
    rig = Rig.from_config(default_cfg.rig, default_cfg.control.period_s, engaged=(False, False))
    rig.step(10.0, -10.0)
    assert abs(rig.state[physics.X_I1]) <= default_cfg.rig.drive.current_limit_a + 1e-12
    assert rig.diag[physics.D_SAT_SUBSTEPS] == rig.substeps
    # A free motor at the current limit speeds up until the back-EMF leaves no voltage headroom.
    for _ in range(5000):
        rig.step(3.0, 0.0)
    mot, drv = default_cfg.rig.motor, default_cfg.rig.drive
    i, w = rig.state[physics.X_I1], rig.state[physics.X_WM1]
    assert mot.resistance_ohm * i + mot.torque_constant_nm_per_a * w <= drv.supply_voltage_v + 1e-9
    assert i < drv.current_limit_a  # voltage-limited, below the current limit
