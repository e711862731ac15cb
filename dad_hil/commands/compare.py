"""``dad-hil compare``: the three allocations on the same rig, regulating and tracking, measured and in truth.

Two scenarios (:mod:`dad_hil.sim.scenarios`): ``regulation`` (the configured step: the inverted
pendulum to upright from 0.1 rad on the default rig) and ``tracking`` (a 0.3 rad, 0.5 Hz sine
whose demand exceeds twice the preload). Each runs ``single``, ``dad-constant`` and
``dad-fading`` offline. Every metric is reported twice: as measured by the encoders the
controller sees, and in plant truth. The JSON is
``{"regulation": {allocation: metrics}, "tracking": {...}, "ratios": {...}}`` with the measured
metrics at the top level of each ``metrics`` and the truth in its ``truth`` section; the ratios
are single / D-AD (settling, steady RMS) for regulation and dad-fading / dad-constant (steady
RMS, copper loss) for tracking, both ways.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from dad_hil.commands import _shared, add_command_parser
from dad_hil.commands.simulate import add_run_args, run_one, write_outputs
from dad_hil.config import ConfigError
from dad_hil.control.allocations import ALLOCATIONS, Allocation
from dad_hil.results.metrics import METRIC_KEYS, TRUTH_EXTRA_KEYS
from dad_hil.results.output import ensure_out_dir, write_metrics
from dad_hil.results.plots import plot_error_comparison
from dad_hil.sim.scenarios import SCENARIOS

__all__ = ["add_subparser", "main", "ratios"]

_VIEWS = ("measured", "truth")
_SETTLE_KEYS = ("settling_time_2pct_s", "settling_time_5pct_s", "rms_error_steady_rad")


def add_subparser(sub: Any) -> None:
    """Register ``compare``."""
    p = add_command_parser(sub, "compare", __doc__)
    add_run_args(p)
    p.add_argument(
        "--scenario",
        choices=(*SCENARIOS, "both"),
        default="both",
        help="which scenario to run (default: both)",
    )
    p.set_defaults(func=main)


def _ratio(a: Any, b: Any) -> float | None:
    return float(a) / float(b) if (a is not None and b) else None


def _view(metrics: Mapping[str, Any], view: str) -> Mapping[str, Any]:
    return metrics if view == "measured" else metrics["truth"]


def ratios(scenario: str, results: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Headline ratios of one scenario, measured and truth (None where undefined, e.g. never settled).

    regulation: ``<key>_single_over_<allocation>`` for each D-AD allocation, keys 2 % / 5 %
    settling and steady RMS (> 1: D-AD is better). tracking: ``<key>_fading_over_constant`` for
    steady RMS and copper loss (< 1: fading is better), and single / D-AD for the steady RMS.
    """
    out: dict[str, Any] = {}
    for view in _VIEWS:
        r: dict[str, float | None] = {}
        single = _view(results[Allocation.SINGLE], view)
        for alloc in (Allocation.DAD_CONSTANT, Allocation.DAD_FADING):
            dad = _view(results[alloc], view)
            # Settling is a step notion: for tracking only the steady RMS is compared.
            keys = ("rms_error_steady_rad",) if scenario == "tracking" else _SETTLE_KEYS
            for key in keys:
                r[f"{key}_single_over_{alloc}"] = _ratio(single.get(key), dad.get(key))
        if scenario == "tracking":
            fading = _view(results[Allocation.DAD_FADING], view)
            constant = _view(results[Allocation.DAD_CONSTANT], view)
            for key in ("rms_error_steady_rad", "copper_loss_j"):
                r[f"{key}_fading_over_constant"] = _ratio(fading.get(key), constant.get(key))
        out[view] = r
    return out


def main(args: argparse.Namespace) -> int:
    """Run ``compare``."""
    cfg = _shared.load(args)
    if cfg.control.preload_nm <= 0:
        raise ConfigError(
            f"{cfg.source}: control.preload_nm: must be > 0 to compare with the D-AD allocations"
        )
    names = list(SCENARIOS) if args.scenario == "both" else [args.scenario]
    scenario_cfgs = {name: SCENARIOS[name](cfg) for name in names}  # invalid changes fail before any run
    out = ensure_out_dir(Path(args.out) if args.out else _shared.default_out("compare"))
    summary: dict[str, Any] = {}
    paths: list[Path] = []
    for name, c in scenario_cfgs.items():
        results: dict[str, Any] = {}
        runs = []
        for alloc in ALLOCATIONS:
            series, metrics = run_one(c, alloc, args.duration, f"compare {name} {alloc}")
            results[alloc.value] = metrics
            runs.append((alloc.value, series))
            paths += write_outputs(out, f"{name}-{alloc}", series, metrics, args)
        summary[name] = results
        if not args.no_plots:
            paths.append(
                plot_error_comparison(
                    runs,
                    out / f"compare.{name}.error.png",
                    f"{name} scenario: error of the three allocations",
                )
            )
    summary["ratios"] = {name: ratios(name, summary[name]) for name in names}
    paths.append(write_metrics(summary, out / "compare.metrics.json"))
    if args.json:
        _shared.print_json(summary)
        return 0
    for name in names:
        results = summary[name]
        print(f"== {name} ==")
        _shared.print_measured_truth_table(
            {Allocation(a).label: m for a, m in results.items()}, METRIC_KEYS, TRUTH_EXTRA_KEYS
        )
        for a, m in results.items():
            print(
                f"{Allocation(a).label + ':':<24} |τ_d| peak {m['peak_abs_tau_d_nm']:.3f} N·m"
                f" ({m['peak_abs_tau_d_nm'] / cfg.control.preload_nm:.1f} τ_g),"
                f" p99 {m['p99_abs_tau_d_nm']:.3f} N·m, > 2 τ_g in"
                f" {100 * m['demand_over_twice_preload_fraction']:.0f} % of the cycles"
            )
        rat = summary["ratios"][name]
        print("ratios (measured / truth):")
        for k in rat["measured"]:
            print(
                f"  {k:<52} {_shared.fmt_value(rat['measured'][k]):>9} / {_shared.fmt_value(rat['truth'][k])}"
            )
        print()
    print(f"wrote {len(paths)} files to {out}")
    return 0
