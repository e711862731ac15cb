"""Control: references, the law's algebra, allocation invariants, and the paper's comparison."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest

from dad_hil.config import Config, Estimator
from dad_hil.control import law
from dad_hil.control.allocations import Allocation
from dad_hil.control.law import control_step, make_controller_params, new_controller_state
from dad_hil.control.reference import make_reference_params, reference
from dad_hil.results.metrics import MetricSpec, compute_metrics
from dad_hil.sim.offline import simulate
from dad_hil.wire.protocol import CURRENT_LSB_A

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize(
    "ref",
    [
        {"type": "sine", "amplitude_rad": 0.7, "frequency_hz": 0.3, "offset_rad": 0.1},
        {
            "type": "chirp",
            "amplitude_rad": 0.2,
            "start_frequency_hz": 0.1,
            "end_frequency_hz": 2.0,
            "sweep_time_s": 5,
        },
    ],
)
def test_reference_derivatives_are_consistent(cfg_with, ref) -> None:  # type: ignore[no-untyped-def]
    cfg = cfg_with(**{"control.reference": ref})
    q = make_reference_params(cfg.control.reference)
    h = 1e-5
    for t in np.linspace(0.1, 8.0, 41):  # central differences against the analytic derivatives
        rp, rdp, _ = reference(q, t + h)
        rm, rdm, _ = reference(q, t - h)
        _, rd, rdd = reference(q, t)
        assert (rp - rm) / (2 * h) == pytest.approx(rd, abs=1e-4)
        assert (rdp - rdm) / (2 * h) == pytest.approx(rdd, abs=1e-3 + 1e-3 * abs(rdd))


def motor_counts_at(cfg: Config, load_counts: float) -> float:
    """The motor-encoder reading of a rigid gear at the load angle of ``load_counts``."""
    s = cfg.rig.sensors
    return math.floor(load_counts / s.load_encoder_cpr * s.motor_encoder_cpr * cfg.rig.gear.ratio)


def _law_once(cfg: Config, allocation: str, counts: float, k: float = 0.0) -> np.ndarray:
    c = make_controller_params(cfg, CURRENT_LSB_A, allocation=allocation)
    s = new_controller_state()
    out = np.zeros(law.N_OUT)
    q = make_reference_params(cfg.control.reference)
    m = motor_counts_at(cfg, counts)
    control_step(c, s, q, k, counts, m, m, out)
    return out


@pytest.mark.parametrize("configuration", ["inverted", "hanging"])
def test_law_cancels_gravity_with_the_right_sign(cfg_with, configuration: str) -> None:  # type: ignore[no-untyped-def]
    # At rest exactly on the reference, the only torque left is the gravity compensation:
    # inverted pushes back towards upright (τ_d = −m g l sin θ), hanging holds against the fall.
    cpr = 4000
    counts = 400.0  # 0.628 rad
    theta = counts * 2 * math.pi / cpr
    cfg = cfg_with(
        **{
            "rig.pendulum.configuration": configuration,
            # The algebra of the law, not the estimator: θ is the load encoder's count as it is.
            "control.estimator": "load-encoder",
            "control.reference": {"type": "step", "initial_rad": theta, "final_rad": theta},
        }
    )
    out = _law_once(cfg, "single", counts)
    pend = cfg.rig.pendulum
    s = 1.0 if configuration == "inverted" else -1.0
    assert out[law.O_TAU_D] == pytest.approx(-s * pend.mass_kg * 9.80665 * pend.length_m * math.sin(theta))


def test_dad_allocation_invariants(cfg_with) -> None:  # type: ignore[no-untyped-def]
    cfg = cfg_with(**{"control.reference": {"type": "step", "initial_rad": 0.0, "final_rad": 0.0}})
    tau_g = cfg.control.preload_nm
    for counts in np.linspace(-300, 300, 61):
        out = _law_once(cfg, "dad-constant", float(counts))
        t1, t2, td = out[law.O_T1], out[law.O_T2], out[law.O_TAU_D]
        assert t1 + t2 == pytest.approx(td)
        assert t1 > 0 > t2  # opposed, always
        assert min(abs(t1), abs(t2)) == pytest.approx(tau_g)
        # setpoints are the torques through N·K_t·η, quantised to the wire's LSB
        k = cfg.rig.gear.ratio * cfg.rig.motor.torque_constant_nm_per_a * cfg.rig.gear.efficiency
        if not out[law.O_CLAMPED]:
            assert out[law.O_I1] == pytest.approx(t1 / k, abs=CURRENT_LSB_A / 2)
            assert out[law.O_I2] == pytest.approx(t2 / k, abs=CURRENT_LSB_A / 2)


def test_clamping_is_counted_and_limits_hold(cfg_with) -> None:  # type: ignore[no-untyped-def]
    cfg = cfg_with(**{"control.reference": {"type": "step", "initial_rad": 0.0, "final_rad": 0.0}})
    c = make_controller_params(cfg, CURRENT_LSB_A, allocation="single")
    s = new_controller_state()
    out = np.zeros(law.N_OUT)
    q = make_reference_params(cfg.control.reference)
    m = motor_counts_at(cfg, 1500.0)
    control_step(c, s, q, 0.0, 1500.0, m, m, out)  # a huge error: 2.4 rad
    assert out[law.O_CLAMPED] == 1.0
    assert abs(out[law.O_I1]) == pytest.approx(cfg.rig.drive.current_limit_a)
    assert s[law.S_CLAMPS] == 1.0


def _metrics(cfg: Config, allocation: str) -> dict:  # type: ignore[type-arg]
    r = simulate(cfg, allocation=allocation)
    return compute_metrics(r.as_dict(), MetricSpec.from_config(cfg, allocation, CURRENT_LSB_A))


@pytest.mark.parametrize("allocation", ["single", "dad-constant"])
def test_zero_backlash_tracks_a_sine(cfg_with, allocation: str) -> None:  # type: ignore[no-untyped-def]
    """Without backlash both allocations are the same rigid plant under feedback linearisation.

    Bound: the steady error may not exceed 2 load-encoder counts (3.1 mrad, 0.6 % of the 0.5 rad
    amplitude): one count is the encoder's quantisation itself; the rest covers what the law
    does not model -- the velocity estimate's lag (filtered finite difference, ~3.7 ms) times
    k2/k1·r̈ ≈ 0.6 mrad at 0.2 Hz, the one-cycle actuation delay and stiction at the reversals.
    """
    cfg = cfg_with(
        **{
            "rig.gear.backlash_deg": 0.0,
            "rig.pendulum.initial_angle_rad": 0.0,
            "control.reference": {"type": "sine", "amplitude_rad": 0.5, "frequency_hz": 0.2},
            "control.duration_s": 20.0,
        }
    )
    m = _metrics(cfg, allocation)
    count = 2 * math.pi / cfg.rig.sensors.load_encoder_cpr
    assert m["max_abs_error_steady_rad"] <= 2 * count
    assert m["rms_error_steady_rad"] <= count


@pytest.fixture(scope="module")
def comparison(default_cfg: Config) -> dict[str, dict]:  # type: ignore[type-arg]
    return {a: _metrics(default_cfg, a) for a in ("single", "dad-constant")}


def test_dad_settles_at_least_twice_as_fast(comparison) -> None:  # type: ignore[no-untyped-def]
    single, dad = (
        comparison["single"]["settling_time_2pct_s"],
        comparison["dad-constant"]["settling_time_2pct_s"],
    )
    assert dad is not None, "D-AD must settle within 2 %"
    assert single is None or dad <= single / 2


def test_dad_steady_error_at_most_a_fifth(default_cfg: Config) -> None:
    # In plant truth: the load encoder cannot resolve D-AD's steady error (it sits on a count edge).
    rms = {}
    for a in ("single", "dad-constant"):
        series = simulate(default_cfg, allocation=a).as_dict()
        series["theta"] = series["true_theta"]
        rms[a] = compute_metrics(series, MetricSpec.from_config(default_cfg, a, CURRENT_LSB_A))[
            "rms_error_steady_rad"
        ]
    assert rms["dad-constant"] <= rms["single"] / 5


def test_single_drive_hunts_in_a_limit_cycle_of_the_gap_size(comparison, default_cfg: Config) -> None:  # type: ignore[no-untyped-def]
    alpha = default_cfg.rig.gear.half_gap_rad
    single, dad = comparison["single"], comparison["dad-constant"]
    assert single["limit_cycle_detected"]
    # "of the order of the gap": between a quarter and twice the half-gap α
    assert 0.25 * alpha <= single["limit_cycle_amplitude_rad"] <= 2 * alpha
    assert single["limit_cycle_frequency_hz"] is not None and single["limit_cycle_frequency_hz"] > 0
    assert single["gap_open_time_s"] > 1.0 and single["contact_losses"] > 5
    # D-AD removes it: no sustained cycle, the load never sits free in the gap after start-up.
    assert not dad["limit_cycle_detected"]
    assert dad["gap_open_time_s"] < 0.2


def test_law_never_imports_the_emulator_and_emulator_never_imports_the_law() -> None:
    def imports(path: Path) -> set[str]:
        tree = ast.parse(path.read_text())
        names: set[str] = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module:
                names.add(node.module)
        return names

    for path in (ROOT / "dad_hil" / "control").glob("*.py"):
        assert not any(n.startswith("firmware_model") for n in imports(path)), path
    allowed = {
        "dad_hil.config",
        "dad_hil.wire.protocol",
        "dad_hil.errors",
        "dad_hil.jit",
        "dad_hil.transport.link",
        "dad_hil",
    }
    for path in (ROOT / "firmware_model").glob("*.py"):
        bad = {n for n in imports(path) if n.startswith("dad_hil") and n not in allowed}
        assert not bad, f"{path} imports {bad}"


def test_every_choice_has_one_integer_code_for_the_jitted_law(default_cfg: Config) -> None:
    """The law's integer codes come from one table per choice, covering every member once."""
    assert set(law.ALLOC_CODE) == set(Allocation)
    assert sorted(law.ALLOC_CODE.values()) == list(range(len(Allocation)))
    assert set(law.EST_CODE) == set(Estimator)
    assert sorted(law.EST_CODE.values()) == list(range(len(Estimator)))
    for a in Allocation:
        by_name = make_controller_params(default_cfg, CURRENT_LSB_A, allocation=a.value)
        by_member = make_controller_params(default_cfg, CURRENT_LSB_A, allocation=a)
        np.testing.assert_array_equal(by_name, by_member)
        assert by_member[law.C_ALLOC] == law.ALLOC_CODE[a]
    with pytest.raises(
        ValueError, match="unknown allocation 'triple' \\(single \\| dad-constant \\| dad-fading\\)"
    ):
        make_controller_params(default_cfg, CURRENT_LSB_A, allocation="triple")
