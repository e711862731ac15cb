"""``dad-hil sweep KEY=V1,V2,...``: a design study -- one config key varied, both allocations simulated.

Example: how the backlash size changes the single drive's hunting and what D-AD keeps of it::

    dad-hil sweep rig.gear.backlash_deg=0.2,0.5,1,2 --duration 60

Each value is applied to the config like a file would set it (and validated the same way), then
``single`` and ``dad-constant`` are simulated offline. The table and the JSON hold the headline
metrics per value; ``--out`` also writes a figure of those metrics against the swept value.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import yaml

from dad_hil.commands import _shared
from dad_hil.commands.simulate import ALLOCATIONS, run_one
from dad_hil.config import ConfigError
from dad_hil.output import ensure_out_dir, write_metrics

HEADLINE = (
    "settling_time_2pct_s",
    "rms_error_steady_rad",
    "limit_cycle_amplitude_rad",
    "gap_open_time_s",
    "copper_loss_j",
)


def add_subparser(sub: Any) -> None:
    """Register ``sweep``."""
    from dad_hil.commands import common_parent

    p = sub.add_parser(
        "sweep",
        parents=[common_parent()],
        help="vary one config key, simulate both allocations per value",
        description=__doc__,
    )
    p.add_argument("assignment", metavar="KEY=V1,V2,...", help="dotted config key and comma-separated values")
    _shared.add_config_arg(p)
    p.add_argument("--duration", type=_shared.positive_float, metavar="S", help="rig seconds per run")
    p.add_argument("--out", metavar="DIR", help="write sweep.metrics.json and sweep.png here")
    p.add_argument("--json", action="store_true", help="print only JSON on stdout")
    p.set_defaults(func=main)


def parse_assignment(text: str) -> tuple[str, list[Any]]:
    """``KEY=V1,V2`` → (key, [values]); values are YAML scalars (numbers, true/false, strings)."""
    key, sep, rest = text.partition("=")
    key = key.strip()
    if not sep or not key or not rest.strip():
        raise ValueError(f"sweep: expected KEY=V1,V2,... (e.g. rig.gear.backlash_deg=0.5,1,2), got {text!r}")
    values = [yaml.safe_load(v) for v in rest.split(",") if v.strip()]
    return key, values


def main(args: argparse.Namespace) -> int:
    """Run ``sweep``."""
    cfg = _shared.load(args)
    key, values = parse_assignment(args.assignment)
    rows: list[dict[str, Any]] = []
    for value in values:
        try:
            c = cfg.with_changes(**{key: value})
        except KeyError:
            raise ConfigError(f"{cfg.source}: {key}: no such config key") from None
        row: dict[str, Any] = {"value": value}
        for alloc in ALLOCATIONS:
            _, metrics = run_one(c, alloc, args.duration, f"sweep {key}={value} {alloc}")
            row[alloc] = {k: metrics[k] for k in HEADLINE}
        rows.append(row)
    result = {"key": key, "rows": rows}
    if args.out:
        out = ensure_out_dir(Path(args.out))
        write_metrics(result, out / "sweep.metrics.json")
        _plot(result, out / "sweep.png")
    if args.json:
        _shared.print_json(result)
        return 0
    short = ("settle 2% [s]", "steady RMS [rad]", "limit cycle [rad]", "gap open [s]", "copper [J]")
    print(f"{key:>24} {'allocation':<13}" + "".join(f"{h:>18}" for h in short))
    for row in rows:
        for a in ALLOCATIONS:
            cells = "".join(f"{_shared.fmt_value(row[a][m]):>18}" for m in HEADLINE)
            print(f"{row['value']!s:>24} {a:<13}{cells}")
    return 0


def _plot(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    try:
        xs = [float(r["value"]) for r in rows]
    except (TypeError, ValueError):
        xs = list(range(len(rows)))
    fig, axes = plt.subplots(len(HEADLINE), 1, sharex=True, figsize=(7, 2.0 * len(HEADLINE)))
    for ax, metric in zip(axes, HEADLINE, strict=True):
        for alloc, color in (("single", "C0"), ("dad-constant", "C3")):
            ys = [r[alloc][metric] for r in rows]
            ax.plot(xs, [float("nan") if y is None else y for y in ys], "o-", color=color, label=alloc)
        ax.set_ylabel(metric, fontsize=8)
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel(result["key"])
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
