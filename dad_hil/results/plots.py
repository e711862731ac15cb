"""PNG figures in the style of the paper: position/error (Fig. 4 left), drive torques (Fig. 3),
single vs D-AD error (Fig. 4 right), and the sweep figures. Used by simulate, compare, sweep, run
and analyze alike.

matplotlib is imported lazily with the non-interactive Agg backend, so nothing needs a display.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from dad_hil.control.allocations import Allocation
from dad_hil.errors import writing

__all__ = [
    "allocation_style",
    "bus_load_figure",
    "error_comparison_figure",
    "key_label",
    "plot_error_comparison",
    "plot_position",
    "plot_sweep_distributions",
    "plot_sweep_lines",
    "plot_sweep_ratios",
    "plot_torques",
    "position_figure",
    "save_figure",
    "torque_figure",
]

Series = Mapping[str, npt.NDArray[np.float64]]


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: Path, dpi: int) -> None:
    """Write ``fig`` as a PNG and close it; a file that cannot be written is one line (DadHilError)."""
    try:
        with writing(path):
            fig.savefig(path, dpi=dpi)
    finally:
        _plt().close(fig)


def _label(name: str) -> str:
    """Legend text of an allocation name (other labels pass through)."""
    try:
        return Allocation(name).label
    except ValueError:
        return name


def _steady_start(t: npt.NDArray[np.float64]) -> float:
    """Start of the metrics' steady window (second half of the run), for zoomed panels."""
    return float(t[0] + 0.5 * (t[-1] - t[0])) if len(t) else 0.0


def plot_position(series: Series, path: Path, title: str) -> Path:
    """Write :func:`position_figure` to ``path``."""
    save_figure(position_figure(series, title), path, dpi=110)
    return path


def position_figure(series: Series, title: str) -> Any:
    """Load angle with its reference, the tracking error, and the steady-state error zoomed in.

    Panels: angle θ and reference r [rad]; the error θ − r over the whole run [mrad] -- left out
    when r is constant, where it would only repeat the angle panel shifted; and the steady
    window (second half of the run, where the metrics' steady RMS is taken) at its own scale
    [mrad], so a steady-state error of a few mrad is not squeezed into the baseline. With plant
    truth in the series (simulation, embedded emulator) the true angle and error are drawn
    beside the encoder's.
    """
    plt = _plt()
    t = series["t"]
    truth = "true_theta" in series
    r = series["r"]
    constant_r = len(r) == 0 or bool(np.all(r == r[0]))
    n = 2 if constant_r else 3
    fig, axes = plt.subplots(n, 1, figsize=(8, 2.1 * n + 1.2), layout="constrained")
    ax1 = axes[0]
    ax1.plot(t, r, "k--", lw=1.0, label="reference r")
    ax1.plot(t, series["theta"], "C0", lw=1.0, label="load angle θ (encoder)")
    if truth:
        ax1.plot(t, series["true_theta"], "C2", lw=0.8, ls=":", label="load angle θ (plant truth)")
    ax1.set_ylabel("angle [rad]")
    ax1.set_xlabel("time [s]")
    ax1.legend(loc="best", fontsize=8)
    ax1.set_title(title)
    e_mrad = (series["theta"] - r) * 1e3
    true_mrad = (series["true_theta"] - r) * 1e3 if truth else None
    if not constant_r:
        _error_lines(axes[1], t, e_mrad, true_mrad)
        axes[1].set_ylabel("error θ − r [mrad]")
        axes[1].set_title("tracking error", fontsize=9)
    steady = t >= _steady_start(t)
    _error_lines(axes[-1], t[steady], e_mrad[steady], None if true_mrad is None else true_mrad[steady])
    axes[-1].set_ylabel("error θ − r [mrad]")
    axes[-1].set_title("steady-state error (second half of the run)", fontsize=9)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    return fig


def _error_lines(
    ax: Any, t: npt.NDArray[np.float64], e: npt.NDArray[np.float64], true_e: npt.NDArray[np.float64] | None
) -> None:
    """The encoder's error (and the true one) on ``ax``, with a time axis label."""
    ax.plot(t, e, "C3", lw=0.8, label="encoder")
    if true_e is not None:
        ax.plot(t, true_e, "C2", lw=0.8, alpha=0.9, label="plant truth")
        ax.legend(loc="best", fontsize=8)
    ax.set_xlabel("time [s]")


