"""Plant truth beside measurement: the true_* series' timing, truth metrics, the linear yardstick."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from dad_hil.config import Config, GainsConfig
from dad_hil.control.allocations import ALLOCATIONS, Allocation, parse_allocations
from dad_hil.results.metrics import (
    METRIC_KEYS,
    TRUTH_EXTRA_KEYS,
    TRUTH_LIMIT_CYCLE_THRESHOLD_RAD,
    MetricSpec,
    compute_metrics,
    linear_settling_time,
    truth_extras,
    truth_metrics,
)
from dad_hil.sim.offline import simulate
from dad_hil.wire.protocol import CURRENT_LSB_A
from firmware_model.physics import X_I1, X_I2, X_TL, X_WL, Rig


@pytest.mark.parametrize("allocation", [Allocation.SINGLE, Allocation.DAD_CONSTANT])
def test_true_series_are_the_state_at_the_sampling_instant(
    default_cfg: Config, allocation: Allocation
) -> None:
    # A Rig from the same initial condition, stepped under the setpoints the simulator applied
    # (cycle k applies the setpoint computed in cycle k − 1; none before the first), must be in
    # the recorded true state after k periods: true_*[k] is the state at t_k, not at t_k+1.
    res = simulate(default_cfg, allocation=allocation, duration_s=0.3)
    rig = Rig.from_config(
        default_cfg.rig, default_cfg.control.period_s, engaged=(True, allocation is not Allocation.SINGLE)
    )
    n = len(res["t"])
    states = np.empty((n, 4))
    for k in range(n):
        states[k] = rig.state[[X_TL, X_WL, X_I1, X_I2]]
        i1, i2 = (res["i1_cmd"][k - 1], res["i2_cmd"][k - 1]) if k else (0.0, 0.0)
        rig.step(i1, i2)
    assert res["true_theta"][0] == default_cfg.rig.pendulum.initial_angle_rad
    np.testing.assert_array_equal(res["true_theta"], states[:, 0])
    np.testing.assert_array_equal(res["true_omega"], states[:, 1])
    np.testing.assert_array_equal(res["true_i1"], states[:, 2])
    np.testing.assert_array_equal(res["true_i2"], states[:, 3])
    # The encoder the controller read at t_k is the floor of that same true angle.
    cpr = default_cfg.rig.sensors.load_encoder_cpr
    np.testing.assert_array_equal(res["load_counts"], np.floor(res["true_theta"] * cpr / (2 * math.pi)))
    # ... and the measured currents are the true ones at the latch, to the LSB.
    np.testing.assert_allclose(res["i1_meas"], res["true_i1"], atol=CURRENT_LSB_A / 2 + 1e-12)


@pytest.fixture(scope="module")
def runs(default_cfg: Config) -> dict[Allocation, dict[str, np.ndarray]]:
    return {a: simulate(default_cfg, allocation=a, duration_s=40.0).as_dict() for a in ALLOCATIONS}


def _spec(cfg: Config, a: Allocation) -> MetricSpec:
    return MetricSpec.from_config(cfg, a, CURRENT_LSB_A)


def test_truth_metrics_have_the_measured_keys_and_use_the_true_state(default_cfg: Config, runs) -> None:  # type: ignore[no-untyped-def]
    for a, s in runs.items():
        truth = truth_metrics(s, _spec(default_cfg, a))
        assert set(truth) == set(METRIC_KEYS), a
        # Independent recomputation with plain numpy over the whole run.
        t, period = s["t"], default_cfg.control.period_s
        e = s["true_theta"] - s["r"]
        steady = t >= 0.5 * t[-1]
        np.testing.assert_allclose(
            truth["rms_error_steady_rad"], np.sqrt(np.mean(e[steady] ** 2)), rtol=1e-12
        )
        np.testing.assert_allclose(truth["max_abs_error_steady_rad"], np.max(np.abs(e[steady])), rtol=1e-12)
        frac = s["true_gap_open_fraction"]
        np.testing.assert_allclose(truth["gap_open_time_s"], np.sum(frac) * period, rtol=1e-9, atol=1e-12)
        free = frac > 0
        entries = np.flatnonzero(free[1:] & ~free[:-1]) + 1  # free runs not begun at the start
        assert truth["contact_losses"] == len(entries)
        spec = _spec(default_cfg, a)
        w = s["true_omega"]
        aw = np.abs(w)
        mech = np.sum((spec.preload_nm * (1 + spec.grab_coeff * aw) * aw + spec.viscous_b * w**2) * period)
        np.testing.assert_allclose(truth["mechanical_loss_j"], mech, rtol=1e-9)
        copper = np.sum(spec.resistance_ohm * (s["true_i1"] ** 2 + s["true_i2"] ** 2) * period)
        np.testing.assert_allclose(truth["copper_loss_j"], copper, rtol=1e-9)


def test_truth_sees_what_the_floored_encoder_hides(default_cfg: Config, runs) -> None:  # type: ignore[no-untyped-def]
    single = runs[Allocation.SINGLE]
    measured = compute_metrics(single, _spec(default_cfg, Allocation.SINGLE))
    truth = truth_metrics(single, _spec(default_cfg, Allocation.SINGLE))
    # The single drive's hunting is a real limit cycle of the gap's size, in truth too.
    assert truth["limit_cycle_detected"]
    assert truth["limit_cycle_amplitude_rad"] > 0.25 * default_cfg.rig.gear.half_gap_rad
    # The encoder-based gap detection (one-count margin) misses part of the free time.
    assert truth["gap_open_time_s"] > measured["gap_open_time_s"] > 1.0
    # The floored encoder reads up to one count low, so the measured and true errors differ by
    # less than a count at every sample: the truth metric is not the measured one in disguise
    # but is within that bound of it.
    count = 2 * math.pi / default_cfg.rig.sensors.load_encoder_cpr
    assert abs(truth["rms_error_steady_rad"] - measured["rms_error_steady_rad"]) <= count


def test_truth_limit_cycle_threshold_is_physical(default_cfg: Config, runs) -> None:  # type: ignore[no-untyped-def]
    s = runs[Allocation.SINGLE]
    spec = _spec(default_cfg, Allocation.SINGLE)
    amp = truth_metrics(s, spec)["limit_cycle_amplitude_rad"]
    assert amp > TRUTH_LIMIT_CYCLE_THRESHOLD_RAD
    # Above the amplitude nothing counts as a cycle.
    assert not truth_metrics(s, spec, limit_cycle_threshold_rad=1.01 * amp)["limit_cycle_detected"]


def test_truth_metrics_need_the_truth_series(default_cfg: Config, runs) -> None:  # type: ignore[no-untyped-def]
    s = {k: v for k, v in runs[Allocation.SINGLE].items() if not k.startswith("true_")}
    with pytest.raises(ValueError, match="true_theta"):
        truth_metrics(s, _spec(default_cfg, Allocation.SINGLE))


@pytest.mark.parametrize("omega", [2.0, 5.0, 12.0])
@pytest.mark.parametrize("band", [0.02, 0.05])
def test_linear_settling_time_of_a_critically_damped_loop(omega: float, band: float) -> None:
    # ki = 0, k1 = ω², k2 = 2ω: e(t) = e0·(1 + ωt)·e^{−ωt}, monotone, so it settles where it hits p.
    exact = brentq(lambda t: (1 + omega * t) * math.exp(-omega * t) - band, 1e-9, 100.0 / omega)
    dt = 1e-3
    got = linear_settling_time(GainsConfig(k1=omega**2, k2=2 * omega), band, 0.1, dt=dt)
    assert abs(got - exact) <= dt


def test_linear_settling_time_of_the_default_triple_pole(default_cfg: Config) -> None:
    g = default_cfg.control.gains
    assert (g.k1, g.k2, g.ki) == (75.0, 15.0, 125.0)  # (λ + 5)³
    # The figures (1.58 s and 1.31 s), loosely.
    np.testing.assert_allclose(linear_settling_time(g, 0.02, 0.1), 1.58, atol=0.01)
    np.testing.assert_allclose(linear_settling_time(g, 0.05, 0.1), 1.31, atol=0.01)
    # Scale-free: a linear system settles at the same time for any step size or sign.
    np.testing.assert_allclose(
        linear_settling_time(g, 0.02, -3.0), linear_settling_time(g, 0.02, 0.1), rtol=1e-9
    )


def test_linear_settling_time_refuses_unstable_gains_and_bad_bands() -> None:
    with pytest.raises(ValueError, match="stable"):
        linear_settling_time(GainsConfig(k1=1.0, k2=1.0, ki=5.0), 0.02)  # k1·k2 < ki
    with pytest.raises(ValueError, match="band"):
        linear_settling_time(GainsConfig(k1=25.0, k2=10.0), 2.0)


def test_parse_allocations_accepts_lists_and_refuses_unknown_names() -> None:
    assert parse_allocations(["dad-fading,single"]) == (Allocation.SINGLE, Allocation.DAD_FADING)
    assert parse_allocations(["dad-constant", "single", "single"]) == (
        Allocation.SINGLE,
        Allocation.DAD_CONSTANT,
    )
    with pytest.raises(ValueError, match="'triple'"):
        parse_allocations(["single,triple"])
    assert [a.value for a in ALLOCATIONS] == ["single", "dad-constant", "dad-fading"]


def test_lockstep_run_reports_the_truth_metrics_of_simulate(default_cfg: Config) -> None:
    # A lockstep run against the embedded emulator equals the offline simulation point by point,
    # so its truth section must too. The emulator records no true currents, so the run's current
    # metrics come from the measured ones (1 mA resolution): equal to the LSB's effect only.
    from dad_hil.loop.run import run_rig
    from dad_hil.sim.studies import simulate_run

    report = run_rig(default_cfg, duration=3.0, lockstep=True).report
    sim = simulate_run(default_cfg, Allocation(default_cfg.control.allocation), 3.0).metrics
    currents = {"rms_current_a", "peak_current_a", "copper_loss_j"}
    assert report["truth"]["available"] is True
    for key in METRIC_KEYS:
        if key in currents:
            np.testing.assert_allclose(report["truth"][key], sim["truth"][key], rtol=1e-2)
        else:
            assert report["truth"][key] == sim["truth"][key], key


def test_truth_extras_separate_the_start_up_from_later_gap_openings(default_cfg: Config) -> None:
    t = np.arange(8) * 1e-3
    base = {"t": t, "true_peak_mesh_tau": np.zeros(8), "true_saturated_fraction": np.zeros(8)}
    # free at the start (meshes centred), then in contact, then free again for 1.5 cycles
    frac = np.array([1.0, 0.4, 0.0, 0.0, 0.5, 1.0, 0.0, 0.0])
    extras = truth_extras({**base, "true_gap_open_fraction": frac})
    assert tuple(extras) == TRUTH_EXTRA_KEYS
    np.testing.assert_allclose(extras["gap_open_after_first_contact_s"], 1.5e-3)
    assert extras["last_gap_open_s"] == t[5]
    closed = truth_extras({**base, "true_gap_open_fraction": np.array([1.0, 0.2, 0, 0, 0, 0, 0, 0])})
    assert closed["gap_open_after_first_contact_s"] == 0.0 and closed["last_gap_open_s"] == t[1]
    never = truth_extras({**base, "true_gap_open_fraction": np.zeros(8)})
    assert never["last_gap_open_s"] is None
