"""Design studies at scale: a grid and Monte-Carlo samples, planned here, run anywhere.

The library side of ``dad-hil sweep`` (docs/design.md §8). :func:`plan_sweep` turns the
command line's grid (``KEY=V1,V2,...``, :func:`~dad_hil.sim.studies.parse_assignment`) and
samples (``KEY=DIST(a,b)``, :func:`parse_sample`) into points, every one validated before
anything runs; :meth:`SweepPlan.tasks` gives one plain dictionary per point and allocation, and
:func:`run_sweep_task` (on a Dask worker, or here) turns one into one plain row.

- Points: the grid's cartesian product (first key slowest), each crossed with the ``n``
  Monte-Carlo samples. The samples are drawn once, in this process, from
  ``numpy.random.default_rng(seed)`` (key after key, in the order given), and the same ``n``
  draws are used at every grid point (common random numbers: a difference between two grid
  points is the grid's, not the dice's). So the table depends on the arguments and the seed
  only, never on the number of workers.
- Validation: a key that does not exist, or a grid value the config refuses, is a one-line
  :class:`~dad_hil.config.ConfigError` naming the command-line argument (not the rig file);
  so is a grid point whose values only fail together. A Monte-Carlo draw the config refuses
  (a normal distribution reaching a negative mass) cannot be known in advance: it is its
  point's rows with the error, as is any point whose simulation fails.
- Rows: ``point``, the keys (dotted names as columns), ``sample``, ``seed``, ``allocation``,
  ``error``, then every metric measured (:data:`~dad_hil.results.metrics.METRIC_KEYS` and the
  demand figures) and in plant truth (``truth.<key>``, with the truth extras); per-drive values
  get one column per drive (``rms_current_a[1]``).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from dad_hil.config import Config, ConfigError, parse_config, to_dict
from dad_hil.control.allocations import Allocation
from dad_hil.errors import DadHilError, UsageError
from dad_hil.results.metrics import METRIC_KEYS, TRUTH_EXTRA_KEYS
from dad_hil.sim.studies import HEADLINE

__all__ = [
    "DISTRIBUTIONS",
    "LEAD_COLUMNS",
    "Sample",
    "SweepPlan",
    "lost_task_row",
    "metric_columns",
    "parse_sample",
    "plan_sweep",
    "report",
    "row_of_metrics",
    "run_sweep_task",
]

DISTRIBUTIONS = ("uniform", "normal", "loguniform")
"""``uniform(low,high)``, ``normal(mean,sd)``, ``loguniform(low,high)`` (0 < low < high)."""

LEAD_COLUMNS = ("point", "sample", "seed", "allocation", "error")
"""The columns of every row besides the keys and the metrics (the keys follow ``point``)."""

MEASURED_EXTRA = (
    "current_setpoint_clamped_cycles",
    "peak_abs_tau_d_nm",
    "p99_abs_tau_d_nm",
    "demand_over_twice_preload_fraction",
)
PER_DRIVE = ("rms_current_a", "peak_current_a")
_DRIVES = 2  # the config refuses any other number of drives

_SAMPLE_RE = re.compile(r"^\s*([^=\s]+)\s*=\s*([a-z]+)\s*\(\s*([^,()]+?)\s*,\s*([^,()]+?)\s*\)\s*$")


def _expand(key: str) -> list[str]:
    return [f"{key}[{d + 1}]" for d in range(_DRIVES)] if key in PER_DRIVE else [key]


def metric_columns() -> list[str]:
    """The metric columns of a row: measured, then ``truth.``-prefixed plant truth."""
    measured = [c for k in (*METRIC_KEYS, *MEASURED_EXTRA) for c in _expand(k)]
    truth = [f"truth.{c}" for k in (*METRIC_KEYS, *TRUTH_EXTRA_KEYS) for c in _expand(k)]
    return measured + truth


def row_of_metrics(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """The metric columns of one run's report (:attr:`~dad_hil.sim.studies.SimRun.metrics`)."""
    out: dict[str, Any] = {}
    truth = metrics.get("truth", {})
    for column in metric_columns():
        source, name = (truth, column[6:]) if column.startswith("truth.") else (metrics, column)
        key, _, drive = name.partition("[")
        value = source.get(key)
        if drive and isinstance(value, list):
            value = value[int(drive[:-1]) - 1]
        out[column] = value
    return out


# --- Monte-Carlo samples ------------------------------------------------------------------------


@dataclass(frozen=True)
class Sample:
    """One ``--sample KEY=DIST(a,b)``."""

    text: str
    key: str
    dist: str
    a: float
    b: float

    def draw(self, rng: np.random.Generator, n: int) -> npt.NDArray[np.float64]:
        """``n`` values from ``rng``."""
        if self.dist == "uniform":
            return rng.uniform(self.a, self.b, n)
        if self.dist == "normal":
            return rng.normal(self.a, self.b, n)
        return np.exp(rng.uniform(math.log(self.a), math.log(self.b), n))

    @property
    def typical(self) -> float:
        """A value inside the distribution (its median), checked against the config up front."""
        return (
            math.sqrt(self.a * self.b)
            if self.dist == "loguniform"
            else (self.a + self.b) / 2
            if self.dist == "uniform"
            else self.a
        )


