"""``dad-hil analyze``: decode recorded CAN logs into time series, metrics and figures.

Any log python-can reads (``.blf .asc .log .csv .trc .mf4 .db``, by suffix) -- ours from
``dad-hil run --log``, or a capture from candump, PCAN-View or Vector tools. The metrics are
those of ``simulate`` and ``run`` (same JSON keys); for a log of our own they equal what the run
reported. Besides, the report gives frame counts, foreign / malformed / error frames, cycle timing
from the SYNC timestamps, bus load over time, drive states and faults. Pass the run's config
(``--config``): the period, drives, reference and rig facts come from it. Several logs are
analysed in parallel (``--jobs``). A damaged file is analysed around the damage where the format
allows (a damaged line is skipped; ``--strict`` stops at the first one instead), up to it where
not; the report counts and names the damage, the error line says the metrics are of a damaged
log, and the exit status is non-zero.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from dad_hil.commands import _shared, add_command_parser
from dad_hil.logs.analysis import analyze, metric_columns, stderr_progress, summary_lines
from dad_hil.results.metrics import METRIC_KEYS

__all__ = ["add_subparser", "main"]


def add_subparser(sub: Any) -> None:
    """Register ``analyze``."""
    p = add_command_parser(sub, "analyze", __doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("logs", nargs="+", metavar="LOG", help="log files (.blf .asc .log .csv .trc .mf4 ...)")
    _shared.add_config_arg(p)
    _shared.add_allocation_arg(p, "allocation of the run (default: the config's control.allocation)")
    p.add_argument(
        "--json",
        action="store_true",
        help="print only JSON on stdout (one object, or a list for several logs)",
    )
    p.add_argument(
        "--out", metavar="DIR", help="write the series, the metrics JSON and the figures here (default: none)"
    )
    p.add_argument("--no-plots", action="store_true", help="with --out: skip the PNG figures")
    p.add_argument(
        "--plot",
        metavar="DIR",
        help="deprecated: the figures alone here; use --out DIR (which writes them too)",
    )
    _shared.add_series_arg(p, "time-series file format for --out")
    p.add_argument(
        "--strict",
        action="store_true",
        help="stop reading a log at its first damage (default: skip damaged lines and read on)",
    )
    p.add_argument(
        "--jobs",
        "-j",
        type=_shared.positive_int,
        metavar="N",
        help="logs analysed in parallel (default: one per core, at most one per log)",
    )
    # On Dask (the `sweep` extra): each log is one task; --out also gets analyze.parquet|csv.
    _shared.add_cluster_args(p, "analyse")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run ``analyze``."""
    cfg = _shared.load(args)
    if args.plot:
        print(
            "dad-hil: warning: --plot is deprecated; use --out DIR (series, metrics and figures)",
            file=sys.stderr,
        )
    out_dir = _shared.optional_dir(args.out)
    # One --out for everything; the deprecated --plot still sends the figures where it says.
    plot_dir = _shared.optional_dir(args.plot) or (None if args.no_plots else out_dir)
    label = "analyze" if len(args.logs) > 1 else f"analyze {Path(args.logs[0]).name}"
    if args.scheduler is not None or args.workers is not None:
        return _print(args, _on_cluster(args, cfg, plot_dir, out_dir), out_dir, plot_dir)
    result = analyze(
        args.logs,
        cfg,
        jobs=args.jobs,
        allocation=args.allocation,
        plot_dir=plot_dir,
        out_dir=out_dir,
        series_format=args.series,
        progress=stderr_progress(label),
        strict=args.strict,
    )
    return _print(args, result, out_dir, plot_dir)


def _on_cluster(args: argparse.Namespace, cfg: Any, plot_dir: Path | None, out_dir: Path | None) -> Any:
    """The logs analysed on Dask, one task each (docs/design.md §8); the table in ``out_dir``."""
    from dad_hil.errors import UsageError
    from dad_hil.logs.analysis import AnalyzeResult
    from dad_hil.results.table import write_table
    from dad_hil.sim.cluster import (
        ProgressLine,
        analyze_task,
        analyze_tasks,
        log_row,
        run_tasks,
    )

    if args.jobs is not None:
        raise UsageError("--jobs: not with --scheduler/--workers (the cluster's workers run the logs)")
    _shared.check_cluster_args(args)
    tasks = analyze_tasks(
        args.logs,
        cfg,
        allocation=args.allocation,
        plot_dir=plot_dir,
        out_dir=out_dir,
        series_format=args.series,
        strict=args.strict,
    )
    progress = ProgressLine("analyze", len(tasks))
    done = dict(
        run_tasks(analyze_task, tasks, scheduler=args.scheduler, workers=args.workers, progress=progress)
    )
    result = AnalyzeResult([done[i] for i in range(len(tasks))])
    if out_dir is not None:
        rows = [log_row(r) for r in result.reports]
        path = write_table(rows, list(rows[0]), out_dir / "analyze")
        print(f"wrote {path}", file=sys.stderr)
    return result


def _print(args: argparse.Namespace, result: Any, out_dir: Path | None, plot_dir: Path | None) -> int:
    if args.json:
        _shared.print_json(result.report())
    elif result.usable:
        _shared.print_metrics_table(metric_columns(result.usable), METRIC_KEYS)
        for r in result.usable:
            for line in summary_lines(r):
                print(line)
    written = [p for r in result.usable for p in r.get("written", [])]
    if written or out_dir is not None or plot_dir is not None:
        _shared.print_wrote(written, json_mode=args.json)
    for r in result.failed:
        print(f"dad-hil: error: {r['error']}", file=sys.stderr)
    return 1 if result.failed else 0
