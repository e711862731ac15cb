"""The figures, checked by what they are drawn from (matplotlib Agg): which artists, their labels,
their visibility and order, the axis units; the CSV columns' units; check-config's pendulum time."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dad_hil import cli
from dad_hil.config import Config, rig_summary
from dad_hil.results.output import write_series
from dad_hil.results.plots import bus_load_figure, error_comparison_figure, position_figure, torque_figure
from dad_hil.sim.studies import SimRun, simulate_run


@pytest.fixture(scope="module")
def runs() -> dict[str, SimRun]:
    from dad_hil.config import load_config

    cfg = load_config()
    return {a: simulate_run(cfg, a, 2.0) for a in ("single", "dad-constant", "dad-fading")}


def _lines(ax: Any) -> dict[str, Any]:
    return {line.get_label(): line for line in ax.get_lines()}


def _every_axis_has_units(fig: Any) -> None:
    for ax in fig.axes:
        for label in (ax.get_xlabel(), ax.get_ylabel()):
            assert "[" in label and "]" in label, f"{ax.get_title()!r}: axis label {label!r} has no unit"


def test_torque_figure_shows_tau1_tau2_and_net_as_separate_visible_lines(runs: dict[str, SimRun]) -> None:
    fig = torque_figure(runs["dad-constant"].series, "t")
    top = _lines(fig.axes[0])
    net, tau1, tau2 = top["net τ_d = τ₁ + τ₂"], top["drive 1 τ₁"], top["drive 2 τ₂ (anti-drive)"]
    for line in (net, tau1, tau2):
        assert line.get_visible() and len(line.get_xdata()) == len(runs["dad-constant"].series["t"])
    # The net torque is beneath the drives and thinner, so its chatter cannot cover them.
    assert net.get_zorder() < tau1.get_zorder() < tau2.get_zorder()
    assert net.get_linewidth() < tau1.get_linewidth()
    np.testing.assert_array_equal(tau1.get_ydata(), runs["dad-constant"].series["tau1_cmd"])
    assert [t.get_text() for t in fig.legends[0].get_texts()] == list(top)
    _every_axis_has_units(fig)


def test_single_drive_torque_figure_shows_tau1(runs: dict[str, SimRun]) -> None:
    fig = torque_figure(runs["single"].series, "t")
    lines = fig.axes[0].get_lines()
    assert [line.get_label() for line in lines] == ["drive 1 τ₁ = net τ_d (single drive)"]
    assert lines[0].get_visible()
    np.testing.assert_array_equal(lines[0].get_ydata(), runs["single"].series["tau1_cmd"])


def test_position_figure_with_constant_reference_does_not_repeat_the_angle(runs: dict[str, SimRun]) -> None:
    s = runs["dad-constant"].series
    assert np.all(s["r"] == s["r"][0])  # the default step at t = 0: r constant
    fig = position_figure(s, "t")
    assert len(fig.axes) == 2
    steady = fig.axes[1]
    assert steady.get_ylabel() == "error θ − r [mrad]" and "steady-state" in steady.get_title()
    enc = _lines(steady)["encoder"]
    window = s["t"] >= s["t"][0] + 0.5 * (s["t"][-1] - s["t"][0])
    np.testing.assert_allclose(enc.get_ydata(), (s["theta"] - s["r"])[window] * 1e3)
    assert "plant truth" in _lines(steady)
    _every_axis_has_units(fig)


def test_position_figure_with_moving_reference_has_the_error_panel_too(runs: dict[str, SimRun]) -> None:
    s = dict(runs["single"].series)
    s["r"] = 0.01 * np.sin(s["t"])
    fig = position_figure(s, "t")
    assert [ax.get_title() for ax in fig.axes][1:] == [
        "tracking error",
        "steady-state error (second half of the run)",
    ]
    _every_axis_has_units(fig)


def test_error_comparison_names_the_allocations_for_people(runs: dict[str, SimRun]) -> None:
    fig = error_comparison_figure([(a, r.series) for a, r in runs.items()], "t")
    assert [t.get_text() for t in fig.legends[0].get_texts()] == [
        "single drive",
        "D-AD (constant preload)",
        "D-AD (fading preload)",
    ]
    assert fig.axes[1].get_ylabel().endswith("[mrad]")
    _every_axis_has_units(fig)


def test_bus_load_figure_drops_the_partial_bin_and_labels_the_period() -> None:
    bins = {
        "t": np.array([0.0, 0.5, 1.0]),
        "nominal": np.array([0.5, 0.5, 0.1]),
        "worst_case": np.full(3, 0.6),
    }
    sync = (np.array([0.001, 0.002]), np.array([0.001, 0.001]))
    fig = bus_load_figure(bins, 0.5, 1.2, sync, 0.001, "t")  # 1.2 s: two whole bins, a partial third
    steps = [p for p in fig.axes[0].patches if p.get_label() == "nominal (no stuffing)"]
    assert len(steps) == 1
    np.testing.assert_array_equal(steps[0].get_data().values, [50.0, 50.0])  # not the 10 % artefact
    np.testing.assert_array_equal(steps[0].get_data().edges, [0.0, 0.5, 1.0])
    assert "nominal period 1 ms" in _lines(fig.axes[1])
    _every_axis_has_units(fig)


def test_csv_columns_carry_their_units(runs: dict[str, SimRun], tmp_path: Path) -> None:
    path = write_series(runs["single"].series, tmp_path / "s", "csv")
    with path.open(encoding="utf-8") as fh:
        header = next(csv.reader(fh))
    assert header[:4] == ["t_s", "r_rad", "theta_rad", "error_rad"]
    assert {"omega_est_rad_s", "tau1_cmd_nm", "i1_meas_a", "true_theta_rad", "true_gap_open_fraction"} <= set(
        header
    )
    np.testing.assert_allclose(
        np.loadtxt(path, delimiter=",", skiprows=1)[:, 2], runs["single"].series["theta"], rtol=1e-8
    )


def test_check_config_gives_an_inverted_pendulum_its_unstable_time_constant(
    default_cfg: Config, capsys: pytest.CaptureFixture[str]
) -> None:
    p = default_cfg.rig.pendulum
    summary = rig_summary(default_cfg)
    assert "small_angle_period_s" not in summary
    j, mgl = p.inertia_kgm2, p.mass_kg * 9.80665 * p.com_distance_m
    assert summary["unstable_time_constant_s"] == pytest.approx(1 / np.sqrt(mgl / j))
    assert cli.main(["check-config", "--set", "rig.pendulum.configuration=hanging", "--json"]) == 0
    out = capsys.readouterr().out
    assert "small_angle_period_s" in out and "unstable_time_constant_s" not in out