def parse_sample(text: str) -> Sample:
    """``KEY=DIST(a,b)`` → :class:`Sample`; a one-line :class:`UsageError` naming the argument."""
    where = f"--sample {text!r}"
    m = _SAMPLE_RE.match(text)
    if m is None or m.group(2) not in DISTRIBUTIONS:
        raise UsageError(
            f"{where}: expected KEY=DIST(a,b), DIST one of {', '.join(DISTRIBUTIONS)}"
            " (e.g. rig.pendulum.mass_kg=uniform(0.2,0.4))"
        )
    key, dist = m.group(1), m.group(2)
    try:
        a, b = float(m.group(3)), float(m.group(4))
    except ValueError:
        raise UsageError(f"{where}: the parameters must be numbers") from None
    if not (math.isfinite(a) and math.isfinite(b)):
        raise UsageError(f"{where}: the parameters must be finite")
    if dist == "normal" and b <= 0:
        raise UsageError(f"{where}: the standard deviation must be > 0")
    if dist != "normal" and a >= b:
        raise UsageError(f"{where}: the low end must be below the high end")
    if dist == "loguniform" and a <= 0:
        raise UsageError(f"{where}: log-uniform needs 0 < low")
    return Sample(text, key, dist, a, b)


# --- the plan -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlanPoint:
    """One point: its values, and either its validated config (plain dict) or why it has none."""

    index: int
    values: dict[str, Any]
    sample: int | None
    config: dict[str, Any] | None
    source: str
    error: str | None = None


@dataclass(frozen=True)
class SweepPlan:
    """Every point of a sweep, validated, with what each task needs."""

    grid_keys: list[str]
    sample_keys: list[str]
    allocations: tuple[Allocation, ...]
    duration_s: float | None
    seed: int | None
    points: list[PlanPoint]

    @property
    def keys(self) -> list[str]:
        """The grid keys, then the sampled ones (the key columns of a row)."""
        return [*self.grid_keys, *self.sample_keys]

    @property
    def columns(self) -> list[str]:
        """Every column of a row, in order."""
        return ["point", *self.keys, *LEAD_COLUMNS[1:], *metric_columns()]

    def lead(self, point: PlanPoint, allocation: Allocation) -> dict[str, Any]:
        """The columns of a row before its metrics."""
        return {
            "point": point.index,
            **point.values,
            "sample": point.sample,
            "seed": self.seed,
            "allocation": allocation.value,
            "error": point.error,
        }

    def tasks(self) -> list[dict[str, Any]]:
        """One plain dictionary per runnable point and allocation (points with an error have none)."""
        return [
            {
                "lead": self.lead(p, a),
                "config": p.config,
                "source": p.source,
                "allocation": a.value,
                "duration_s": self.duration_s,
            }
            for p in self.points
            if p.error is None
            for a in self.allocations
        ]

    def error_rows(self) -> list[dict[str, Any]]:
        """The rows of the points refused before running (a Monte-Carlo draw the config refuses)."""
        blank = dict.fromkeys(metric_columns())
        return [
            {**self.lead(p, a), **blank} for p in self.points if p.error is not None for a in self.allocations
        ]


def _as_source(cfg: Config, source: str) -> Config:
    return dataclasses.replace(cfg, source=source)


def _check_key(raw: Mapping[str, Any], key: str, where: str) -> None:
    node: Any = raw
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            raise ConfigError(f"{where}: {key}: no such config key")
        node = node[part]
    if isinstance(node, dict | list):
        raise ConfigError(f"{where}: {key}: is a section, not a value")


def _point_source(values: Mapping[str, Any]) -> str:
    return "sweep point " + ", ".join(f"{k}={v}" for k, v in values.items())


def _grid_configs(
    cfg: Config, grid: Sequence[tuple[str, str, list[Any]]]
) -> list[tuple[dict[str, Any], Config]]:
    """Every grid point with its config; each value, then each combination, validated."""
    raw = to_dict(cfg)
    keys = [k for _, k, _ in grid]
    if len(set(keys)) != len(keys):
        raise UsageError(f"sweep: a key is given twice: {', '.join(keys)}")
    for text, key, _ in grid:
        _check_key(raw, key, f"sweep argument {text}")
    out = []
    for combo in itertools.product(*(v for _, _, v in grid)):
        values = dict(zip(keys, combo, strict=True))
        try:
            out.append((values, _as_source(cfg, _point_source(values)).with_changes(**values)))
        except ConfigError as exc:
            # A value that is wrong on its own is the argument's fault: name the argument.
            # One that is wrong only with the others' values (a zero preload is fine for a
            # single drive) is the point's.
            for (text, key, _), v in zip(grid, combo, strict=True):
                _as_source(cfg, f"sweep argument {text}").with_changes(**{key: v})
            raise exc from None
    return out


