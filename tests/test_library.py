"""The library API behind the commands: each result equals what its command prints or writes.

``dad_hil.sim.studies`` (simulate_run, compare, sweep), ``dad_hil.logs.analysis.analyze``,
``dad_hil.logs.controller_check.check_controller``, ``dad_hil.config.rig_summary`` and the one
output-folder writer ``dad_hil.results.output.write_run``. Real runs and real recorded logs.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from dad_hil.config import Config, rig_summary
from dad_hil.control.allocations import ALLOCATIONS, Allocation
from dad_hil.logs.analysis import AnalyzeResult, analyze
from dad_hil.logs.controller_check import check_controller
from dad_hil.results.metrics import METRIC_KEYS, TRUTH_EXTRA_KEYS
from dad_hil.results.output import json_safe, write_run
from dad_hil.sim.studies import HEADLINE, SimRun, compare, simulate_run, sweep


def _cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "dad_hil", *args], capture_output=True, text=True, timeout=600, cwd=cwd
    )


def _json(obj: Any) -> Any:
    """What the CLI's strict JSON of ``obj`` reads back as."""
    return json.loads(json.dumps(json_safe(obj), allow_nan=False))


def test_simulate_run_is_what_simulate_prints(default_cfg: Config, tmp_path: Path) -> None:
    run = simulate_run(default_cfg, "single", 2.0)
    assert isinstance(run, SimRun) and run.allocation is Allocation.SINGLE
    assert set(METRIC_KEYS) <= set(run.measured) and "truth" not in run.measured
    assert set(METRIC_KEYS) | set(TRUTH_EXTRA_KEYS) <= set(run.truth)
    assert len(run.series["t"]) == 2000 and "true_theta" in run.series
    res = _cli(
        "simulate",
        "--allocation",
        "single",
        "--duration",
        "2",
        "--json",
        "--no-plots",
        "--out",
        str(tmp_path),
    )
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout) == _json(run.metrics)
    assert json.loads((tmp_path / "single.metrics.json").read_text()) == _json(run.metrics)


def test_compare_d_ad_settles_where_the_single_drive_does_not_in_truth(default_cfg: Config) -> None:
    result = compare(default_cfg, ["regulation"], 12.0)
    assert list(result.scenarios) == ["regulation"]
    sc = result.scenarios["regulation"]
    assert list(sc.runs) == list(ALLOCATIONS)
    single = sc.runs[Allocation.SINGLE].truth
    # The single drive hunts in its backlash: it never stays inside the 2 % band.
    assert single["settling_time_2pct_s"] is None
    for alloc in (Allocation.DAD_CONSTANT, Allocation.DAD_FADING):
        dad = sc.runs[alloc].truth
        assert dad["settling_time_2pct_s"] is not None
        assert dad["settling_time_5pct_s"] < single["settling_time_5pct_s"]
        assert dad["rms_error_steady_rad"] < single["rms_error_steady_rad"]
        ratio = sc.ratios["truth"][f"settling_time_5pct_s_single_over_{alloc}"]
        assert ratio == single["settling_time_5pct_s"] / dad["settling_time_5pct_s"]
    report = result.report()
    assert set(report) == {"regulation", "ratios"}
    assert report["regulation"] == {a.value: r.metrics for a, r in sc.runs.items()}


def test_sweep_points_are_the_headline_of_simulate_run(default_cfg: Config) -> None:
    result = sweep(default_cfg, [("rig.gear.backlash_deg", [0.5, 1.0])], [Allocation.SINGLE], 1.0)
    assert result.keys == ["rig.gear.backlash_deg"] and result.allocations == [Allocation.SINGLE]
    assert [p.point for p in result.points] == [
        {"rig.gear.backlash_deg": 0.5},
        {"rig.gear.backlash_deg": 1.0},
    ]
    for p in result.points:
        run = simulate_run(default_cfg.with_changes(**p.point), Allocation.SINGLE, 1.0)
        headline = p.metrics[Allocation.SINGLE]
        assert {k: headline[k] for k in HEADLINE} == {k: run.metrics[k] for k in HEADLINE}
        assert headline["truth"] == {k: run.truth[k] for k in HEADLINE}
    rows = result.report()["rows"]
    assert rows[1] == {
        "point": {"rig.gear.backlash_deg": 1.0},
        "single": result.points[1].metrics[Allocation.SINGLE],
    }


@pytest.fixture(scope="module")
def recorded_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real ``.log`` recorded by ``dad-hil run`` against the lockstep emulator."""
    where = tmp_path_factory.mktemp("recorded")
    res = _cli("run", "--lockstep", "--duration", "2", "--log", "rec.log", "--json", cwd=where)
    assert res.returncode == 0, res.stderr
    return where / "rec.log"


def test_analyze_of_a_recorded_log_equals_the_cli_json(
    default_cfg: Config, recorded_log: Path, tmp_path: Path
) -> None:
    result = analyze([recorded_log], default_cfg, out_dir=tmp_path)
    assert isinstance(result, AnalyzeResult) and not result.failed
    assert result.usable == result.reports and len(result.reports) == 1
    report = result.report()
    assert isinstance(report, dict) and report["cycles"] == 2000
    cli_out = tmp_path / "cli"
    res = _cli("analyze", str(recorded_log), "--json", "--out", str(cli_out), "--no-plots")
    assert res.returncode == 0, res.stderr
    cli = json.loads(res.stdout)
    # The same report, but for where each wrote its files.
    written = [str(tmp_path / f"rec{suffix}") for suffix in (".npz", "-busload.npz", ".metrics.json")]
    assert report.pop("written") == written
    assert cli.pop("written") == [str(cli_out / Path(w).name) for w in written]
    assert cli == _json(report)


def test_check_controller_reproduces_a_recorded_run(default_cfg: Config, recorded_log: Path) -> None:
    check = check_controller(recorded_log, default_cfg)
    assert check.passed and check.cycles == 2000 and check.setpoints_compared == 4000


def test_rig_summary_is_what_check_config_prints(default_cfg: Config) -> None:
    assert default_cfg.source is not None
    res = _cli("check-config", default_cfg.source, "--json")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout) == {
        "ok": True,
        **_json(rig_summary(default_cfg)),
        "sources": [default_cfg.source],
    }


def test_write_run_writes_series_extras_metrics_then_figures(default_cfg: Config, tmp_path: Path) -> None:
    run = simulate_run(default_cfg, "single", 0.2)
    plots = tmp_path / "plots"
    plots.mkdir()
    extra = {"t": run.series["t"][:3]}
    paths = write_run(
        "x", run.series, run.metrics, out_dir=tmp_path, series_format="csv",
        extra_series={"busload": extra}, plot_dir=plots, title="test",
    )  # fmt: skip
    assert paths == [
        tmp_path / "x.csv",
        tmp_path / "x-busload.csv",
        tmp_path / "x.metrics.json",
        plots / "x.position.png",
        plots / "x.torques.png",
    ]
    assert all(p.stat().st_size > 0 for p in paths)
    assert json.loads(paths[2].read_text()) == _json(run.metrics)
    assert write_run("y", run.series, run.metrics, out_dir=None) == []
