"""Control quality in plant truth: D-AD against the linear error dynamics, across rigs, with stiction.

Every figure here is taken from the simulator's ``true_*`` series (the plant's state at each
sampling instant), never from the encoders: the load encoder's count (1.57 mrad) is coarser than
the D-AD steady error it would be measuring. The reference settling times are those of the ideal
linear error dynamics the configured gains place (:func:`dad_hil.results.metrics.linear_settling_time`),
computed here from the config, so a change of gains moves the bar with them.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from dad_hil.config import Config
from dad_hil.control import law
from dad_hil.control.law import control_step, make_controller_params, new_controller_state
from dad_hil.control.reference import make_reference_params
from dad_hil.results.metrics import MetricSpec, linear_settling_time, truth_metrics
from dad_hil.sim.offline import simulate
from dad_hil.sim.scenarios import tracking_scenario
from dad_hil.wire.protocol import CURRENT_LSB_A
from firmware_model.physics import Rig

DAD = ("dad-constant", "dad-fading")
STARTUP_S = 0.2
"""The meshes start centred in their gaps; the preload closes them within 0.15 s (measured)."""


def truth(cfg: Config, allocation: str, duration: float = 60.0) -> tuple[dict[str, Any], dict[str, Any]]:
    """(truth metrics, series) of one offline run."""
    series = simulate(cfg, allocation=allocation, duration_s=duration).as_dict()
    return truth_metrics(series, MetricSpec.from_config(cfg, allocation, CURRENT_LSB_A)), series


def linear(cfg: Config) -> tuple[float, float]:
    """The linear error dynamics' own 2 % and 5 % settling times for the configured step."""
    ref = cfg.control.reference
    size = abs(ref.final_rad - ref.initial_rad)
    return (
        linear_settling_time(cfg.control.gains, 0.02, size),
        linear_settling_time(cfg.control.gains, 0.05, size),
    )


def count(cfg: Config) -> float:
    return 2.0 * math.pi / cfg.rig.sensors.load_encoder_cpr


@pytest.fixture(scope="module")
def default_runs(default_cfg: Config) -> dict[str, dict[str, Any]]:
    return {a: truth(default_cfg, a)[0] for a in ("single", *DAD)}


@pytest.mark.parametrize("allocation", DAD)
def test_default_rig_dad_settles_as_the_linear_error_dynamics(
    default_cfg: Config, default_runs: dict[str, dict[str, Any]], allocation: str
) -> None:
    lin2, lin5 = linear(default_cfg)
    m = default_runs[allocation]
    assert m["settling_time_2pct_s"] is not None and m["settling_time_2pct_s"] <= 1.25 * lin2
    assert m["settling_time_5pct_s"] is not None and m["settling_time_5pct_s"] <= 1.25 * lin5
    assert m["rms_error_steady_rad"] <= count(default_cfg) / 4


def test_default_rig_single_drive_still_hunts(
    default_cfg: Config, default_runs: dict[str, dict[str, Any]]
) -> None:
    single = default_runs["single"]
    assert single["limit_cycle_detected"]
    assert single["settling_time_2pct_s"] is None
    assert single["rms_error_steady_rad"] > 10 * default_runs["dad-constant"]["rms_error_steady_rad"]


TIE = 0.05
"""Settling times within 5 % of the linear one count as a tie. The single drive's position is its
load encoder's (±q/2 = 0.79 mrad), which moves the instant its true error leaves a 2 mrad band by
up to q/(2|ė|) ≈ 50–80 ms at the speeds of the error's tail there (|ė| ≈ 0.01–0.015 rad/s).
Measured: at 0.25° backlash the single drive, with the same friction compensation, settles
between 4 % faster and 2 % slower than the linear dynamics (1.52–1.61 s against 1.58 s at 2 %),
D-AD within 1 % of them: a tie, where D-AD's advantage is its steady error (6–19× smaller)."""


