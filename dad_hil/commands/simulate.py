"""``dad-hil simulate``: run the emulated rig offline (no bus), much faster than real time."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from dad_hil.commands import _shared, add_command_parser
from dad_hil.config import Config, ConfigError
from dad_hil.control.allocations import ALLOCATIONS, Allocation
from dad_hil.results.metrics import (
    METRIC_KEYS,
    TRUTH_EXTRA_KEYS,
    MetricSpec,
    compute_metrics,
    truth_extras,
    truth_metrics,
)
from dad_hil.results.output import ensure_out_dir, write_figures, write_metrics, write_series
from dad_hil.sim.offline import progress_bar, simulate
from dad_hil.wire.protocol import CURRENT_LSB_A


def add_subparser(sub: Any) -> None:
    """Register ``simulate``."""
    p = add_command_parser(sub, "simulate", __doc__)
    add_run_args(p)
    p.add_argument(
        "--allocation",
        choices=[a.value for a in ALLOCATIONS],
        help="torque allocation (default: the config's)",
    )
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


def demand_stats(series: dict[str, npt.NDArray[np.float64]], preload_nm: float) -> dict[str, float]:
    """Net torque demand τ_d of the law: peak and 99th percentile of |τ_d| over the run (the peak
    includes the kicks of encoder-count flips), and the fraction of cycles with |τ_d| > 2·τ_g."""
    tau = np.abs(series["tau_d"])
    return {
        "peak_abs_tau_d_nm": float(np.max(tau)),
        "p99_abs_tau_d_nm": float(np.percentile(tau, 99)),
        "demand_over_twice_preload_fraction": float(np.mean(tau > 2.0 * preload_nm)),
    }


def run_one(
    cfg: Config, allocation: str, duration: float | None, label: str
) -> tuple[dict[str, npt.NDArray[np.float64]], dict[str, Any]]:
    """Simulate one allocation; return (series, metrics).

    The metrics are the measured ones at the top level (from what the controller saw, as ``run``
    and ``analyze`` report them), with a ``truth`` section holding the same keys in plant truth
    plus the truth-only figures of :func:`dad_hil.results.metrics.truth_extras`.
    """
    alloc = Allocation(allocation)
    result = simulate(cfg, allocation=alloc, duration_s=duration, progress=progress_bar(label))
    series = result.as_dict()
    spec = MetricSpec.from_config(cfg, alloc, CURRENT_LSB_A)
    metrics = compute_metrics(series, spec)
    metrics["allocation"] = alloc.value
    metrics["current_setpoint_clamped_cycles"] = result.extra["clamp_cycles"]
    metrics.update(demand_stats(series, cfg.control.preload_nm))
    metrics["truth"] = {**truth_metrics(series, spec), **truth_extras(series)}
    return series, metrics


def write_outputs(
    out: Path, prefix: str, series: dict[str, npt.NDArray[np.float64]], metrics: dict[str, Any], args: Any
) -> list[Path]:
    """Write series, metrics and (unless --no-plots) figures for one run."""
    base = out / prefix
    paths = [write_series(series, base, args.series), write_metrics(metrics, out / f"{prefix}.metrics.json")]
    if not args.no_plots:
        label = Allocation(metrics["allocation"]).label
        paths += write_figures(series, base, f"{label} ({series_title(metrics)})")
    return paths


def main(args: argparse.Namespace) -> int:
    """Run ``simulate``."""
    cfg = _shared.load(args)
    allocation = Allocation(args.allocation or cfg.control.allocation)
    if allocation.is_dad and cfg.control.preload_nm <= 0:
        raise ConfigError(f"{cfg.source}: control.preload_nm: must be > 0 for allocation {allocation}")
    out = ensure_out_dir(Path(args.out) if args.out else _shared.default_out("simulate"))
    series, metrics = run_one(cfg, allocation, args.duration, f"simulate {allocation}")
    paths = write_outputs(out, allocation, series, metrics, args)
    if args.json:
        _shared.print_json(metrics)
    else:
        _shared.print_measured_truth_table({allocation.label: metrics}, METRIC_KEYS, TRUTH_EXTRA_KEYS)
        print(f"wrote {', '.join(str(p) for p in paths)}")
    return 0


def series_title(metrics: dict[str, Any]) -> str:
    """Short figure subtitle from the metrics (in plant truth when there is a ``truth`` section)."""
    m = metrics.get("truth", metrics)
    where = "truth: " if "truth" in metrics else ""
    rms = m.get("rms_error_steady_rad")
    rms_text = f"steady RMS error {rms * 1e3:.2f} mrad" if rms is not None else "no steady window"
    if m.get("overshoot_pct") is None:  # not a step: settling says little
        return f"{where}{rms_text}"
    ts = m.get("settling_time_2pct_s")
    settle = f"2 % settling {ts:.2f} s" if ts is not None else "never settles (2 %)"
    return f"{where}{settle}, {rms_text}"
