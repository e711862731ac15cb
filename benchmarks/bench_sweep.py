"""Sweep throughput on Dask: 1 and 2 workers against a bare loop of the same simulations.

Run:  python benchmarks/bench_sweep.py [--tasks 16] [--duration 60] [--allocation dad-constant]

The tasks are the rows of a one-key grid (``rig.gear.backlash_deg`` over ``--tasks`` values,
one allocation), ``--duration`` rig seconds each, planned by :func:`dad_hil.sim.sweeps.plan_sweep`
exactly as ``dad-hil sweep`` plans them.

1. **Bare loop**: :func:`~dad_hil.sim.sweeps.run_sweep_task` on each task, one after the other,
   in this process (kernels compiled beforehand): the cost of the simulations themselves.
2. **Dask, 1 and 2 workers**: a LocalCluster of that many processes (1 thread each) started
   and warmed up outside the timing, then the same tasks through
   :func:`dad_hil.sim.cluster.run_tasks`, timed from the call to the last row (client
   connection, shipping, scheduling and gathering included). Throughput = simulated rig
   seconds per wall second; the per-task overhead is (1-worker wall − bare wall) / tasks.
3. **A 1 000-point grid** (3 allocations, ``--duration`` each) extrapolated from the 2-worker
   throughput plus the measured fixed cost of starting and warming a 2-worker cluster.

Each timing is the best of ``--repeat``. The figures depend on what else runs on the machine:
compare ratios taken in the same run, and quote the load (``os.getloadavg``) with them.
"""

from __future__ import annotations

import argparse
import os
import time

from distributed import LocalCluster

from dad_hil.config import load_config
from dad_hil.control.allocations import Allocation
from dad_hil.sim.cluster import run_tasks, warm_up
from dad_hil.sim.sweeps import plan_sweep, run_sweep_task


def timed_task(task: dict) -> tuple[dict, float, float]:
    """:func:`run_sweep_task` with its own wall and CPU time (measured where it runs)."""
    t0, c0 = time.perf_counter(), time.process_time()
    row = run_sweep_task(task)
    return row, time.perf_counter() - t0, time.process_time() - c0


def _tasks(n: int, duration: float, allocation: str) -> list[dict]:
    cfg = load_config()
    values = [round(0.25 + 1.75 * i / max(n - 1, 1), 4) for i in range(n)]
    grid = [("rig.gear.backlash_deg=...", "rig.gear.backlash_deg", values)]
    return plan_sweep(cfg, grid, allocations=(Allocation(allocation),), duration_s=duration).tasks()


def _bare(tasks: list[dict], repeat: int) -> tuple[float, float]:
    """(best wall, CPU of that round) of the plain loop."""
    best, cpu = float("inf"), 0.0
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        rows = [run_sweep_task(t) for t in tasks]
        wall = time.perf_counter() - t0
        if wall < best:
            best, cpu = wall, time.process_time() - c0
        assert all(r["error"] is None for r in rows)
    return best, cpu


def _on_cluster(tasks: list[dict], workers: int, repeat: int) -> tuple[float, float, float, float]:
    """(best wall of the tasks, the CPU the tasks took on the workers in that round, the wall they
    took there, the wall of starting and warming the cluster)."""
    t0 = time.perf_counter()
    with LocalCluster(
        n_workers=workers,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
        scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
    ) as cluster:
        # one round of tiny tasks: the workers have joined and run the warm-up plugin
        list(
            run_tasks(
                run_sweep_task,
                [{**t, "duration_s": 0.05} for t in tasks[:workers]],
                scheduler=cluster.scheduler_address,
            )
        )
        start = time.perf_counter() - t0
        best, cpu, inside = float("inf"), 0.0, 0.0
        for _ in range(repeat):
            t1 = time.perf_counter()
            out = [r for _, r in run_tasks(timed_task, tasks, scheduler=cluster.scheduler_address)]
            wall = time.perf_counter() - t1
            if wall < best:
                best, cpu, inside = wall, sum(c for _, _, c in out), sum(w for _, w, _ in out)
            assert len(out) == len(tasks) and all(r["error"] is None for r, _, _ in out)
    return best, cpu, inside, start


def main() -> None:
    """Print the figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", type=int, default=16)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--allocation", default="dad-constant")
    ap.add_argument("--repeat", type=int, default=2)
    a = ap.parse_args()
    tasks = _tasks(a.tasks, a.duration, a.allocation)
    warm_up()
    rig_s = a.tasks * a.duration
    print(
        f"{a.tasks} tasks of {a.duration:g} s rig time ({a.allocation}); load average before: {os.getloadavg()}"
    )
    bare, bare_cpu = _bare(tasks, a.repeat)
    print(
        f"bare loop      : {bare:7.2f} s wall, {rig_s / bare:7.0f} rig-s per wall-s ({bare / a.tasks * 1e3:.0f} ms"
        f" per task); CPU {bare_cpu:.2f} s = {rig_s / bare_cpu:.0f} rig-s per CPU-s"
    )
    one, cpu1, in1, start1 = _on_cluster(tasks, 1, a.repeat)
    print(
        f"dask 1 worker  : {one:7.2f} s wall, {rig_s / one:7.0f} rig-s per wall-s; overhead vs bare "
        f"{(one - bare) / a.tasks * 1e3:+.1f} ms per task ({(one / bare - 1) * 100:+.1f} %); in the tasks: "
        f"{in1:.2f} s wall, CPU {cpu1:.2f} s ({(cpu1 / bare_cpu - 1) * 100:+.1f} % vs bare CPU); outside them "
        f"{(one - in1) / a.tasks * 1e3:.1f} ms per task; cluster start + warm-up {start1:.1f} s"
    )
    two, cpu2, _, start2 = _on_cluster(tasks, 2, a.repeat)
    print(
        f"dask 2 workers : {two:7.2f} s wall, {rig_s / two:7.0f} rig-s per wall-s; speed-up over 1 worker "
        f"{one / two:.2f}x; in the tasks CPU {cpu2:.2f} s; cluster start + warm-up {start2:.1f} s"
    )
    per_run = two / a.tasks
    grid_s = start2 + 3000 * per_run
    print(
        f"1 000-point grid x 3 allocations = 3 000 runs of {a.duration:g} s on 2 workers, extrapolated: "
        f"{grid_s:.0f} s ({grid_s / 60:.1f} min) = start {start2:.1f} s + 3 000 x {per_run * 1e3:.0f} ms "
        f"(the per-run cost of {a.allocation}; single runs faster)"
    )
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
