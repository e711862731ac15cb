"""``dad-hil sweep KEY=V1,V2,... [--sample KEY=DIST(a,b) --n N --seed S]``: a design study over a
grid of config values and/or Monte-Carlo samples, on Dask.

Example: how the backlash and the pendulum mass change the single drive's hunting and what D-AD
keeps of it, and how robust that is to ±20 % of motor friction::

    dad-hil sweep rig.gear.backlash_deg=0.25,0.5,1,2 rig.pendulum.mass_kg=0.15,0.3,0.45 --duration 60
    dad-hil sweep rig.gear.backlash_deg=0.5,1 --sample rig.motor.coulomb_friction_nm=uniform(0.00024,0.00036) \\
        --n 200 --seed 1 --out study/

Points: the grid's cartesian product (first key slowest), each crossed with ``--n`` samples
(``uniform(low,high)``, ``normal(mean,sd)``, ``loguniform(low,high)``; drawn once from
``--seed``, default 0, the same draws at every grid point), every allocation (``--allocation``
chooses a subset) simulated offline at each. Every key and grid value is validated before
anything runs, and an error names the argument. A point that fails (a sampled value the config
refuses, a D-AD allocation at zero preload, a simulation error) is a row with its error.

Where it runs: with Dask installed (``pip install 'dad-hil[sweep]'``), on a LocalCluster sized
to the machine (``--workers N`` processes, one thread each, on 127.0.0.1), or on an existing
cluster (``--scheduler tcp://host:8786``; its workers need dad-hil installed). Without Dask, in
this process one run after the other. The table is the same either way.

Output: ``--out DIR`` writes ``sweep.parquet`` (``sweep.csv`` without pyarrow): one row per
point and allocation, the keys as columns, ``sample``, ``seed``, ``error``, every metric
measured and in plant truth (``truth.<metric>``), plus ``sweep.metrics.json`` (the JSON below)
and figures: the metrics against the value for one key, heat maps of the plant-truth D-AD /
single ratios over two keys, distributions (ECDF) of the truth metrics for Monte-Carlo. Ctrl-C
keeps what finished: it is written (to ``--out``, or a new ``dad-hil-runs/sweep-*``) and the
exit status is 130. ``--markdown`` prints the grid as a Markdown table of the truth settling
times and steady RMS, ``--json`` the JSON.

JSON: ``{"keys": [...], "allocations": [...], "seed": S, "rows": [{"point": {key: value},
<allocation>: {<headline measured>..., "truth": {<headline truth>...}} or {"error": "..."}}]}``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from dad_hil.commands import _shared, add_command_parser
from dad_hil.control.allocations import ALLOCATIONS, Allocation, parse_allocations
from dad_hil.errors import UsageError
from dad_hil.sim.studies import HEADLINE, parse_assignment

__all__ = ["add_subparser", "main", "markdown_table"]

EXIT_INTERRUPTED = 130

_SHORT = ("settle 2% s", "settle 5% s", "RMS mrad", "cycle mrad", "gap open s", "copper J")
_SCALE = {"rms_error_steady_rad": 1e3, "limit_cycle_amplitude_rad": 1e3}


def _seed(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {n}")
    return n


def add_subparser(sub: Any) -> None:
    """Register ``sweep``."""
    p = add_command_parser(sub, "sweep", __doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "assignments",
        nargs="*",
        metavar="KEY=V1,V2,...",
        help="dotted config key and comma-separated values (several: the full grid)",
    )
    _shared.add_config_arg(p)
    p.add_argument(
        "--sample",
        action="append",
        metavar="KEY=DIST(a,b)",
        help="Monte-Carlo: draw KEY from uniform(low,high), normal(mean,sd) or loguniform(low,high); repeatable",
    )
    p.add_argument(
        "--n", type=_shared.positive_int, metavar="N", help="Monte-Carlo samples per grid point (default 100)"
    )
    p.add_argument("--seed", type=_seed, default=0, metavar="S", help="seed of the samples (default 0)")
    p.add_argument("--duration", type=_shared.positive_float, metavar="S", help="rig seconds per run")
    p.add_argument(
        "--allocation",
        action="append",
        metavar="NAME[,NAME]",
        help=f"allocations to simulate, repeatable or comma-separated (default: all: {', '.join(ALLOCATIONS)})",
    )
    _shared.add_cluster_args(p, "run")
    p.add_argument("--out", metavar="DIR", help="write the table, sweep.metrics.json and the figures here")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help="print only JSON on stdout")
    out.add_argument(
        "--markdown", action="store_true", help="print only a Markdown table (truth settling and steady RMS)"
    )
    p.set_defaults(func=main)


def _plan(args: argparse.Namespace) -> Any:
    """The validated plan of the arguments (nothing runs before every point is checked)."""
    from dad_hil.sim.sweeps import parse_sample, plan_sweep

    cfg = _shared.load(args)
    grid = [(a, *parse_assignment(a)) for a in args.assignments]
    samples = [parse_sample(s) for s in args.sample or []]
    if args.n is not None and not samples:
        raise UsageError("--n: Monte-Carlo samples need at least one --sample KEY=DIST(a,b)")
    _shared.check_cluster_args(args)
    allocations = parse_allocations(args.allocation) if args.allocation else ALLOCATIONS
    n = (args.n or 100) if samples else 0
    return plan_sweep(cfg, grid, samples, n, args.seed if samples else None, allocations, args.duration)


def _collect(plan: Any, args: argparse.Namespace) -> tuple[list[dict[str, Any]], bool]:
    """Every row (sorted by point, then allocation) and whether Ctrl-C stopped the sweep."""
    from dad_hil.sim.cluster import ProgressLine, run_tasks
    from dad_hil.sim.sweeps import run_sweep_task

    rows = plan.error_rows()
    tasks = plan.tasks()
    progress = ProgressLine("sweep", len(tasks))
    results = run_tasks(
        run_sweep_task, tasks, scheduler=args.scheduler, workers=args.workers, progress=progress
    )
    interrupted = False
    try:
        for _, row in results:
            rows.append(row)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        results.close()
    order = {a.value: i for i, a in enumerate(plan.allocations)}
    rows.sort(key=lambda r: (r["point"], order[r["allocation"]]))
    return rows, interrupted


def _write(plan: Any, rows: list[dict[str, Any]], result: dict[str, Any], out: Path) -> list[Path]:
    """The table, the JSON and the figures that fit the sweep's shape."""
    from dad_hil.results.output import write_metrics
    from dad_hil.results.plots import plot_sweep_distributions, plot_sweep_lines, plot_sweep_ratios
    from dad_hil.results.table import write_table

    written = [write_table(rows, plan.columns, out / "sweep")]
    written.append(write_metrics(result, out / "sweep.metrics.json"))
    allocs = plan.allocations
    if plan.sample_keys:
        written.append(plot_sweep_distributions(rows, plan, out / "sweep.distributions.png"))
    elif len(plan.grid_keys) == 1:
        written.append(plot_sweep_lines(result, HEADLINE, out / "sweep.png"))
    elif len(plan.grid_keys) == 2 and Allocation.SINGLE in allocs and len(allocs) > 1:
        written.append(plot_sweep_ratios(result, out / "sweep.png"))
    return written