def _torque_lines(ax: Any, t: npt.NDArray[np.float64], series: Series, two_drives: bool) -> None:
    # The net torque is drawn first, thin and faint, beneath the two drives (zorder), so at
    # steady state -- where τ₁ ≈ −τ₂ and τ_d ≈ 0 -- all three stay visible; τ₂ is dashed on top
    # of τ₁ so that where they coincide (fading preload, shared direction) both still show.
    if not two_drives:  # one drive: its torque is the net torque, one line says both
        ax.plot(t, series["tau1_cmd"], color="C0", lw=1.0, label="drive 1 τ₁ = net τ_d (single drive)")
    else:
        ax.plot(t, series["tau_d"], color="k", lw=0.8, alpha=0.7, zorder=1, label="net τ_d = τ₁ + τ₂")
        ax.plot(t, series["tau1_cmd"], color="C0", lw=1.6, zorder=2, label="drive 1 τ₁")
        ax.plot(
            t,
            series["tau2_cmd"],
            color="C1",
            lw=1.0,
            ls=(0, (4, 2)),
            zorder=3,
            label="drive 2 τ₂ (anti-drive)",
        )
    ax.set_ylabel("torque at the load [N·m]")
    ax.grid(True, alpha=0.3)


def plot_torques(series: Series, path: Path, title: str) -> Path:
    """Write :func:`torque_figure` to ``path``."""
    save_figure(torque_figure(series, title), path, dpi=110)
    return path


def torque_figure(series: Series, title: str) -> Any:
    """Net driving torque τ_d with the two drives' commanded torques at the load (paper Fig. 3).

    Top: the whole run. Bottom: the last two seconds (or the last 10 % of a shorter run) at
    their own scale, where the steady-state torques of D-AD sit near ±τ_g.
    """
    plt = _plt()
    t = series["t"]
    two = bool(np.any(series["tau2_cmd"] != 0.0))
    fig, (ax1, ax2) = plt.subplots(
        2, 1, figsize=(8, 6.4), gridspec_kw={"height_ratios": [3, 2]}, layout="constrained"
    )
    _torque_lines(ax1, t, series, two)
    ax1.set_xlabel("time [s]")
    ax1.set_title(title)
    span = min(2.0, 0.1 * float(t[-1] - t[0])) if len(t) > 1 else 0.0
    zoom = t >= t[-1] - span if len(t) else np.zeros(0, dtype=bool)
    zs = {k: series[k][zoom] for k in ("tau_d", "tau1_cmd", "tau2_cmd")}
    _torque_lines(ax2, t[zoom], zs, two)
    ax2.set_title(f"last {span:.3g} s", fontsize=9)
    ax2.set_xlabel("time [s]")
    # One legend below both panels, where it hides no line.
    fig.legend(*ax1.get_legend_handles_labels(), loc="outside lower center", ncol=3, fontsize=8)
    return fig


_COLORS = {Allocation.SINGLE: "C0", Allocation.DAD_CONSTANT: "C3", Allocation.DAD_FADING: "C2"}
_STYLES = {Allocation.SINGLE: "-", Allocation.DAD_CONSTANT: "-", Allocation.DAD_FADING: "--"}


def allocation_style(name: str) -> dict[str, Any]:
    """Colour and line style of an allocation, the same in every figure."""
    try:
        a = Allocation(name)
    except ValueError:
        return {}
    return {"color": _COLORS[a], "ls": _STYLES[a]}


def plot_error_comparison(runs: Sequence[tuple[str, Series]], path: Path, title: str) -> Path:
    """Write :func:`error_comparison_figure` to ``path``."""
    save_figure(error_comparison_figure(runs, title), path, dpi=110)
    return path


