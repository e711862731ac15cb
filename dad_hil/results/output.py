"""Writing a run's results: named time series (NPZ or CSV), the metrics JSON, the figures.

Layout of an output folder (one prefix per run, so ``compare`` writes both allocations side by side)::

    <prefix>.npz | <prefix>.csv    time series, one named column per signal
    <prefix>.metrics.json          metrics (same keys for simulate, run and analyze)
    <prefix>.position.png          angle, reference and error
    <prefix>.torques.png           net torque and the two drive torques

:func:`write_run` writes that set for one run; every command that writes an output folder
(``simulate``, ``compare``, ``run``, ``analyze``) goes through it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from dad_hil.errors import DadHilError, UsageError, writing
from dad_hil.results.plots import plot_position, plot_torques

__all__ = [
    "csv_column",
    "ensure_out_dir",
    "json_safe",
    "write_figures",
    "write_metrics",
    "write_run",
    "write_series",
]


def ensure_out_dir(path: Path) -> Path:
    """Create the output folder (and parents); one clear error if that is impossible."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DadHilError(f"{path}: cannot create output folder: {exc.strerror}") from exc
    if not path.is_dir():
        raise DadHilError(f"{path}: output path exists and is not a folder")
    return path


def json_safe(obj: Any) -> Any:
    """Convert numpy scalars/arrays and non-finite floats into strict-JSON values."""
    if isinstance(obj, Mapping):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [json_safe(v) for v in obj.tolist()]
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        f = float(obj)
        return f if math.isfinite(f) else None
    return obj


_CSV_UNITS = {
    "t": "s",
    "r": "rad",
    "theta": "rad",
    "error": "rad",
    "true_theta": "rad",
    "omega_est": "rad_s",
    "true_omega": "rad_s",
    "tau_d": "nm",
    "tau1_cmd": "nm",
    "tau2_cmd": "nm",
    "true_mesh_tau1": "nm",
    "true_mesh_tau2": "nm",
    "true_peak_mesh_tau": "nm",
    "i1_cmd": "a",
    "i2_cmd": "a",
    "i1_meas": "a",
    "i2_meas": "a",
    "true_i1": "a",
    "true_i2": "a",
    "clamped": "flag",
    "feedback_ok": "flag",
    "state1": "code",
    "state2": "code",
    "nominal": "fraction",
    "worst_case": "fraction",
}
"""The unit of each signal whose name does not carry one (config style: ``_rad_s`` is rad/s,
``_nm`` N·m at the load, ``_a`` amperes, ``_flag`` 0/1, ``_code`` a drive state number)."""


def csv_column(name: str) -> str:
    """A series' CSV column: its name with its unit, e.g. ``theta`` → ``theta_rad``.

    Only the CSV header says it: the ``.npz`` keys and the in-memory series keep the plain names
    (:mod:`dad_hil.series`), which every reader of a series uses.
    """
    if name in _CSV_UNITS:
        return f"{name}_{_CSV_UNITS[name]}"
    return name


def write_series(series: Mapping[str, npt.NDArray[np.float64]], path_prefix: Path, fmt: str) -> Path:
    """Write the time series as ``.npz`` (compressed, keys = signal names) or ``.csv`` (header =
    signal names with their units, :func:`csv_column`)."""
    if fmt == "npz":
        path = path_prefix.with_suffix(".npz")
        arrays: dict[str, Any] = {k: np.asarray(v) for k, v in series.items()}
        with writing(path):
            np.savez_compressed(path, **arrays)
        return path
    if fmt == "csv":
        path = path_prefix.with_suffix(".csv")
        names = list(series)
        table = np.column_stack([np.asarray(series[n], dtype=float) for n in names])
        header = ",".join(csv_column(n) for n in names)
        with writing(path):
            np.savetxt(path, table, delimiter=",", header=header, comments="", fmt="%.9g")
        return path
    raise UsageError(f"unknown series format {fmt!r} (npz | csv)")


def write_metrics(metrics: Mapping[str, Any], path: Path) -> Path:
    """Write metrics as pretty, strict JSON."""
    text = json.dumps(json_safe(metrics), indent=2, allow_nan=False) + "\n"
    with writing(path):
        path.write_text(text, encoding="utf-8")
    return path


def write_figures(series: Mapping[str, npt.NDArray[np.float64]], path_prefix: Path, title: str) -> list[Path]:
    """The per-run figures (position/error and torques)."""
    return [
        plot_position(series, path_prefix.parent / f"{path_prefix.name}.position.png", title),
        plot_torques(series, path_prefix.parent / f"{path_prefix.name}.torques.png", title),
    ]


def write_run(
    prefix: str,
    series: Mapping[str, npt.NDArray[np.float64]],
    metrics: Mapping[str, Any],
    *,
    out_dir: Path | None,
    series_format: str = "npz",
    extra_series: Mapping[str, Mapping[str, npt.NDArray[np.float64]]] | None = None,
    plot_dir: Path | None = None,
    title: str = "",
    plot_series: Mapping[str, npt.NDArray[np.float64]] | None = None,
) -> list[Path]:
    """Write one run's output set (layout: module docstring); returns the paths in writing order.

    In ``out_dir`` (skipped when None): ``<prefix>.<series_format>``, then one
    ``<prefix>-<name>.<series_format>`` per ``extra_series`` entry (e.g. analyze's bus load),
    then ``<prefix>.metrics.json``. In ``plot_dir`` (no figures when None): the per-run figures
    titled ``title``, drawn from ``plot_series`` when given (a decimated copy for a huge log)
    and from ``series`` otherwise. The folders must exist (:func:`ensure_out_dir`).
    """
    paths: list[Path] = []
    if out_dir is not None:
        paths.append(write_series(series, out_dir / prefix, series_format))
        for name, extra in (extra_series or {}).items():
            paths.append(write_series(extra, out_dir / f"{prefix}-{name}", series_format))
        paths.append(write_metrics(metrics, out_dir / f"{prefix}.metrics.json"))
    if plot_dir is not None:
        drawn = plot_series if plot_series is not None else series
        paths += write_figures(drawn, plot_dir / prefix, title)
    return paths