def main(args: argparse.Namespace) -> int:
    """Run ``sweep``."""
    from dad_hil.sim.sweeps import report

    plan = _plan(args)
    rows, interrupted = _collect(plan, args)
    result = report(plan, rows)
    out = _shared.optional_dir(args.out)
    if out is None and interrupted:
        out = _shared.fresh_dir(_shared.default_out("sweep"))
    if out is not None:
        for path in _write(plan, rows, result, out):
            print(f"wrote {path}", file=sys.stderr)
    if interrupted:
        total = len(plan.points) * len(plan.allocations)
        print(
            f"dad-hil: interrupted: kept the {len(rows)} of {total} runs that finished, in {out}",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    failed = sum(1 for r in rows if r["error"] is not None)
    if failed:
        print(f"dad-hil: note: {failed} of {len(rows)} runs failed (their rows say why)", file=sys.stderr)
    if args.json:
        _shared.print_json(result)
    elif args.markdown:
        print(markdown_table(result))
    else:
        _print_tables(result)
    return 0


def _short_key(key: str) -> str:
    return key.rsplit(".", 1)[-1]


def _print_tables(result: dict[str, Any]) -> None:
    """Two tables, plant truth then measured, one line per point and allocation."""
    keys = result["keys"]
    widths = [max(len(_short_key(k)), *(len(_fmt_key(r["point"][k])) for r in result["rows"])) for k in keys]
    for view in ("truth", "measured"):
        print(f"== {'plant truth' if view == 'truth' else 'measured (encoders)'} ==")
        head = " ".join(f"{_short_key(k):>{w}}" for k, w in zip(keys, widths, strict=True))
        print(f"{head} {'allocation':<12}" + "".join(f"{h:>12}" for h in _SHORT))
        for row in result["rows"]:
            lead = " ".join(f"{_fmt_key(row['point'][k]):>{w}}" for k, w in zip(keys, widths, strict=True))
            for a in result["allocations"]:
                cell = row.get(a)
                if cell is None:
                    continue
                if "error" in cell:
                    print(f"{lead} {Allocation(a).short:<12}  error: {cell['error']}")
                    continue
                m = cell["truth"] if view == "truth" else cell
                cells = "".join(f"{_fmt(m[k], _SCALE.get(k, 1.0)):>12}" for k in HEADLINE)
                print(f"{lead} {Allocation(a).short:<12}{cells}")
        print()


def _fmt_key(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def _fmt(v: Any, scale: float = 1.0, never: str = "—") -> str:
    if v is None:
        return never
    return _shared.fmt_value(float(v) * scale)


def markdown_table(result: dict[str, Any]) -> str:
    """The sweep as a Markdown table: one row per point; per allocation the plant-truth 5 % / 2 %
    settling times and the steady RMS error. A run that never settles shows "never", a failed
    one "error"."""
    keys = result["keys"]
    allocs = [Allocation(a) for a in result["allocations"]]
    header = [f"`{k}`" for k in keys]
    for a in allocs:
        header += [f"{a.label}: truth settling 5 % / 2 % [s]", f"{a.label}: truth steady RMS [mrad]"]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---:" for _ in header) + "|"]
    for row in result["rows"]:
        cells = [_fmt_key(row["point"][k]) for k in keys]
        for a in allocs:
            cell = row.get(a.value)
            if cell is None or "error" in cell:
                cells += ["error", "error"]
                continue
            t = cell["truth"]
            s5 = _fmt(t["settling_time_5pct_s"], never="never")
            s2 = _fmt(t["settling_time_2pct_s"], never="never")
            cells += [f"{s5} / {s2}", _fmt(t["rms_error_steady_rad"], 1e3)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
