"""Sweeps and log analyses on Dask: a LocalCluster, and a scheduler started apart (issue #15).

Every run is a second or two of rig time, so the tests stay short; what they check is what the
rows hold (against direct simulate / analyze calls), never how fast anything was.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from dad_hil.config import Config
from dad_hil.control.allocations import Allocation
from dad_hil.errors import UsageError
from dad_hil.logs.analysis import OutputOptions, analyze_one
from dad_hil.loop.run import run_rig
from dad_hil.results.output import json_safe
from dad_hil.results.table import read_table, write_table
from dad_hil.sim import cluster
from dad_hil.sim.studies import simulate_run
from dad_hil.sim.sweeps import metric_columns, parse_sample, plan_sweep, row_of_metrics, run_sweep_task

distributed = pytest.importorskip("distributed")

BACKLASH = "rig.gear.backlash_deg"
MASS = "rig.pendulum.mass_kg"
DURATION_S = 1.5


@pytest.fixture(scope="module")
def local_cluster() -> Iterator[Any]:
    """A LocalCluster of 2 worker processes (1 thread each) on 127.0.0.1, shared by the module."""
    with distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
        scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
    ) as c:
        yield c


def _rows(plan: Any, **where: Any) -> list[dict[str, Any]]:
    done = dict(cluster.run_tasks(run_sweep_task, plan.tasks(), **where))
    return [done[i] for i in range(len(done))]


def _task_prefixes(address: str) -> set[str]:
    """The task names a scheduler has seen (to show the work ran there)."""
    with distributed.Client(address, timeout="10s") as client:
        return set(client.run_on_scheduler(lambda dask_scheduler: list(dask_scheduler.task_prefixes)))


def _sweep_cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "dad_hil", "sweep", *args],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=cwd,
    )


def test_grid_on_a_local_cluster_of_two_workers_equals_direct_simulate_calls(
    default_cfg: Config, local_cluster: Any
) -> None:
    allocs = (Allocation.SINGLE, Allocation.DAD_FADING)
    grid = [(f"{BACKLASH}=0.5,1", BACKLASH, [0.5, 1]), (f"{MASS}=0.2,0.4", MASS, [0.2, 0.4])]
    plan = plan_sweep(default_cfg, grid, allocations=allocs, duration_s=DURATION_S)
    rows = _rows(plan, scheduler=local_cluster.scheduler_address)
    want = []
    for i, (b, m) in enumerate([(0.5, 0.2), (0.5, 0.4), (1, 0.2), (1, 0.4)]):
        c = default_cfg.with_changes(**{BACKLASH: b, MASS: m})
        for a in allocs:
            metrics = simulate_run(c, a, DURATION_S).metrics
            lead = {"point": i, BACKLASH: b, MASS: m, "sample": None, "seed": None, "allocation": a.value}
            want.append({**lead, "error": None, **row_of_metrics(metrics)})
    assert rows == want
    assert list(rows[0]) == plan.columns
    assert "run_sweep_task" in _task_prefixes(local_cluster.scheduler_address)
    # every metric is there in both views, and the views differ (the encoders floor the angle)
    assert all(r["truth.rms_error_steady_rad"] is not None for r in rows)
    assert any(r["gap_open_time_s"] != r["truth.gap_open_time_s"] for r in rows)


def test_monte_carlo_table_is_the_same_on_one_and_two_workers(
    default_cfg: Config, local_cluster: Any, tmp_path: Path
) -> None:
    grid = [(f"{BACKLASH}=0.5,1", BACKLASH, [0.5, 1])]
    samples = [
        parse_sample(f"{MASS}=uniform(0.2,0.4)"),
        parse_sample("control.preload_nm=loguniform(0.05,0.2)"),
    ]
    plan = plan_sweep(default_cfg, grid, samples, 2, 7, (Allocation.DAD_CONSTANT,), DURATION_S)
    again = plan_sweep(default_cfg, grid, samples, 2, 7, (Allocation.DAD_CONSTANT,), DURATION_S)
    assert [p.values for p in plan.points] == [p.values for p in again.points]
    # the same draws at each grid point (common random numbers)
    assert plan.points[0].values[MASS] == plan.points[2].values[MASS] != plan.points[1].values[MASS]
    one = _rows(plan, workers=1)
    two = _rows(plan, scheduler=local_cluster.scheduler_address)
    assert one == two and len(one) == 4
    assert [r["seed"] for r in one] == [7] * 4 and [r["sample"] for r in one] == [0, 1, 0, 1]
    a = read_table(write_table(one, plan.columns, tmp_path / "one"))
    b = read_table(write_table(two, plan.columns, tmp_path / "two"))
    assert a == b and a[1][MASS] == one[1][MASS]


def test_a_failing_point_is_a_row_with_its_error_and_the_others_are_there(
    local_cluster: Any, tmp_path: Path
) -> None:
    # zero preload: fine for the single drive, refused by the simulator for D-AD;
    # normal(0.1, 0.3) draws some negative masses, which the config refuses
    res = _sweep_cli(
        "control.allocation=single",
        "control.preload_nm=0,0.1",
        "--sample",
        f"{MASS}=normal(0.1,0.3)",
        "--n",
        "3",
        "--seed",
        "4",
        "--allocation",
        "single,dad-constant",
        "--duration",
        "1",
        "--scheduler",
        local_cluster.scheduler_address,
        "--out",
        str(tmp_path),
        "--json",
    )
    assert res.returncode == 0, res.stderr
    rows = read_table(next(tmp_path.glob("sweep.*[tv]")))
    assert len(rows) == 2 * 3 * 2
    for r in rows:
        negative = r[MASS] <= 0
        dad_at_zero = r["control.preload_nm"] == 0 and r["allocation"] == "dad-constant"
        if negative:
            assert "rig.pendulum.mass_kg" in r["error"]
        elif dad_at_zero:
            assert "control.preload_nm: must be > 0 for allocation dad-constant" in r["error"]
        else:
            assert r["error"] is None and r["truth.rms_error_steady_rad"] is not None
        if r["error"] is not None:
            assert all(r[c] is None for c in metric_columns())
    assert any(r[MASS] <= 0 for r in rows) and any(r["error"] is None for r in rows)
    failed = sum(r["error"] is not None for r in rows)
    assert f"dad-hil: note: {failed} of 12 runs failed" in res.stderr
    out = json.loads(res.stdout)
    assert [e["sample"] for e in out["rows"]] == [0, 1, 2, 0, 1, 2]
    assert (tmp_path / "sweep.distributions.png").stat().st_size > 0


def _wait_for_file(path: Path, proc: subprocess.Popen[str], timeout_s: float = 120.0) -> None:
    for _ in range(int(timeout_s * 10)):
        if path.exists() and path.stat().st_size > 0:
            return
        assert proc.poll() is None, "the dask scheduler exited"
        time.sleep(0.1)
    raise AssertionError(f"{path} never appeared")


def test_a_sweep_runs_on_a_scheduler_started_apart(tmp_path: Path) -> None:
    file = tmp_path / "scheduler.json"
    dask = [sys.executable, "-m", "dask"]
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "text": True}
    procs: list[subprocess.Popen[str]] = []
    try:
        sched = subprocess.Popen(
            [
                *dask,
                "scheduler",
                "--host",
                "127.0.0.1",
                "--port",
                "0",
                "--no-dashboard",
                "--scheduler-file",
                str(file),
            ],
            **quiet,  # type: ignore[call-overload]
        )
        procs.append(sched)
        _wait_for_file(file, sched)
        address = json.loads(file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        worker = [*dask, "worker", address, "--nthreads", "1", "--host", "127.0.0.1", "--no-dashboard"]
        procs.append(subprocess.Popen(worker, **quiet))  # type: ignore[call-overload]
        with distributed.Client(address, timeout="30s") as client:
            client.wait_for_workers(1, timeout=120)
        res = _sweep_cli(
            f"{BACKLASH}=0.5,1", "--allocation", "single", "--duration", "1", "--scheduler", address, "--json"
        )
        assert res.returncode == 0, res.stderr
        out = json.loads(res.stdout)
        assert [r["point"][BACKLASH] for r in out["rows"]] == [0.5, 1]
        assert all(r["single"]["truth"]["rms_error_steady_rad"] is not None for r in out["rows"])
        assert "run_sweep_task" in _task_prefixes(address)
        with distributed.Client(address, timeout="10s") as client:
            plugins = client.run_on_scheduler(lambda dask_scheduler: list(dask_scheduler.worker_plugins))
        assert "dad-hil-warm-up" in plugins
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def test_analyze_of_several_logs_on_a_local_cluster_equals_one_by_one(
    default_cfg: Config, local_cluster: Any, tmp_path: Path
) -> None:
    logs = []
    for suffix, alloc in ((".blf", "single"), (".log", "dad-constant")):
        path = tmp_path / f"run-{alloc}{suffix}"
        c = default_cfg.with_changes(**{"control.allocation": alloc})
        result, _ = run_rig(c, lockstep=True, duration=1.0, log=str(path))
        assert result.error is None
        logs.append(str(path))
    tasks = cluster.analyze_tasks(
        logs, default_cfg, allocation=None, plot_dir=None, out_dir=None, series_format="npz", strict=False
    )
    done = dict(cluster.run_tasks(cluster.analyze_task, tasks, scheduler=local_cluster.scheduler_address))
    one_by_one = [analyze_one(p, default_cfg, None, OutputOptions()) for p in logs]
    assert json_safe([done[0], done[1]]) == json_safe(one_by_one)
    assert "analyze_task" in _task_prefixes(local_cluster.scheduler_address)
    # the command: one table row per log, the metrics columns of a sweep's rows
    out = tmp_path / "out"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "dad_hil",
            "analyze",
            *logs,
            "--scheduler",
            local_cluster.scheduler_address,
            "--out",
            str(out),
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr
    got = json.loads(res.stdout)
    for r in got:  # --out: each log's series and metrics, written by the worker
        written = [Path(w) for w in r.pop("written")]
        assert written and all(w.parent == out and w.stat().st_size > 0 for w in written)
    assert json_safe(got) == json_safe(one_by_one)
    rows = read_table(next(out.glob("analyze.*[tv]")))
    assert [r["log"] for r in rows] == logs
    for r, want in zip(rows, one_by_one, strict=True):
        assert r["error"] is None
        assert float(r["rms_error_steady_rad"]) == pytest.approx(want["rms_error_steady_rad"], rel=1e-12)


@pytest.mark.parametrize(
    ("args", "named"),
    [
        ([f"{BACKLASH}=1,-1"], f"sweep argument {BACKLASH}=1,-1: {BACKLASH}: must be"),
        (["rig.gear.colour=1"], "sweep argument rig.gear.colour=1: rig.gear.colour: no such config key"),
        (["rig.gear=1"], "rig.gear: is a section"),
        (["--sample", f"{MASS}=gauss(0.3,0.1)"], f"--sample '{MASS}=gauss(0.3,0.1)': expected KEY=DIST(a,b)"),
        (["--sample", f"{MASS}=uniform(0.4,0.2)"], "the low end must be below the high end"),
        (
            ["--sample", "control.allocation=uniform(0,1)"],
            "--sample control.allocation=uniform(0,1): control.allocation",
        ),
        (["--sample", f"{MASS}=normal(0.3,0.1)", f"{MASS}=0.2,0.3"], "varied twice"),
        ([f"{BACKLASH}=1", "--n", "3"], "--n: Monte-Carlo samples need"),
        ([f"{BACKLASH}=1", "--workers", "0"], "--workers: must be >= 1"),
    ],
)
def test_validation_errors_are_one_line_naming_the_argument(args: list[str], named: str) -> None:
    res = _sweep_cli(*args)
    assert res.returncode in (1, 2), res.stderr  # 2: argparse's own check of --workers
    assert res.stderr.count("\n") == 1, res.stderr
    assert named in res.stderr
    assert "default.yaml" not in res.stderr


def test_without_dask_a_cluster_option_says_how_to_get_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(cluster, "dask_available", lambda: False)
    with pytest.raises(
        UsageError, match=r"--workers needs Dask, which is not installed: pip install 'dad-hil\[sweep\]'"
    ):
        list(cluster.run_tasks(run_sweep_task, [], workers=2))
    # and without one, the tasks run here, one after the other
    assert list(cluster.run_tasks(len, [{"a": 1}, {"a": 1, "b": 2}])) == [(0, 1), (1, 2)]


def test_ctrl_c_keeps_what_finished(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "dad_hil",
            "sweep",
            f"{BACKLASH}=0.25,0.5,0.75,1,1.25,1.5,1.75,2",
            "--allocation",
            "single",
            "--duration",
            "3",
            "--workers",
            "1",
            "--out",
            str(tmp_path),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stderr is not None
        for line in proc.stderr:  # the first progress line: one run has finished
            if line.startswith("sweep: "):
                break
        os.kill(proc.pid, signal.SIGINT)
        err = proc.stderr.read()
        assert proc.wait(timeout=120) == 130, err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    lines = [line for line in err.splitlines() if line.startswith("dad-hil:")]
    assert len(lines) == 1 and lines[0].startswith("dad-hil: interrupted: kept the "), err
    kept = int(lines[0].split("kept the ")[1].split()[0])
    rows = read_table(next(tmp_path.glob("sweep.*[tv]")))
    assert 1 <= kept == len(rows) <= 8
    assert [int(r["point"]) for r in rows] == sorted(int(r["point"]) for r in rows)


def test_a_task_the_cluster_cannot_finish_is_its_row_not_a_lost_sweep(local_cluster: Any) -> None:
    # int({...}) raises on the worker: what a task whose worker died looks like to the client
    tasks = [{"lead": {"point": 0}}, {"lead": {"point": 1}}]
    got = dict(
        cluster.run_tasks(
            int,
            tasks,
            scheduler=local_cluster.scheduler_address,
            on_error=lambda t, e: (t["lead"], type(e).__name__),
        )
    )
    assert got == {0: ({"point": 0}, "TypeError"), 1: ({"point": 1}, "TypeError")}
    with pytest.raises(TypeError):
        list(cluster.run_tasks(int, tasks, scheduler=local_cluster.scheduler_address))


def test_without_pyarrow_the_table_is_csv_with_the_same_cells(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from dad_hil.results import table

    rows = [
        {"point": 0, "k": 0.5, "allocation": "single", "error": None, "m": 1.25, "flag": True},
        {
            "point": 1,
            "k": 1,
            "allocation": "single",
            "error": "sweep point k=1: bad",
            "m": None,
            "flag": False,
        },
    ]
    columns = ["point", "k", "allocation", "error", "m", "flag"]
    monkeypatch.setattr(table, "parquet_available", lambda: False)
    path = table.write_table(rows, columns, tmp_path / "sweep")
    assert path.name == "sweep.csv"
    assert path.read_text().splitlines() == [
        "point,k,allocation,error,m,flag",
        "0,0.5,single,,1.25,true",
        "1,1.0,single,sweep point k=1: bad,,false",  # a column of ints and floats is floats
    ]
    back = table.read_table(path)
    assert back[1]["error"] == "sweep point k=1: bad" and back[1]["m"] is None and back[0]["m"] == "1.25"
