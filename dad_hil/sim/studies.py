"""Design studies on the offline simulator: one run, the three allocations compared, a grid sweep.

The library side of ``dad-hil simulate``, ``compare`` and ``sweep``: each function runs
:func:`dad_hil.sim.offline.simulate` and returns a typed result holding the series (where kept),
the metrics as measured by the encoders the controller sees and in plant truth, and the report
dict the command prints as JSON (:meth:`Comparison.report`, :meth:`SweepResult.report`). Nothing
here prints or writes files; the commands do (:func:`dad_hil.results.output.write_run`).

Progress: the functions take a :data:`ProgressFactory`, called with a label per simulated run
(``"compare regulation single"``) and returning that run's fraction-done callback (or None);
the command passes :func:`dad_hil.sim.offline.progress_bar`.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import yaml

from dad_hil.config import Config, ConfigError, to_dict
from dad_hil.control.allocations import ALLOCATIONS, Allocation
from dad_hil.errors import UsageError
from dad_hil.results.metrics import MetricSpec, compute_metrics, truth_extras, truth_metrics
from dad_hil.sim.offline import simulate
from dad_hil.sim.scenarios import SCENARIOS
from dad_hil.wire.cia402 import current_lsb_a

__all__ = [
    "HEADLINE",
    "Comparison",
    "ProgressFactory",
    "ScenarioComparison",
    "SimRun",
    "SweepPoint",
    "SweepResult",
    "check_preload",
    "compare",
    "demand_stats",
    "grid",
    "parse_assignment",
    "ratios",
    "scenario_configs",
    "series_title",
    "simulate_run",
    "sweep",
]

Series = dict[str, npt.NDArray[np.float64]]
ProgressFactory = Callable[[str], Callable[[float], None] | None]
"""Label of one simulated run → its progress callback (fraction done), or None for no progress."""

HEADLINE = (
    "settling_time_2pct_s",
    "settling_time_5pct_s",
    "rms_error_steady_rad",
    "limit_cycle_amplitude_rad",
    "gap_open_time_s",
    "copper_loss_j",
)
"""The metrics a sweep keeps per grid point and allocation (measured and truth)."""

_VIEWS = ("measured", "truth")
_SETTLE_KEYS = ("settling_time_2pct_s", "settling_time_5pct_s", "rms_error_steady_rad")


def _no_progress(_label: str) -> None:
    return None


# --- one run --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SimRun:
    """One offline run of one allocation: its time series and its metrics."""

    allocation: Allocation
    series: Series
    """The recorded signals (:data:`dad_hil.sim.offline.SIGNALS`), measured and ``true_*``."""
    metrics: dict[str, Any]
    """The report: measured metrics at the top level (as ``run`` and ``analyze`` report them),
    ``allocation``, clamp and demand figures, and a ``truth`` section (same keys in plant truth
    plus :func:`~dad_hil.results.metrics.truth_extras`)."""

    @property
    def truth(self) -> dict[str, Any]:
        """The plant-truth metrics (the report's ``truth`` section)."""
        truth: dict[str, Any] = self.metrics["truth"]
        return truth

    @property
    def measured(self) -> dict[str, Any]:
        """The measured metrics: the report without its ``truth`` section."""
        return {k: v for k, v in self.metrics.items() if k != "truth"}


def demand_stats(series: Mapping[str, npt.NDArray[np.float64]], preload_nm: float) -> dict[str, float]:
    """Net torque demand τ_d of the law: peak and 99th percentile of |τ_d| over the run (the peak
    includes the kicks of encoder-count flips), and the fraction of cycles with |τ_d| > 2·τ_g."""
    tau = np.abs(series["tau_d"])
    return {
        "peak_abs_tau_d_nm": float(np.max(tau)),
        "p99_abs_tau_d_nm": float(np.percentile(tau, 99)),
        "demand_over_twice_preload_fraction": float(np.mean(tau > 2.0 * preload_nm)),
    }


def simulate_run(
    cfg: Config,
    allocation: Allocation | str | None = None,
    duration_s: float | None = None,
    progress: Callable[[float], None] | None = None,
) -> SimRun:
    """Simulate one allocation (default: the config's) for ``duration_s`` (default: the config's).

    A D-AD allocation without a preload is refused by :func:`~dad_hil.sim.offline.simulate`;
    :func:`check_preload` says so with the config file and key, before anything runs.
    """
    alloc = Allocation(allocation or cfg.control.allocation)
    result = simulate(cfg, allocation=alloc, duration_s=duration_s, progress=progress)
    series = result.as_dict()
    spec = MetricSpec.from_config(cfg, alloc, current_lsb_a(cfg))
    metrics = compute_metrics(series, spec)
    metrics["allocation"] = alloc.value
    metrics["current_setpoint_clamped_cycles"] = result.extra["clamp_cycles"]
    metrics.update(demand_stats(series, cfg.control.preload_nm))
    metrics["truth"] = {**truth_metrics(series, spec), **truth_extras(series)}
    return SimRun(alloc, series, metrics)


def check_preload(cfg: Config, allocation: Allocation | str | None = None) -> Allocation:
    """The allocation to simulate (default: the config's); a ``ConfigError`` naming the file and
    ``control.preload_nm`` when it is a D-AD one and the config has no preload."""
    alloc = Allocation(allocation or cfg.control.allocation)
    if alloc.is_dad and cfg.control.preload_nm <= 0:
        raise ConfigError(f"{cfg.source}: control.preload_nm: must be > 0 for allocation {alloc}")
    return alloc


def series_title(metrics: Mapping[str, Any]) -> str:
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


# --- compare --------------------------------------------------------------------------------------


def _ratio(a: Any, b: Any) -> float | None:
    return float(a) / float(b) if (a is not None and b) else None


def _view(metrics: Mapping[str, Any], view: str) -> Mapping[str, Any]:
    return metrics if view == "measured" else metrics["truth"]


def ratios(scenario: str, results: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Headline ratios of one scenario, measured and truth (None where undefined, e.g. never settled).

    ``results`` maps each allocation's name to its metrics. regulation:
    ``<key>_single_over_<allocation>`` for each D-AD allocation, keys 2 % / 5 % settling and
    steady RMS (> 1: D-AD is better). tracking: ``<key>_fading_over_constant`` for steady RMS and
    copper loss (< 1: fading is better), and single / D-AD for the steady RMS.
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


@dataclass(frozen=True)
class ScenarioComparison:
    """The three allocations simulated on one scenario."""

    scenario: str
    config: Config
    """The scenario's config (:data:`dad_hil.sim.scenarios.SCENARIOS` applied to the rig's)."""
    runs: dict[Allocation, SimRun]
    """One run per allocation, in :data:`~dad_hil.control.allocations.ALLOCATIONS` order."""

    @property
    def metrics(self) -> dict[str, dict[str, Any]]:
        """Allocation name → its metrics (the report's section for this scenario)."""
        return {a.value: run.metrics for a, run in self.runs.items()}

    @property
    def ratios(self) -> dict[str, Any]:
        """:func:`ratios` of this scenario, measured and truth."""
        return ratios(self.scenario, self.metrics)


@dataclass(frozen=True)
class Comparison:
    """Result of :func:`compare`: one :class:`ScenarioComparison` per scenario run."""

    scenarios: dict[str, ScenarioComparison]

    def report(self) -> dict[str, Any]:
        """The JSON of ``dad-hil compare``: ``{scenario: {allocation: metrics}, ..., "ratios":
        {scenario: {"measured": {...}, "truth": {...}}}}``."""
        out: dict[str, Any] = {name: sc.metrics for name, sc in self.scenarios.items()}
        out["ratios"] = {name: sc.ratios for name, sc in self.scenarios.items()}
        return out


def scenario_configs(cfg: Config, scenarios: Iterable[str] = tuple(SCENARIOS)) -> dict[str, Config]:
    """The config of each scenario to compare, validated: a ``ConfigError`` when the rig has no
    preload (the D-AD allocations need one) or a scenario's changes are refused."""
    if cfg.control.preload_nm <= 0:
        raise ConfigError(
            f"{cfg.source}: control.preload_nm: must be > 0 to compare with the D-AD allocations"
        )
    return {name: SCENARIOS[name](cfg) for name in scenarios}


def compare(
    cfg: Config,
    scenarios: Iterable[str] = tuple(SCENARIOS),
    duration_s: float | None = None,
    progress: ProgressFactory = _no_progress,
) -> Comparison:
    """Simulate every allocation on each of ``scenarios`` (names of :data:`SCENARIOS`).

    The configs come from :func:`scenario_configs`, so every one is validated before the first run.
    """
    configs = scenario_configs(cfg, scenarios)
    done: dict[str, ScenarioComparison] = {}
    for name, c in configs.items():
        runs = {a: simulate_run(c, a, duration_s, progress(f"compare {name} {a}")) for a in ALLOCATIONS}
        done[name] = ScenarioComparison(name, c, runs)
    return Comparison(done)


# --- sweep ----------------------------------------------------------------------------------------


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


def _headline(metrics: Mapping[str, Any]) -> dict[str, Any]:
    return {**{k: metrics[k] for k in HEADLINE}, "truth": {k: metrics["truth"][k] for k in HEADLINE}}


@dataclass(frozen=True)
class SweepPoint:
    """One grid point: its config values and the :data:`HEADLINE` metrics of each allocation."""

    point: dict[str, Any]
    """Dotted config key → the value at this point."""
    metrics: dict[Allocation, dict[str, Any]]
    """Allocation → its headline metrics (measured, and plant truth in a ``truth`` section)."""


@dataclass(frozen=True)
class SweepResult:
    """Result of :func:`sweep`. The series are not kept: a grid can be large."""

    keys: list[str]
    allocations: list[Allocation]
    points: list[SweepPoint]
    """In grid order (cartesian product, first key slowest)."""

    def report(self) -> dict[str, Any]:
        """The JSON of ``dad-hil sweep``: ``{"keys": [...], "allocations": [...], "rows":
        [{"point": {key: value}, <allocation>: {<headline>..., "truth": {...}}}]}``."""
        rows = [{"point": p.point, **{a.value: m for a, m in p.metrics.items()}} for p in self.points]
        return {"keys": self.keys, "allocations": [a.value for a in self.allocations], "rows": rows}


def sweep(
    cfg: Config,
    assignments: Sequence[tuple[str, list[Any]]],
    allocations: Sequence[Allocation] = ALLOCATIONS,
    duration_s: float | None = None,
    progress: ProgressFactory = _no_progress,
) -> SweepResult:
    """Simulate ``allocations`` at every point of the grid of ``assignments`` ((key, values) pairs,
    as :func:`parse_assignment` returns them). Every point is validated before the first run."""
    if not allocations:
        raise UsageError("--allocation: no allocation given")
    points = grid(cfg, assignments)
    done = []
    for point, c in points:
        where = " ".join(f"{k}={v}" for k, v in point.items())
        metrics = {
            a: _headline(simulate_run(c, a, duration_s, progress(f"sweep {where} {a}")).metrics)
            for a in allocations
        }
        done.append(SweepPoint(point, metrics))
    return SweepResult([k for k, _ in assignments], list(allocations), done)
