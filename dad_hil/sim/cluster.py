"""Running many independent tasks -- sweep points, log analyses -- serially or on Dask.

The engine behind ``dad-hil sweep`` and ``dad-hil analyze --scheduler/--workers``
(docs/design.md §8). Work goes out as plain dictionaries (a config as :func:`~dad_hil.config.to_dict`
gives it, a log's path) and comes back as plain rows, so that a worker needs nothing but an
installed dad-hil, and a remote cluster (``--scheduler tcp://host:8786``) runs exactly what a
:class:`~distributed.LocalCluster` runs on this machine.

- Dask (``dask[distributed]``, the ``sweep`` extra) is imported only when a cluster is used.
  Without it :func:`run_tasks` runs in this process, one task after the other, unless a
  scheduler or a worker count was asked for: then :class:`~dad_hil.errors.UsageError` says how
  to install it.
- A :class:`~distributed.LocalCluster` is processes with one thread each (numba kernels hold
  the GIL only while they start; separate processes run them truly in parallel), sized to the
  machine, on 127.0.0.1 with the dashboard off.
- Every worker compiles (or loads from numba's disk cache) the kernels once, in a worker plugin
  (:class:`dad_hil.sim._dask_plugin.WarmUp`) run when it joins, not in the first task it gets.
- Results are yielded as they complete, with their task's index; the callers sort by it, so a
  table does not depend on the number of workers or on their timing.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable, Generator, Mapping, Sequence
from typing import Any

from dad_hil.errors import DadHilError, UsageError

__all__ = [
    "INSTALL_HINT",
    "ProgressLine",
    "analyze_task",
    "analyze_tasks",
    "dask_available",
    "log_row",
    "lost_log_report",
    "run_tasks",
    "warm_up",
]

INSTALL_HINT = "pip install 'dad-hil[sweep]'"
"""How to get the optional engine (``dask[distributed]``)."""

Task = dict[str, Any]
TaskFn = Callable[[Task], Any]


def dask_available() -> bool:
    """Whether ``dask.distributed`` can be imported (the ``sweep`` extra is installed)."""
    try:
        import distributed  # noqa: F401
    except ImportError:
        return False
    return True


def warm_up() -> None:
    """Compile (or load from numba's disk cache) the simulator's and the metrics' kernels: one
    very short run per allocation on the shipped rig. The kernels are typed by their argument
    types, not by the config's values, so this covers every task a sweep sends."""
    from dad_hil.config import load_config
    from dad_hil.control.allocations import ALLOCATIONS
    from dad_hil.sim.studies import simulate_run

    cfg = load_config()
    for alloc in ALLOCATIONS:
        simulate_run(cfg, alloc, 0.05)


class ProgressLine:
    """Progress of ``total`` tasks on stderr: a bar on a terminal, else one line per 10 %."""

    def __init__(self, label: str, total: int, stream: Any = None) -> None:
        from dad_hil.sim.offline import progress_bar

        self.label = label
        self.total = max(total, 1)
        self.done = 0
        self._out = stream if stream is not None else sys.stderr
        self._bar = progress_bar(f"{label} ({total} runs)", self._out)
        self._next_tenth = 1

    def step(self) -> None:
        """One more task finished."""
        self.done += 1
        frac = self.done / self.total
        if self._bar is not None:
            self._bar(frac)
            return
        if frac * 10 >= self._next_tenth:
            while frac * 10 >= self._next_tenth:
                self._next_tenth += 1
            print(
                f"{self.label}: {frac * 100:.0f} % ({self.done}/{self.total} runs)",
                file=self._out,
                flush=True,
            )


def _need_dask(what: str) -> None:
    if not dask_available():
        raise UsageError(f"{what} needs Dask, which is not installed: {INSTALL_HINT}")


def _local_cluster(workers: int | None) -> Any:
    """A LocalCluster of ``workers`` processes (default: one per core), 1 thread each, on 127.0.0.1."""
    from distributed import LocalCluster

    n = workers or os.cpu_count() or 1
    return LocalCluster(
        n_workers=n,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
        # the scheduler's HTTP server (health, metrics) on a free port of 127.0.0.1, not :8787
        scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
        silence_logs=logging.ERROR,
    )


def _client(scheduler: str | None, workers: int | None) -> tuple[Any, Any]:
    """(client, cluster or None): connected to ``scheduler``, or to a new LocalCluster."""
    from distributed import Client

    if scheduler is None:
        cluster = _local_cluster(workers)
        return Client(cluster), cluster
    try:
        return Client(scheduler, timeout="10s"), None
    except (OSError, TimeoutError, ValueError) as exc:
        raise DadHilError(f"--scheduler {scheduler}: cannot connect: {' '.join(str(exc).split())}") from None


def _register_warm_up(client: Any) -> None:
    from dad_hil.sim._dask_plugin import WarmUp

    client.register_plugin(WarmUp(), name=WarmUp.name)


def run_tasks(
    fn: TaskFn,
    tasks: Sequence[Task],
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    progress: ProgressLine | None = None,
    on_error: Callable[[Task, BaseException], Any] | None = None,
) -> Generator[tuple[int, Any], None, None]:
    """Yield ``(index, fn(tasks[index]))`` as the tasks complete (any order).

    ``scheduler`` (an address such as ``tcp://127.0.0.1:8786``) runs them on that cluster;
    ``workers`` on a new LocalCluster of that many processes; neither, on a LocalCluster sized
    to the machine when Dask is installed and there is more than one task and one core, else in
    this process. ``fn`` must be importable on the workers (a module-level function of dad-hil)
    and must not raise for a task's own failure (return its error in the result instead);
    ``on_error(task, exception)`` gives the result of a task the cluster lost (its worker died),
    so that one lost task is one failed row, not a lost sweep (without it, that raises).

    Stopping the generator early (Ctrl-C while it is consumed) cancels what is still pending
    and closes the cluster it started.
    """
    if scheduler is not None or workers is not None:
        _need_dask("--scheduler" if scheduler is not None else "--workers")
    local_parallel = min(len(tasks), os.cpu_count() or 1) > 1 and dask_available()
    if scheduler is None and workers is None and not local_parallel:
        yield from _run_here(fn, tasks, progress)
        return
    if scheduler is None and workers is None:
        workers = min(len(tasks), os.cpu_count() or 1)
    yield from _run_on_dask(fn, tasks, scheduler, workers, progress, on_error)


def _run_here(
    fn: TaskFn, tasks: Sequence[Task], progress: ProgressLine | None
) -> Generator[tuple[int, Any], None, None]:
    for i, task in enumerate(tasks):
        yield i, fn(task)
        if progress is not None:  # after the caller took it, as on the cluster
            progress.step()


def _run_on_dask(
    fn: TaskFn,
    tasks: Sequence[Task],
    scheduler: str | None,
    workers: int | None,
    progress: ProgressLine | None,
    on_error: Callable[[Task, BaseException], Any] | None,
) -> Generator[tuple[int, Any], None, None]:
    from distributed import as_completed

    client, cluster = _client(scheduler, workers)
    futures: list[Any] = []
    try:
        _register_warm_up(client)
        # pure=False: two equal tasks (a repeated grid value) are still two rows
        futures = client.map(fn, list(tasks), pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        for future in as_completed(futures):
            try:
                result = future.result()
            except Exception as exc:  # the task's worker died (KilledWorker), or it could not run there
                if on_error is None:
                    raise
                result = on_error(tasks[index[future.key]], exc)
            yield index[future.key], result
            # After the caller took the result: a progress line is never ahead of what is kept
            # (a Ctrl-C right after it keeps the row it counted).
            if progress is not None:
                progress.step()
    finally:
        pending = [f for f in futures if not f.done()]
        if pending:
            client.cancel(pending)
        client.close()
        if cluster is not None:
            cluster.close()


# --- analyze on a cluster ------------------------------------------------------------------------


def analyze_task(task: Task) -> dict[str, Any]:
    """Analyse one log (a dictionary of :func:`analyze_tasks`) on a worker; its report.

    Output folders are the worker's: on a remote cluster they must be a filesystem the workers
    share with the client.
    """
    from pathlib import Path

    from dad_hil.config import parse_config
    from dad_hil.logs.analysis import OutputOptions, analyze_one

    cfg = parse_config(task["config"], source=task["source"])
    outputs = OutputOptions(
        Path(task["plot_dir"]) if task["plot_dir"] else None,
        Path(task["out_dir"]) if task["out_dir"] else None,
        task["series_format"],
        task["prefix"],
    )
    return analyze_one(task["path"], cfg, task["allocation"], outputs, None, task["strict"])


def analyze_tasks(
    paths: Sequence[str],
    cfg: Any,
    *,
    allocation: str | None,
    plot_dir: Any,
    out_dir: Any,
    series_format: str,
    strict: bool,
) -> list[Task]:
    """One plain dictionary per log (the config as a plain dict, the folders as strings)."""
    from dad_hil.config import to_dict
    from dad_hil.logs.analysis import _prefixes

    raw = to_dict(cfg)
    return [
        {
            "path": path,
            "config": raw,
            "source": cfg.source,
            "allocation": allocation,
            "plot_dir": str(plot_dir) if plot_dir is not None else None,
            "out_dir": str(out_dir) if out_dir is not None else None,
            "series_format": series_format,
            "prefix": prefix,
            "strict": strict,
        }
        for path, prefix in zip(paths, _prefixes(paths), strict=True)
    ]


def lost_log_report(task: Task, exc: BaseException) -> dict[str, Any]:
    """The report of a log whose task the cluster lost: unusable, with the reason."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return {
        "log": {"path": task["path"]},
        "error": f"lost on the cluster: {type(exc).__name__}: {text}",
        "fatal": True,
    }


def log_row(report: Mapping[str, Any]) -> dict[str, Any]:
    """One analysed log as a table row: ``log``, ``error``, then the measured metric columns of a
    sweep's row (a log holds no plant truth)."""
    from dad_hil.sim.sweeps import row_of_metrics

    metrics = row_of_metrics({k: v for k, v in report.items() if k != "truth"})
    measured = {k: v for k, v in metrics.items() if not k.startswith("truth.")}
    return {"log": report["log"]["path"], "error": report.get("error"), **measured}
