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
from pathlib import Path
from typing import Any

from dad_hil.commands import _shared, add_command_parser
from dad_hil.commands.simulate import add_run_args, write_sim_run
from dad_hil.results.metrics import METRIC_KEYS, TRUTH_EXTRA_KEYS
from dad_hil.results.output import write_metrics
from dad_hil.results.plots import plot_error_comparison
from dad_hil.sim.offline import progress_bar
from dad_hil.sim.scenarios import SCENARIOS
from dad_hil.sim.studies import ScenarioComparison, compare, scenario_configs

__all__ = ["add_subparser", "main"]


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


def main(args: argparse.Namespace) -> int:
    """Run ``compare``."""
    cfg = _shared.load(args)
    names = list(SCENARIOS) if args.scenario == "both" else [args.scenario]
    scenario_configs(cfg, names)  # a refused config fails before the output folder is made
    out = _shared.out_dir(args, "compare")
    result = compare(cfg, names, args.duration, progress_bar)
    paths = [p for sc in result.scenarios.values() for p in _write_scenario(out, sc, args)]
    summary = result.report()
    paths.append(write_metrics(summary, out / "compare.metrics.json"))
    if args.json:
        _shared.print_json(summary)
    else:
        for sc in result.scenarios.values():
            _print_scenario(sc, summary["ratios"][sc.scenario], cfg.control.preload_nm)
    _shared.print_wrote(paths, out, json_mode=args.json)
    return 0


def _write_scenario(out: Path, sc: ScenarioComparison, args: argparse.Namespace) -> list[Path]:
    """Each allocation's run outputs, then (unless ``--no-plots``) the scenario's error figure."""
    paths = [p for a, run in sc.runs.items() for p in write_sim_run(out, f"{sc.scenario}-{a}", run, args)]
    if not args.no_plots:
        runs = [(a.value, run.series) for a, run in sc.runs.items()]
        title = f"{sc.scenario} scenario: error of the three allocations"
        paths.append(plot_error_comparison(runs, out / f"compare.{sc.scenario}.error.png", title))
    return paths


def _print_scenario(sc: ScenarioComparison, rat: dict[str, Any], preload_nm: float) -> None:
    """One scenario's metrics table, torque demand per allocation and ratios."""
    print(f"== {sc.scenario} ==")
    _shared.print_measured_truth_table(
        {a.label: run.metrics for a, run in sc.runs.items()}, METRIC_KEYS, TRUTH_EXTRA_KEYS
    )
    for a, run in sc.runs.items():
        m = run.metrics
        print(
            f"{a.label + ':':<24} |τ_d| peak {m['peak_abs_tau_d_nm']:.3f} N·m"
            f" ({m['peak_abs_tau_d_nm'] / preload_nm:.1f} τ_g),"
            f" p99 {m['p99_abs_tau_d_nm']:.3f} N·m, > 2 τ_g in"
            f" {100 * m['demand_over_twice_preload_fraction']:.0f} % of the cycles"
        )
    print("ratios (measured / truth):")
    for k in rat["measured"]:
        print(f"  {k:<52} {_shared.fmt_value(rat['measured'][k]):>9} / {_shared.fmt_value(rat['truth'][k])}")
    print()
