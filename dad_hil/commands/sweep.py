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
import itertools
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from dad_hil.commands import _shared, add_command_parser
from dad_hil.commands.simulate import run_one
from dad_hil.config import Config, ConfigError, to_dict
from dad_hil.control.allocations import ALLOCATIONS, Allocation, parse_allocations
from dad_hil.errors import UsageError
from dad_hil.results.output import ensure_out_dir, write_metrics
from dad_hil.results.plots import plot_sweep_lines, plot_sweep_ratios

__all__ = ["HEADLINE", "add_subparser", "grid", "main", "markdown_table", "parse_assignment"]

HEADLINE = (
    "settling_time_2pct_s",
    "settling_time_5pct_s",
    "rms_error_steady_rad",
    "limit_cycle_amplitude_rad",
    "gap_open_time_s",
    "copper_loss_j",
)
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


def parse_assignment(text: str) -> tuple[str, list[Any]]:
    """``KEY=V1,V2`` → (key, [values]); values are YAML scalars (numbers, true/false, strings)."""
    key, sep, rest = text.partition("=")
    key = key.strip()
    if not sep or not key or not rest.strip():
        raise UsageError(f"sweep: expected KEY=V1,V2,... (e.g. rig.gear.backlash_deg=0.5,1,2), got {text!r}")
    values = [_scalar(key, v) for v in rest.split(",") if v.strip()]
    return key, values


def _scalar(key: str, text: str) -> Any:
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        raise UsageError(f"sweep: {key}: {text.strip()!r} is not a YAML value") from None


def grid(cfg: Config, assignments: Sequence[tuple[str, list[Any]]]) -> list[tuple[dict[str, Any], Config]]:
    """Every grid point (cartesian product, first key slowest) with its validated config.

    A key that does not exist, or a value the config refuses, is a ``ConfigError`` naming the key.
    """
    keys = [k for k, _ in assignments]
    if len(set(keys)) != len(keys):
        raise UsageError(f"sweep: a key is given twice: {', '.join(keys)}")
    raw = to_dict(cfg)
    for key in keys:
        node: Any = raw
        for part in key.split("."):
            if not isinstance(node, dict) or part not in node:
                raise ConfigError(f"{cfg.source}: {key}: no such config key")
            node = node[part]
    points = []
    for values in itertools.product(*(v for _, v in assignments)):
        point = dict(zip(keys, values, strict=True))
        points.append((point, cfg.with_changes(**point)))
    return points


def _headline(metrics: dict[str, Any]) -> dict[str, Any]:
    return {**{k: metrics[k] for k in HEADLINE}, "truth": {k: metrics["truth"][k] for k in HEADLINE}}


def main(args: argparse.Namespace) -> int:
    """Run ``sweep``."""
    cfg = _shared.load(args)
    assignments = [parse_assignment(a) for a in args.assignments]
    allocations = parse_allocations(args.allocation) if args.allocation else ALLOCATIONS
    if not allocations:
        raise UsageError("--allocation: no allocation given")
    points = grid(cfg, assignments)
    keys = [k for k, _ in assignments]
    rows: list[dict[str, Any]] = []
    for point, c in points:
        row: dict[str, Any] = {"point": point}
        where = " ".join(f"{k}={v}" for k, v in point.items())
        for alloc in allocations:
            _, metrics = run_one(c, alloc, args.duration, f"sweep {where} {alloc}")
            row[alloc.value] = _headline(metrics)
        rows.append(row)
    result = {"keys": keys, "allocations": [a.value for a in allocations], "rows": rows}
    if args.out:
        out = ensure_out_dir(Path(args.out))
        write_metrics(result, out / "sweep.metrics.json")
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