def _draws(cfg: Config, samples: Sequence[Sample], n: int, seed: int | None) -> list[dict[str, float]]:
    raw = to_dict(cfg)
    for s in samples:
        where = f"--sample {s.text}"
        _check_key(raw, s.key, where)
        _as_source(cfg, where).with_changes(**{s.key: s.typical})
    rng = np.random.default_rng(seed)
    columns = [s.draw(rng, n) for s in samples]
    return [{s.key: float(col[j]) for s, col in zip(samples, columns, strict=True)} for j in range(n)]


def plan_sweep(
    cfg: Config,
    grid: Sequence[tuple[str, str, list[Any]]],
    samples: Sequence[Sample] = (),
    n: int = 0,
    seed: int | None = None,
    allocations: Sequence[Allocation] = (),
    duration_s: float | None = None,
) -> SweepPlan:
    """Every point of the grid (``(argument text, key, values)`` triples) crossed with ``n`` draws
    of ``samples``, each validated (see the module docstring for what is refused and what
    becomes an error row)."""
    if not allocations:
        raise UsageError("--allocation: no allocation given")
    if not grid and not samples:
        raise UsageError("sweep: nothing to vary: give KEY=V1,V2,... and/or --sample KEY=DIST(a,b)")
    grid_keys = [k for _, k, _ in grid]
    for s in samples:
        if s.key in grid_keys or [t.key for t in samples].count(s.key) > 1:
            raise UsageError(f"--sample {s.text}: {s.key} is varied twice")
    draws: list[dict[str, float] | None] = list(_draws(cfg, samples, n, seed)) if samples else [None]
    points: list[PlanPoint] = []
    for values, point_cfg in _grid_configs(cfg, grid):
        for j, draw in enumerate(draws):
            index = len(points)
            if draw is None:
                points.append(PlanPoint(index, values, None, to_dict(point_cfg), point_cfg.source))
                continue
            both = {**values, **draw}
            source = f"{_point_source(both)} (sample {j})"
            try:
                c = _as_source(point_cfg, source).with_changes(**draw)
            except ConfigError as exc:
                points.append(PlanPoint(index, both, j, None, source, str(exc)))
                continue
            points.append(PlanPoint(index, both, j, to_dict(c), source))
    return SweepPlan(grid_keys, [s.key for s in samples], tuple(allocations), duration_s, seed, points)


# --- on the worker -----------------------------------------------------------------------------


def run_sweep_task(task: Mapping[str, Any]) -> dict[str, Any]:
    """Simulate one point and allocation (a dictionary of :meth:`SweepPlan.tasks`); one row.

    Never raises for the point's own failure: a config the simulator refuses (a D-AD
    allocation at zero preload) or a simulation that fails gives the row with its ``error``.
    """
    from dad_hil.sim.studies import check_preload, simulate_run

    row = dict(task["lead"])
    try:
        cfg = parse_config(task["config"], source=task["source"])
        alloc = check_preload(cfg, task["allocation"])
        metrics = simulate_run(cfg, alloc, task["duration_s"]).metrics
    except DadHilError as exc:
        return {**row, "error": " ".join(str(exc).split()), **dict.fromkeys(metric_columns())}
    except Exception as exc:  # a simulation error is the point's row, not a lost sweep
        text = " ".join(str(exc).split())
        return {
            **row,
            "error": f"simulation failed: {type(exc).__name__}: {text}",
            **dict.fromkeys(metric_columns()),
        }
    return {**row, **row_of_metrics(metrics)}


def lost_task_row(task: Mapping[str, Any], exc: BaseException) -> dict[str, Any]:
    """The row of a task the cluster lost (its worker died): the point's lead and the error."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return {
        **task["lead"],
        "error": f"lost on the cluster: {type(exc).__name__}: {text}",
        **dict.fromkeys(metric_columns()),
    }


# --- the nested report (JSON, Markdown, the figures) ---------------------------------------------


def report(plan: SweepPlan, rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The JSON of ``dad-hil sweep``: ``{"keys", "allocations", "rows": [{"point": {key: value},
    <allocation>: {<headline>..., "truth": {...}} or {"error": "..."}}]}`` (one entry per point
    that has rows, in point order; ``sample`` too for a Monte-Carlo sweep)."""
    by_point: dict[int, dict[str, Any]] = {}
    for r in sorted(rows, key=lambda r: r["point"]):
        entry = by_point.setdefault(r["point"], {"point": {k: r[k] for k in plan.keys}})
        if plan.sample_keys:
            entry["sample"] = r["sample"]
        if r["error"] is not None:
            entry[r["allocation"]] = {"error": r["error"]}
        else:
            cell: dict[str, Any] = {k: r[k] for k in HEADLINE}
            cell["truth"] = {k: r[f"truth.{k}"] for k in HEADLINE}
            entry[r["allocation"]] = cell
    return {
        "keys": plan.keys,
        "allocations": [a.value for a in plan.allocations],
        "seed": plan.seed,
        "rows": list(by_point.values()),
    }