def error_comparison_figure(runs: Sequence[tuple[str, Series]], title: str) -> Any:
    """Tracking error of several runs (paper Fig. 4 right), in plant truth when the series have it.

    Top: the whole run [rad]. Bottom: the steady window (second half) at its own scale [mrad].
    Each run is named for people (:attr:`~dad_hil.control.allocations.Allocation.label`).
    """
    plt = _plt()
    truth = all("true_theta" in s for _, s in runs)
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6.4), layout="constrained")
    for label, s in runs:
        e = (s["true_theta"] if truth else s["theta"]) - s["r"]
        style = allocation_style(label)
        ax1.plot(s["t"], e, lw=0.9, label=_label(label), **style)
        steady = s["t"] >= _steady_start(s["t"])
        ax2.plot(s["t"][steady], e[steady] * 1e3, lw=0.9, label=_label(label), **style)
    what = "plant truth" if truth else "encoder"
    ax1.set_ylabel(f"error θ − r, {what} [rad]")
    ax1.set_title(title)
    ax2.set_ylabel(f"error, {what} [mrad]")
    ax2.set_title("steady window (second half of the run)", fontsize=9)
    for ax in (ax1, ax2):
        ax.set_xlabel("time [s]")
        ax.grid(True, alpha=0.3)
    fig.legend(*ax1.get_legend_handles_labels(), loc="outside lower center", ncol=len(runs), fontsize=9)
    return fig