@pytest.mark.parametrize("backlash_deg", [0.25, 0.5, 1.0, 2.0])
@pytest.mark.parametrize("mass_kg", [0.15, 0.3, 0.45])
def test_robustness_grid(default_cfg: Config, backlash_deg: float, mass_kg: float) -> None:
    cfg = default_cfg.with_changes(**{"rig.gear.backlash_deg": backlash_deg, "rig.pendulum.mass_kg": mass_kg})
    lin2, lin5 = linear(cfg)
    single = truth(cfg, "single")[0]
    for alloc in DAD:
        m = truth(cfg, alloc)[0]
        for key, lin in (("settling_time_2pct_s", lin2), ("settling_time_5pct_s", lin5)):
            got = m[key]
            assert got is not None, (alloc, key)
            assert got <= 1.5 * lin, (alloc, key, got, lin)
            if single[key] is not None:
                assert got <= single[key] + TIE * lin, (alloc, key, got, single[key])
        assert m["rms_error_steady_rad"] <= single["rms_error_steady_rad"] / 3, alloc


@pytest.fixture(scope="module")
def tracking(default_cfg: Config) -> dict[str, tuple[dict[str, Any], dict[str, Any]]]:
    cfg = tracking_scenario(default_cfg)
    return {a: truth(cfg, a, duration=30.0) for a in DAD}


def test_tracking_fading_preload_costs_less_copper_at_the_same_error(tracking) -> None:  # type: ignore[no-untyped-def]
    const, fading = tracking["dad-constant"][0], tracking["dad-fading"][0]
    assert fading["rms_error_steady_rad"] <= 1.1 * const["rms_error_steady_rad"]
    assert fading["copper_loss_j"] <= 0.6 * const["copper_loss_j"]


def test_tracking_demand_exceeds_twice_the_preload(default_cfg: Config, tracking) -> None:  # type: ignore[no-untyped-def]
    series = tracking["dad-fading"][1]
    assert np.max(np.abs(series["tau_d"])) > 2 * default_cfg.control.preload_nm


@pytest.mark.parametrize("scenario", ["regulation", "tracking"])
def test_mesh_never_opens_under_dad_fading(default_cfg: Config, scenario: str) -> None:
    cfg = tracking_scenario(default_cfg) if scenario == "tracking" else default_cfg
    _, series = truth(cfg, "dad-fading", duration=30.0)
    after = series["t"] >= STARTUP_S
    assert np.all(series["true_gap_open_fraction"][after] == 0.0)


def test_net_load_torque_follows_the_demand_with_a_lossy_gear(default_cfg: Config) -> None:
    """η = 0.8 (a lossy gear): the law routes each motor's mesh torque through the efficiency in
    the direction of its power flow (and not the part its own rotor's friction and inertia take),
    so the load sees the same net mesh torque as with a lossless gear. Measured: the net torques
    differ by 1.3 % RMS and the tracking error is 0.35 against 0.21 mrad; dividing both motors by
    η (the old law) gave 5.0 against 1.2 mrad, and a D-AD hunting 7 mrad at rest."""
    cfg = tracking_scenario(default_cfg)
    runs = {
        eta: truth(cfg.with_changes(**{"rig.gear.efficiency": eta}), "dad-fading", 20.0) for eta in (1.0, 0.8)
    }
    net = {eta: s["true_mesh_tau1"] + s["true_mesh_tau2"] for eta, (_, s) in runs.items()}
    half = len(net[1.0]) // 2

    def rms(x: np.ndarray) -> float:
        return float(np.sqrt(np.mean(x[half:] ** 2)))

    assert rms(net[0.8] - net[1.0]) <= 0.03 * rms(net[1.0])
    assert runs[0.8][0]["rms_error_steady_rad"] <= 2.0 * runs[1.0][0]["rms_error_steady_rad"]


