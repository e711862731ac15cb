"""``dad-hil sweep KEY=V1,V2,... [KEY=V1,V2,...]``: a design study over a grid of config values.

Example: how the backlash and the pendulum mass change the single drive's hunting and what D-AD
keeps of it::

    dad-hil sweep rig.gear.backlash_deg=0.25,0.5,1,2 rig.pendulum.mass_kg=0.15,0.3,0.45 --duration 60

Each grid point (the cartesian product of the values) is applied to the config like a file would
set it (and validated the same way, every point before the first run), then every allocation
(``--allocation`` chooses a subset) is simulated offline. The headline metrics -- 2 % and 5 %
settling, steady RMS error, limit-cycle amplitude, time free in the gap, copper loss -- are
reported as measured (encoders) and in plant truth. ``--markdown`` prints the grid as a Markdown
table of the truth settling times and steady RMS, ``--json`` the JSON; ``--out`` writes
``sweep.metrics.json`` and a figure: metrics against the value for one key, D-AD / single truth
ratios over the grid for two.

JSON: ``{"keys": [...], "allocations": [...], "rows": [{"point": {key: value}, <allocation>:
{<headline measured>..., "truth": {<headline truth>...}}}]}``.
"""

from __future__ import annotations

import argparse
from typing import Any

from dad_hil.commands import _shared, add_command_parser
from dad_hil.control.allocations import ALLOCATIONS, Allocation, parse_allocations
from dad_hil.results.output import write_metrics
from dad_hil.results.plots import plot_sweep_lines, plot_sweep_ratios
from dad_hil.sim.offline import progress_bar
from dad_hil.sim.studies import HEADLINE, parse_assignment, sweep

__all__ = ["add_subparser", "main", "markdown_table"]

_SHORT = ("settle 2% s", "settle 5% s", "RMS mrad", "cycle mrad", "gap open s", "copper J")
_SCALE = {"rms_error_steady_rad": 1e3, "limit_cycle_amplitude_rad": 1e3}


def add_subparser(sub: Any) -> None:
    """Register ``sweep``."""
    p = add_command_parser(sub, "sweep", __doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "assignments",
        nargs="+",
        metavar="KEY=V1,V2,...",
        help="dotted config key and comma-separated values (several: the full grid)",
    )
    _shared.add_config_arg(p)
    p.add_argument("--duration", type=_shared.positive_float, metavar="S", help="rig seconds per run")
    p.add_argument(
        "--allocation",
        action="append",
        metavar="NAME[,NAME]",
        help=f"allocations to simulate, repeatable or comma-separated (default: all: {', '.join(ALLOCATIONS)})",
    )
    p.add_argument("--out", metavar="DIR", help="write sweep.metrics.json and sweep.png here")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help="print only JSON on stdout")
    out.add_argument(
        "--markdown", action="store_true", help="print only a Markdown table (truth settling and steady RMS)"
    )
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run ``sweep``."""
    cfg = _shared.load(args)
    assignments = [parse_assignment(a) for a in args.assignments]
    allocations = parse_allocations(args.allocation) if args.allocation else ALLOCATIONS
    result = sweep(cfg, assignments, allocations, args.duration, progress_bar).report()
    out = _shared.optional_dir(args.out)
    if out is not None:
        write_metrics(result, out / "sweep.metrics.json")
        keys = result["keys"]
        if len(keys) == 1:
            plot_sweep_lines(result, HEADLINE, out / "sweep.png")
        elif len(keys) == 2 and Allocation.SINGLE in allocations and len(allocations) > 1:
            plot_sweep_ratios(result, out / "sweep.png")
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
    """Two tables, plant truth then measured, one line per grid point and allocation."""
    keys = result["keys"]
    widths = [max(len(_short_key(k)), *(len(str(r["point"][k])) for r in result["rows"])) for k in keys]
    for view in ("truth", "measured"):
        print(f"== {'plant truth' if view == 'truth' else 'measured (encoders)'} ==")
        head = " ".join(f"{_short_key(k):>{w}}" for k, w in zip(keys, widths, strict=True))
        print(f"{head} {'allocation':<12}" + "".join(f"{h:>12}" for h in _SHORT))
        for row in result["rows"]:
            lead = " ".join(f"{row['point'][k]!s:>{w}}" for k, w in zip(keys, widths, strict=True))
            for a in result["allocations"]:
                m = row[a]["truth"] if view == "truth" else row[a]
                cells = "".join(f"{_fmt(m[k], _SCALE.get(k, 1.0)):>12}" for k in HEADLINE)
                print(f"{lead} {Allocation(a).short:<12}{cells}")
        print()


def _fmt(v: Any, scale: float = 1.0, never: str = "—") -> str:
    if v is None:
        return never
    return _shared.fmt_value(float(v) * scale)


def markdown_table(result: dict[str, Any]) -> str:
    """The grid as a Markdown table: one row per grid point; per allocation the plant-truth 5 % / 2 %
    settling times and the steady RMS error. A run that never settles shows "never"."""
    keys = result["keys"]
    allocs = [Allocation(a) for a in result["allocations"]]
    header = [f"`{k}`" for k in keys]
    for a in allocs:
        header += [f"{a.label}: truth settling 5 % / 2 % [s]", f"{a.label}: truth steady RMS [mrad]"]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---:" for _ in header) + "|"]
    for row in result["rows"]:
        cells = [str(row["point"][k]) for k in keys]
        for a in allocs:
            t = row[a.value]["truth"]
            s5 = _fmt(t["settling_time_5pct_s"], never="never")
            s2 = _fmt(t["settling_time_2pct_s"], never="never")
            cells += [f"{s5} / {s2}", _fmt(t["rms_error_steady_rad"], 1e3)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
