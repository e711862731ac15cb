"""``dad-hil simulate``: run the emulated rig offline (no bus), much faster than real time."""

from __future__ import annotations

import argparse
import contextlib
from pathlib import Path
from typing import Any

from dad_hil import compile_ahead
from dad_hil.commands import _shared, add_command_parser
from dad_hil.results import metrics
from dad_hil.results.metrics import METRIC_KEYS, TRUTH_EXTRA_KEYS
from dad_hil.results.output import write_run
from dad_hil.sim.offline import progress_bar
from dad_hil.sim.studies import SimRun, check_preload, series_title, simulate_run
from firmware_model import physics

__all__ = ["add_run_args", "add_subparser", "main", "write_sim_run"]


def add_subparser(sub: Any) -> None:
    """Register ``simulate``."""
    p = add_command_parser(sub, "simulate", __doc__)
    add_run_args(p)
    _shared.add_allocation_arg(p, "torque allocation (default: the config's control.allocation)")
    p.set_defaults(func=main)


def add_run_args(p: argparse.ArgumentParser) -> None:
    """Options shared by simulate and compare."""
    _shared.add_config_arg(p)
    p.add_argument(
        "--duration",
        type=_shared.positive_float,
        metavar="S",
        help="rig seconds (default: the config's control.duration_s)",
    )
    p.add_argument("--out", metavar="DIR", help="output folder (default: ./dad-hil-runs/<command>-<time>)")
    _shared.add_series_arg(p, "time-series file format")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--json", action="store_true", help="print only JSON (the metrics) on stdout")


def write_sim_run(out: Path, prefix: str, run: SimRun, args: argparse.Namespace) -> list[Path]:
    """Write one simulated run's series, metrics and (unless ``--no-plots``) figures to ``out``."""
    return write_run(
        prefix,
        run.series,
        run.metrics,
        out_dir=out,
        series_format=args.series,
        plot_dir=None if args.no_plots else out,
        title=f"{run.allocation.label} ({series_title(run.metrics)})",
    )


def main(args: argparse.Namespace) -> int:
    """Run ``simulate``."""
    # On a cold kernel cache the law compiles in a child while this process compiles the physics
    # and the metrics; the simulator's loop, which calls both, after (docs/design.md §15).
    with contextlib.closing(compile_ahead.start_law()) as ahead:
        cfg = _shared.load(args)
        allocation = check_preload(cfg, args.allocation)
        out = _shared.out_dir(args, "simulate")
        ahead.join(meanwhile=[physics.warm_up, metrics.warm_up])
    run = simulate_run(cfg, allocation, args.duration, progress_bar(f"simulate {allocation}"))
    paths = write_sim_run(out, allocation, run, args)
    if args.json:
        _shared.print_json(run.metrics)
    else:
        _shared.print_measured_truth_table({allocation.label: run.metrics}, METRIC_KEYS, TRUTH_EXTRA_KEYS)
    _shared.print_wrote(paths, out, json_mode=args.json)
    return 0
