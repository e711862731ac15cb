"""``dad-hil simulate``: run the emulated rig offline (no bus), much faster than real time."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from dad_hil.commands import _shared
from dad_hil.config import Config
from dad_hil.metrics import METRIC_KEYS, MetricSpec, compute_metrics
from dad_hil.output import ensure_out_dir, write_figures, write_metrics, write_series
from dad_hil.protocol import CURRENT_LSB_A
from dad_hil.simulate import progress_bar, simulate

ALLOCATIONS = ("single", "dad-constant")


def add_subparser(sub: Any) -> None:
    """Register ``simulate``."""
    from dad_hil.commands import common_parent

    p = sub.add_parser(
        "simulate",
        parents=[common_parent()],
        help="run the emulated rig offline and write series, metrics and figures",
        description=__doc__,
    )
    add_run_args(p)
    p.add_argument("--allocation", choices=ALLOCATIONS, help="torque allocation (default: the config's)")
    p.set_defaults(func=main)


def add_run_args(p: argparse.ArgumentParser) -> None:
    """Options shared by simulate and compare."""
    _shared.add_config_arg(p)
    p.add_argument(
        "--duration", type=_shared.positive_float, metavar="S", help="rig seconds (default: config)"
    )
    p.add_argument("--out", metavar="DIR", help="output folder (default: ./dad-hil-runs/<command>-<time>)")
    p.add_argument("--series", choices=("npz", "csv"), default="npz", help="time-series file format")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--json", action="store_true", help="print only JSON (the metrics) on stdout")


def plant_truth(series: dict[str, npt.NDArray[np.float64]], period: float) -> dict[str, Any]:
    """Simulation-only figures from the true plant state (to check the encoder-based estimates)."""
    return {
        "gap_open_time_s": float(np.sum(series["true_gap_open_fraction"]) * period),
        "peak_mesh_torque_nm": float(np.max(series["true_peak_mesh_tau"])),
        "drive_current_limited_time_s": float(np.sum(series["true_saturated_fraction"]) * period),
        "max_abs_error_steady_rad": float(
            np.max(np.abs((series["true_theta"] - series["r"])[len(series["t"]) // 2 :]))
        ),
    }


def run_one(
    cfg: Config, allocation: str, duration: float | None, label: str
) -> tuple[dict[str, npt.NDArray[np.float64]], dict[str, Any]]:
    """Simulate one allocation; return (series, metrics incl. a ``plant_truth`` section)."""
    result = simulate(cfg, allocation=allocation, duration_s=duration, progress=progress_bar(label))
    series = result.as_dict()
    metrics = compute_metrics(series, MetricSpec.from_config(cfg, allocation, CURRENT_LSB_A))
    metrics["allocation"] = allocation
    metrics["current_setpoint_clamped_cycles"] = result.extra["clamp_cycles"]
    metrics["plant_truth"] = plant_truth(series, cfg.control.period_s)
    return series, metrics


def write_outputs(
    out: Path, prefix: str, series: dict[str, npt.NDArray[np.float64]], metrics: dict[str, Any], args: Any
) -> list[Path]:
    """Write series, metrics and (unless --no-plots) figures for one run."""
    base = out / prefix
    paths = [write_series(series, base, args.series), write_metrics(metrics, out / f"{prefix}.metrics.json")]
    if not args.no_plots:
        paths += write_figures(series, base, f"{metrics['allocation']} ({series_title(metrics)})")
    return paths


def main(args: argparse.Namespace) -> int:
    """Run ``simulate``."""
    cfg = _shared.load(args)
    allocation = args.allocation or cfg.control.allocation
    if allocation == "dad-constant" and cfg.control.preload_nm <= 0:
        raise ValueError(f"{cfg.source}: control.preload_nm: must be > 0 for allocation dad-constant")
    out = ensure_out_dir(Path(args.out) if args.out else _shared.default_out("simulate"))
    series, metrics = run_one(cfg, allocation, args.duration, f"simulate {allocation}")
    paths = write_outputs(out, allocation, series, metrics, args)
    if args.json:
        _shared.print_json(metrics)
    else:
        _shared.print_metrics_table({allocation: metrics}, METRIC_KEYS)
        print(f"wrote {', '.join(str(p) for p in paths)}")
    return 0


def series_title(metrics: dict[str, Any]) -> str:
    """Short figure subtitle from the metrics."""
    ts = metrics.get("settling_time_2pct_s")
    settle = f"2 % settling {ts:.2f} s" if ts is not None else "never settles (2 %)"
    return f"{settle}, steady RMS error {metrics['rms_error_steady_rad']:.2e} rad"