@pytest.mark.parametrize("allocation", DAD)
def test_lossy_gear_at_rest_does_not_hunt(default_cfg: Config, allocation: str) -> None:
    """The preload through a lossy gear is a friction of τ_g·(1/η − η) per mesh that flips with
    the direction of motion; with the switch blended at rest, D-AD still settles and holds
    (measured at η = 0.8: 0.32 / 0.04 mrad steady RMS for constant / fading preload)."""
    cfg = default_cfg.with_changes(**{"rig.gear.efficiency": 0.8})
    m = truth(cfg, allocation)[0]
    assert m["settling_time_2pct_s"] is not None
    assert m["rms_error_steady_rad"] <= count(cfg) / 4


@pytest.mark.parametrize("allocation", DAD)
def test_stiction_is_compensated(default_cfg: Config, allocation: str) -> None:
    """Karnopp friction (true stiction): with the law's break-away compensation D-AD settles like
    the linear error dynamics (measured: 1.59 s / 1.31 s, 0.03 mrad steady RMS; with the Coulomb
    feed-forward but without the break-away term it stuck and slipped in a 5 mrad limit cycle)."""
    cfg = default_cfg.with_changes(**{"rig.motor.friction_model": "karnopp"})
    lin2, lin5 = linear(cfg)
    on = truth(cfg, allocation)[0]
    assert on["settling_time_2pct_s"] is not None and on["settling_time_2pct_s"] <= 1.25 * lin2
    assert on["settling_time_5pct_s"] is not None and on["settling_time_5pct_s"] <= 1.25 * lin5
    assert on["rms_error_steady_rad"] <= count(cfg) / 4


def test_karnopp_rotor_sticks_below_breakaway_and_tanh_creeps(default_cfg: Config) -> None:
    """A free rotor (load locked, motor inside its gap) under a torque below the stiction stays
    put with Karnopp friction; with tanh friction the same torque makes it creep."""
    moved = {}
    for model in ("karnopp", "tanh"):
        cfg = default_cfg.with_changes(**{"rig.motor.friction_model": model})
        rig = Rig.from_config(cfg.rig, cfg.control.period_s, engaged=(True, False), load_locked=True)
        start = float(rig.state[2])
        i = 0.5 * cfg.rig.motor.coulomb_friction_nm / cfg.rig.motor.torque_constant_nm_per_a
        for _ in range(200):
            rig.step(i, 0.0)
        moved[model] = abs(float(rig.state[2]) - start)
    assert moved["karnopp"] < 1e-6
    assert moved["tanh"] > 1e-3


def test_estimator_calibrates_each_motor_encoders_zero(default_cfg: Config) -> None:
    """On a real rig each motor encoder counts from wherever it was at power-up. The fused
    estimator calibrates each motor's offset on load-encoder edges, so arbitrary zeros change
    nothing that matters (run here through the physics and the law directly, with the counts
    shifted as such encoders would give them)."""
    results = {}
    for shift in ((0, 0), (123_457, -98_765)):
        cfg = default_cfg
        rig = Rig.from_config(cfg.rig, cfg.control.period_s)
        c = make_controller_params(cfg, CURRENT_LSB_A, allocation="dad-constant")
        s = new_controller_state()
        q = make_reference_params(cfg.control.reference)
        out = np.zeros(law.N_OUT)
        u = (0.0, 0.0)
        err = []
        for k in range(20_000):
            lc, m1, m2 = rig.counts()
            err.append(float(rig.state[0]))
            rig.step(*u)
            control_step(c, s, q, float(k), float(lc), float(m1 + shift[0]), float(m2 + shift[1]), out)
            u = (float(out[law.O_I1]), float(out[law.O_I2]))
        e = np.array(err[10_000:])
        results[shift] = float(np.sqrt(np.mean(e**2)))
    assert results[(123_457, -98_765)] <= count(default_cfg) / 4
    assert results[(123_457, -98_765)] <= 2 * results[(0, 0)] + 1e-5
