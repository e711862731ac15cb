"""``dad-hil compare``: single drive vs drive / anti-drive on the same rig, in numbers and figures."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from dad_hil.commands import _shared
from dad_hil.commands.simulate import ALLOCATIONS, add_run_args, run_one, write_outputs
from dad_hil.metrics import METRIC_KEYS
from dad_hil.output import ensure_out_dir, write_metrics
from dad_hil.plots import plot_error_comparison


def add_subparser(sub: Any) -> None:
    """Register ``compare``."""
    from dad_hil.commands import common_parent

    p = sub.add_parser(
        "compare",
        parents=[common_parent()],
        help="simulate single-drive and D-AD on the same rig and compare them",
        description=__doc__,
    )
    add_run_args(p)
    p.set_defaults(func=main)


def ratios(single: dict[str, Any], dad: dict[str, Any]) -> dict[str, float | None]:
    """D-AD relative to single for the headline metrics (None where undefined)."""
    out: dict[str, float | None] = {}
    for key in ("settling_time_2pct_s", "settling_time_5pct_s", "rms_error_steady_rad", "iae"):
        a, b = single.get(key), dad.get(key)
        out[f"{key}_single_over_dad"] = (a / b) if (a is not None and b) else None
    return out


def main(args: argparse.Namespace) -> int:
    """Run ``compare``."""
    cfg = _shared.load(args)
    if cfg.control.preload_nm <= 0:
        raise ValueError(f"{cfg.source}: control.preload_nm: must be > 0 to compare with dad-constant")
    out = ensure_out_dir(Path(args.out) if args.out else _shared.default_out("compare"))
    results: dict[str, Any] = {}
    runs = []
    paths: list[Path] = []
    for alloc in ALLOCATIONS:
        series, metrics = run_one(cfg, alloc, args.duration, f"compare {alloc}")
        results[alloc] = metrics
        runs.append((alloc, series))
        paths += write_outputs(out, alloc, series, metrics, args)
    summary = {**results, "ratios": ratios(results["single"], results["dad-constant"])}
    paths.append(write_metrics(summary, out / "compare.metrics.json"))
    if not args.no_plots:
        paths.append(
            plot_error_comparison(runs, out / "compare.error.png", "tracking error: single drive vs D-AD")
        )
    if args.json:
        _shared.print_json(results)
    else:
        _shared.print_metrics_table(results, METRIC_KEYS)
        for k, v in summary["ratios"].items():
            print(f"{k}: {_shared.fmt_value(v)}")
        print(f"wrote {len(paths)} files to {out}")
    return 0
