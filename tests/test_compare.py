"""``dad-hil simulate`` / ``compare``: three allocations, two scenarios, measured beside truth."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dad_hil.config import Config
from dad_hil.control.reference import make_reference_params, reference
from dad_hil.results.metrics import METRIC_KEYS, TRUTH_EXTRA_KEYS
from dad_hil.sim.scenarios import (
    TRACKING_AMPLITUDE_RAD,
    TRACKING_FREQUENCY_HZ,
    regulation_scenario,
    tracking_scenario,
)

ALLOCS = ["single", "dad-constant", "dad-fading"]


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "dad_hil", *args], capture_output=True, text=True, timeout=600
    )


def test_tracking_scenario_starts_the_plant_on_the_trajectory(default_cfg: Config) -> None:
    assert regulation_scenario(default_cfg) == default_cfg
    cfg = tracking_scenario(default_cfg)
    ref = cfg.control.reference
    assert (ref.type, ref.amplitude_rad, ref.frequency_hz, ref.offset_rad) == (
        "sine",
        TRACKING_AMPLITUDE_RAD,
        TRACKING_FREQUENCY_HZ,
        0.0,
    )
    r, rd, _ = reference(make_reference_params(ref), 0.0)
    assert cfg.rig.pendulum.initial_angle_rad == r
    np.testing.assert_allclose(cfg.rig.pendulum.initial_velocity_rad_s, rd, rtol=1e-15)
    # everything else is the rig as configured
    assert cfg.rig.gear == default_cfg.rig.gear and cfg.control.gains == default_cfg.control.gains


@pytest.fixture(scope="module")
def compare_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    out = tmp_path_factory.mktemp("compare")
    res = _cli("compare", "--duration", "12", "--json", "--out", str(out))
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout), out


def test_compare_json_has_both_scenarios_all_allocations_measured_and_truth(compare_run) -> None:  # type: ignore[no-untyped-def]
    summary, out = compare_run
    assert set(summary) == {"regulation", "tracking", "ratios"}
    for scenario in ("regulation", "tracking"):
        assert list(summary[scenario]) == ALLOCS
        for alloc, m in summary[scenario].items():
            assert m["allocation"] == alloc
            assert set(METRIC_KEYS) <= set(m)  # measured at the top level, as before
            assert set(METRIC_KEYS) <= set(m["truth"])
            assert set(TRUTH_EXTRA_KEYS) <= set(m["truth"])
            assert "plant_truth" not in m
            assert json.loads((out / f"{scenario}-{alloc}.metrics.json").read_text()) == m
        assert (out / f"compare.{scenario}.error.png").stat().st_size > 0
    assert json.loads((out / "compare.metrics.json").read_text()) == summary


def test_compare_ratios_are_the_ratios_of_the_reported_metrics(compare_run) -> None:  # type: ignore[no-untyped-def]
    summary, _ = compare_run
    reg, trk = summary["regulation"], summary["tracking"]
    for view in ("measured", "truth"):

        def get(m: dict[str, Any], key: str, view: str = view) -> Any:
            return m[key] if view == "measured" else m["truth"][key]

        r = summary["ratios"]["regulation"][view]
        for alloc in ("dad-constant", "dad-fading"):
            a, b = get(reg["single"], "rms_error_steady_rad"), get(reg[alloc], "rms_error_steady_rad")
            assert r[f"rms_error_steady_rad_single_over_{alloc}"] == pytest.approx(a / b)
            for key in ("settling_time_2pct_s", "settling_time_5pct_s"):
                a, b = get(reg["single"], key), get(reg[alloc], key)
                expected = None if a is None or not b else pytest.approx(a / b)
                assert r[f"{key}_single_over_{alloc}"] == expected
        t = summary["ratios"]["tracking"][view]
        for key in ("rms_error_steady_rad", "copper_loss_j"):
            assert t[f"{key}_fading_over_constant"] == pytest.approx(
                get(trk["dad-fading"], key) / get(trk["dad-constant"], key)
            )


def test_tracking_demand_exceeds_twice_the_preload(compare_run, default_cfg: Config) -> None:  # type: ignore[no-untyped-def]
    summary, _ = compare_run
    tau_g = default_cfg.control.preload_nm
    for m in summary["tracking"].values():
        # the scenario's premise: most of the run is spent above 2·τ_g ...
        assert m["demand_over_twice_preload_fraction"] > 0.5
        assert m["p99_abs_tau_d_nm"] > 2 * tau_g
        # ... and far from the current limit
        assert m["truth"]["drive_current_limited_time_s"] == 0.0
    # the regulation step asks for that much only while it settles: far less of the run
    for alloc, m in summary["regulation"].items():
        frac = summary["tracking"][alloc]["demand_over_twice_preload_fraction"]
        assert m["demand_over_twice_preload_fraction"] < 0.5 * frac


def test_compare_one_scenario_and_its_table(tmp_path: Path) -> None:
    res = _cli("compare", "--duration", "3", "--scenario", "tracking", "--no-plots", "--out", str(tmp_path))
    assert res.returncode == 0, res.stderr
    text = res.stdout
    assert "== tracking ==" in text and "== regulation ==" not in text
    header = next(line for line in text.splitlines() if "single drive" in line)
    assert "D-AD (constant preload)" in header and "D-AD (fading preload)" in header
    assert all(len(line) <= 110 for line in text.splitlines() if not line.startswith("wrote"))
    summary = json.loads((tmp_path / "compare.metrics.json").read_text())
    assert set(summary) == {"tracking", "ratios"}


@pytest.mark.parametrize("allocation", ALLOCS)
def test_simulate_any_allocation_reports_truth(tmp_path: Path, allocation: str) -> None:
    res = _cli("simulate", "--allocation", allocation, "--duration", "2", "--json", "--out", str(tmp_path))
    assert res.returncode == 0, res.stderr
    m = json.loads(res.stdout)
    assert m["allocation"] == allocation
    assert set(METRIC_KEYS) <= set(m["truth"])
    series = np.load(tmp_path / f"{allocation}.npz")
    # the truth section is computed from the recorded true state at the sampling instants
    e = series["true_theta"] - series["r"]
    steady = series["t"] >= 0.5 * series["t"][-1]
    np.testing.assert_allclose(m["truth"]["rms_error_steady_rad"], math.sqrt(np.mean(e[steady] ** 2)))
    for name in ("torques", "position"):
        assert (tmp_path / f"{allocation}.{name}.png").stat().st_size > 0