def bus_load_figure(
    bus_load: Mapping[str, npt.NDArray[np.float64]],
    bin_s: float,
    span_s: float,
    sync: tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]] | None,
    period_s: float,
    title: str,
) -> Any:
    """Bus load over time (top) and the SYNC-to-SYNC interval (bottom) of one log.

    ``bus_load``: bin starts ``t`` [s] and the ``nominal`` and ``worst_case`` load fractions per
    bin of ``bin_s``; only the whole bins of the log's ``span_s`` are drawn (the last, partial
    bin would show a load the bus never had), each as a step over its whole width. ``sync``:
    (time [s], interval [s]) pairs, or None. The nominal period ``period_s`` is a labelled line.
    """
    plt = _plt()
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 5.5), layout="constrained")
    whole = max(1, int(span_s // bin_s)) if bin_s > 0 else len(bus_load["t"])
    t = np.asarray(bus_load["t"])[:whole]
    edges = np.append(t, t[-1] + bin_s) if len(t) else t
    for key, color, lw, label in (
        ("nominal", "C0", 0.9, "nominal (no stuffing)"),
        ("worst_case", "C3", 0.7, "worst-case stuffing"),
    ):
        if len(t):
            v = np.asarray(bus_load[key])[:whole] * 100.0
            ax1.stairs(v, edges, color=color, lw=lw, label=label, baseline=None)
    ax1.set_ylabel(f"bus load [%] per {bin_s:g} s bin")
    ax1.set_xlabel("time since the first frame [s]")
    ax1.legend(loc="best", fontsize=8)
    ax1.set_title(title)
    if sync is not None and len(sync[0]):
        ax2.plot(sync[0], sync[1] * 1e3, "C2", lw=0.6, label="SYNC interval")
    ax2.axhline(period_s * 1e3, color="k", ls="--", lw=0.8, label=f"nominal period {period_s * 1e3:g} ms")
    ax2.legend(loc="best", fontsize=8)
    ax2.set_ylabel("SYNC interval [ms]")
    ax2.set_xlabel("time [s]")
    for ax in (ax1, ax2):
        ax.grid(True, alpha=0.3)
    return fig


def _nan(v: Any) -> float:
    return math.nan if v is None else float(v)


def plot_sweep_lines(result: Mapping[str, Any], metrics: Sequence[str], path: Path) -> Path:
    """A one-key ``sweep``: each metric against the value, per allocation; plant truth solid with
    dots, measured dotted with crosses (same colour). Never-settled points are missing."""
    plt = _plt()
    key = result["keys"][0]
    rows = result["rows"]
    try:
        xs = [float(r["point"][key]) for r in rows]
    except (TypeError, ValueError):
        xs = list(range(len(rows)))
    fig, axes = plt.subplots(
        len(metrics),
        1,
        sharex=True,
        figsize=(7.5, 2.0 * len(metrics) + 0.8),
        squeeze=False,
        layout="constrained",
    )
    axes = axes[:, 0]
    for ax, metric in zip(axes, metrics, strict=True):
        for a in result["allocations"]:
            style = allocation_style(a)
            color = style.get("color")
            label = Allocation(a).label
            truth = [_nan(r.get(a, {}).get("truth", {}).get(metric)) for r in rows]
            meas = [_nan(r.get(a, {}).get(metric)) for r in rows]
            ax.plot(xs, truth, marker="o", color=color, ls=style.get("ls", "-"), label=f"{label}, truth")
            ax.plot(xs, meas, marker="x", color=color, ls=":", alpha=0.6, label=f"{label}, measured")
        ax.set_ylabel(metric_label(metric), fontsize=8)
        ax.grid(True, alpha=0.3)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncol=2, fontsize=7)
    fig.suptitle(f"dad-hil sweep over {key_label(key)}", fontsize=10)
    axes[0].set_title("missing points: never settled, or the run failed", fontsize=8)
    axes[-1].set_xlabel(key_label(key))
    save_figure(fig, path, dpi=100)
    return path


def _ratio_cell(dad: Any, single: Any) -> tuple[float, str]:
    """Colour value and text of one D-AD / single cell; "never settled" counts as infinitely late."""
    if dad is not None and single is None:
        return 0.0, "single\nnever"
    if dad is None and single is not None:
        return 2.0, "D-AD\nnever"
    if dad is None:
        return math.nan, "both\nnever"
    if not single:
        return math.nan, "—"
    r = float(dad) / float(single)
    return r, f"{r:.2f}" if r >= 0.1 else f"{r:.2g}"


def plot_sweep_ratios(result: Mapping[str, Any], path: Path) -> Path:
    """A two-key ``sweep``: per D-AD allocation, grids of the plant-truth ratios D-AD / single of
    5 % and 2 % settling and steady RMS (< 1: D-AD better; where one of them never settled the
    cell says so, coloured as D-AD winning or losing)."""
    plt = _plt()
    k1, k2 = result["keys"]
    rows = result["rows"]
    v1 = list(dict.fromkeys(r["point"][k1] for r in rows))
    v2 = list(dict.fromkeys(r["point"][k2] for r in rows))
    dads = [a for a in result["allocations"] if Allocation(a).is_dad]
    metrics = (
        ("settling_time_5pct_s", "5 % settling"),
        ("settling_time_2pct_s", "2 % settling"),
        ("rms_error_steady_rad", "steady RMS error"),
    )
    fig, axes = plt.subplots(
        len(dads),
        len(metrics),
        figsize=(3.4 * len(metrics) + 1.2, 3.0 * len(dads) + 0.4),
        squeeze=False,
        layout="constrained",
    )
    im = None
    # a cell with no ratio (both never settle, a failed run) is grey and says why, never blank
    cmap = plt.get_cmap("RdYlGn_r").with_extremes(bad="0.82")
    for i, a in enumerate(dads):
        for j, (metric, what) in enumerate(metrics):
            ax = axes[i][j]
            values = [[math.nan] * len(v2) for _ in v1]
            texts = [[""] * len(v2) for _ in v1]
            for r in rows:
                y, x = v1.index(r["point"][k1]), v2.index(r["point"][k2])
                dad, single = r.get(a, {}), r.get(Allocation.SINGLE.value, {})
                if "truth" not in dad or "truth" not in single:
                    values[y][x], texts[y][x] = math.nan, "error"
                    continue
                values[y][x], texts[y][x] = _ratio_cell(dad["truth"][metric], single["truth"][metric])
            im = ax.imshow(values, cmap=cmap, vmin=0.0, vmax=2.0, origin="lower", aspect="auto")
            for y, row_texts in enumerate(texts):
                for x, text in enumerate(row_texts):
                    ax.text(x, y, text, ha="center", va="center", fontsize=7)
            ax.set_xticks(range(len(v2)), [f"{v:.4g}" if isinstance(v, float) else str(v) for v in v2])
            ax.set_yticks(range(len(v1)), [f"{v:.4g}" if isinstance(v, float) else str(v) for v in v1])
            ax.set_xlabel(key_label(k2), fontsize=8)
            ax.set_ylabel(key_label(k1), fontsize=8)
            ax.set_title(f"{what}: {Allocation(a).label} / single", fontsize=8)
    if im is not None:
        fig.colorbar(im, ax=axes, shrink=0.8, label="plant truth, D-AD / single (< 1: D-AD better)")
    fig.suptitle(
        f"D-AD against one drive over {key_label(k1)} and {key_label(k2)} (plant truth)", fontsize=10
    )
    save_figure(fig, path, dpi=100)
    return path


_UNITS = {
    "deg": "deg",
    "rad": "rad",
    "kg": "kg",
    "m": "m",
    "nm": "N·m",
    "nms": "N·m·s",
    "kgm2": "kg·m²",
    "ohm": "Ω",
    "h": "H",
    "a": "A",
    "v": "V",
    "s": "s",
    "hz": "Hz",
    "j": "J",
    "pct": "%",
    "rad_s": "rad/s",
    "nm_per_rad": "N·m/rad",
    "nm_per_a": "N·m/A",
    "per_nm": "1/(N·m)",
}


def key_label(key: str) -> str:
    """Readable axis text of a dotted config key: ``rig.gear.backlash_deg`` → "gear backlash [deg]"."""
    parts = key.split(".")
    leaf = parts[-1]
    unit = ""
    for suffix in sorted(_UNITS, key=len, reverse=True):
        if leaf.endswith("_" + suffix):
            leaf, unit = leaf[: -len(suffix) - 1], _UNITS[suffix]
            break
    section = parts[-2] if len(parts) > 1 and parts[-2] not in ("rig",) else ""
    text = " ".join(w for w in (section, leaf.replace("_", " ")) if w)
    return f"{text} [{unit}]" if unit else text


_METRIC_LABELS = {
    "settling_time_2pct_s": "2 % settling [s]",
    "settling_time_5pct_s": "5 % settling [s]",
    "rms_error_steady_rad": "steady RMS error [rad]",
    "limit_cycle_amplitude_rad": "limit-cycle amplitude [rad]",
    "gap_open_time_s": "time free in the gap [s]",
    "copper_loss_j": "copper loss [J]",
}


def metric_label(metric: str) -> str:
    """Readable axis text of a metric key."""
    return _METRIC_LABELS.get(metric, metric.replace("_", " "))


def _ecdf(ax: Any, values: Sequence[Any], n_all: int, style: dict[str, Any], label: str) -> None:
    """One ECDF over all ``n_all`` runs: a run with no value (never settled) keeps the curve below
    1, and the legend says how many."""
    finite = sorted(float(v) for v in values if v is not None)
    missing = n_all - len(finite)
    if finite:
        ys = [(i + 1) / n_all for i in range(len(finite))]
        ax.step(
            finite,
            ys,
            where="post",
            color=style.get("color"),
            ls=style.get("ls", "-"),
            label=f"{label}" + (f" ({missing} of {n_all} never)" if missing else ""),
        )
    else:
        ax.plot([], [], color=style.get("color"), label=f"{label} (none of {n_all})")


def plot_sweep_distributions(rows: Sequence[Mapping[str, Any]], plan: Any, path: Path) -> Path:
    """A Monte-Carlo ``sweep``: per allocation, the distribution (ECDF over all runs) of the
    plant-truth 5 % settling, steady RMS error and copper loss. Runs that never settle (or
    failed) hold the curve below 1, and the legend counts them."""
    plt = _plt()
    metrics = ("settling_time_5pct_s", "rms_error_steady_rad", "copper_loss_j")
    fig, axes = plt.subplots(
        1, len(metrics), figsize=(4.0 * len(metrics), 3.6), squeeze=False, layout="constrained"
    )
    for ax, metric in zip(axes[0], metrics, strict=True):
        for a in plan.allocations:
            mine = [r for r in rows if r["allocation"] == a.value]
            _ecdf(ax, [r[f"truth.{metric}"] for r in mine], len(mine), allocation_style(a.value), a.label)
        ax.set_xlabel(f"{metric_label(metric)}, plant truth", fontsize=8)
        ax.set_ylabel("fraction of runs ≤ x", fontsize=8)
        ax.set_ylim(0, 1.02)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    varied = ", ".join(key_label(k) for k in plan.sample_keys)
    fig.suptitle(f"Monte-Carlo over {varied}: {len(plan.points)} points (seed {plan.seed})", fontsize=10)
    save_figure(fig, path, dpi=100)
    return path
