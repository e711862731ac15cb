"""What ``dad-hil identify`` writes: the raw data, a figure per test, the estimates, the config.

- ``identify.<experiment>.csv``: every cycle of each experiment as it crossed the bus (units in
  the column names: encoder counts, the angles they give in load radians, currents in A).
- ``identify.backlash.png`` (motor angle / N against load angle: the hysteresis loop of each
  mesh), ``identify.friction.png`` (each motor's friction against speed, with the fit),
  ``identify.gravity.png`` (the driving motor's torque at the load against sin θ) and
  ``identify.inertia.png`` (the free swing's acceleration and the fitted model).
- ``identify.json``: the estimates with their uncertainty, rig and wall seconds per experiment.
- ``--write-config NEW.yaml``: the whole config with the estimates filled in
  (:meth:`~dad_hil.identify.session.Identification.config_changes`), validated before it is written.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from dad_hil.config import Config, parse_config, to_dict
from dad_hil.errors import writing
from dad_hil.identify.session import Identification
from dad_hil.results.plots import _plt, save_figure

__all__ = ["format_estimates", "write_config", "write_data", "write_figures"]

DPI = 110


def write_data(ident: Identification, cfg: Config, out: Path) -> list[Path]:
    """One CSV per experiment (what crossed the bus, per cycle)."""
    n = cfg.rig.gear.ratio
    qm = 2.0 * math.pi / cfg.rig.sensors.motor_encoder_cpr
    ql = 2.0 * math.pi / cfg.rig.sensors.load_encoder_cpr
    paths = []
    for name, run in ident.runs.items():
        s = run.series
        cols = {
            "t_s": s["t"],
            "load_counts": s["load_counts"],
            "motor1_counts": s["motor1_counts"],
            "motor2_counts": s["motor2_counts"],
            "load_rad": (s["load_counts"] + 0.5) * ql,
            "motor1_over_ratio_rad": s["motor1_counts"] * qm / n,
            "motor2_over_ratio_rad": s["motor2_counts"] * qm / n,
            "i1_cmd_a": s["i1_cmd"],
            "i2_cmd_a": s["i2_cmd"],
            "i1_meas_a": s["i1_meas"],
            "i2_meas_a": s["i2_meas"],
        }
        path = out / f"identify.{name}.csv"
        with writing(path):
            np.savetxt(
                path,
                np.column_stack(list(cols.values())),
                delimiter=",",
                header=",".join(cols),
                comments="",
                fmt="%.9g",
            )
        paths.append(path)
    return paths


def write_figures(ident: Identification, cfg: Config, out: Path) -> list[Path]:
    """The figure of each test that ran (``identify.<test>.png``)."""
    paths = []
    for test, draw in _FIGURES.items():
        if test in ident.estimates:
            path = out / f"identify.{test}.png"
            with _figure(path, *_FIGSIZE[test]) as axes:
                draw(ident, cfg, axes)
            paths.append(path)
    return paths


@contextlib.contextmanager
def _figure(path: Path, ncols: int, width: float) -> Iterator[list[Any]]:
    """A figure of ``ncols`` panels; on leaving: grid, legend, layout, written to ``path`` and closed."""
    plt = _plt()
    fig, axes = plt.subplots(1, ncols, figsize=(width, 4.5), squeeze=False)
    panels = list(axes[0])
    try:
        yield panels
    except BaseException:
        plt.close(fig)
        raise
    for ax in panels:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, DPI)  # closes it


def _backlash_figure(ident: Identification, cfg: Config, axes: list[Any]) -> None:
    """Motor angle / N against load angle for each mesh's reversal run, the edges used marked."""
    n = cfg.rig.gear.ratio
    qm = 2.0 * math.pi / cfg.rig.sensors.motor_encoder_cpr
    ql = 2.0 * math.pi / cfg.rig.sensors.load_encoder_cpr
    for m, ax in enumerate(axes):
        name = f"backlash-motor{m + 1}"
        s, fit = ident.runs[name].series, ident.fits[name]
        mot = s[f"motor{m + 1}_counts"] * qm / n
        ax.plot(
            1e3 * (s["load_counts"] + 0.5) * ql, 1e3 * mot, lw=0.8, label="motor / N vs load (count centre)"
        )
        e = fit["edges"]
        edge_load = np.maximum(s["load_counts"][e], s["load_counts"][e - 1]) * ql
        ax.plot(1e3 * edge_load, 1e3 * mot[e], ".", ms=4, label="load-encoder edges used")
        est = ident.estimates["backlash"][f"mesh{m + 1}_backlash_deg"]
        ax.set_title(f"mesh {m + 1}: gap {est.value:.4f} ± {est.sigma:.4f}°")
        ax.set_xlabel("load angle [mrad]")
        ax.set_ylabel(f"motor {m + 1} angle / N [mrad]")


def _friction_figure(ident: Identification, cfg: Config, axes: list[Any]) -> None:
    """Each motor's friction (segment means, motor in its gap) against speed, with the fitted line."""
    (ax,) = axes
    for m, fit in sorted(ident.fits["follower"].items()):
        w, tau = fit["speeds_rad_s"], fit["torques_nm"]
        tc, b = fit["coulomb_friction_nm"].value, fit["viscous_friction_nms"].value
        ax.plot(w, 1e3 * tau, "o", label=f"motor {m + 1}: segment means")
        grid = np.linspace(min(w.min(), -1.0), max(w.max(), 1.0), 200)
        ax.plot(
            grid, 1e3 * (tc * np.sign(grid) + b * grid), "-", lw=1, label=f"motor {m + 1}: T_c sgn ω + b ω"
        )
    ax.set_xlabel("motor speed [rad/s]")
    ax.set_ylabel("friction torque [mN·m]")
    ax.set_title("friction of each motor (the other drives the load)")


def _gravity_figure(ident: Identification, cfg: Config, axes: list[Any]) -> None:
    """The driving motor's torque at the load against sin θ on the constant-speed segments."""
    (ax,) = axes
    ql = 2.0 * math.pi / cfg.rig.sensors.load_encoder_cpr
    for d, fit in sorted(ident.fits["driver"].items()):
        s = ident.runs[f"sweep-motor{d + 1}"].series
        rows = fit["rows"]
        ax.plot(
            np.sin((s["load_counts"][rows] + 0.5) * ql),
            fit["torque"][rows],
            ",",
            label=f"motor {d + 1} drives",
        )
    mgl = ident.estimates["gravity"]["mgl_nm"]
    grid = np.linspace(-1.0, 1.0, 3) * math.sin(cfg.identify.sweep_amplitude_rad)
    ax.plot(grid, mgl.value * grid, "k--", lw=1, label=f"m·g·l = {mgl.value:.4g} ± {mgl.sigma:.2g} N·m")
    ax.set_xlabel("sin θ (load encoder)")
    ax.set_ylabel("N·K_t·i of the driving motor [N·m]")
    ax.set_title("gravity: torque at the load on the constant-speed sweeps")


def _inertia_figure(ident: Identification, cfg: Config, axes: list[Any]) -> None:
    """The free swing's acceleration (Savitzky-Golay of the load encoder) and the fitted model."""
    (ax,) = axes
    fit = ident.fits["swing"]
    s = ident.runs["swing"].series
    rows = fit["rows"]
    a, beta = fit["x"]
    theta, acc = fit["theta"], fit["acc"]
    w = np.gradient(theta, s["t"])
    ax.plot(s["t"][rows], acc[rows], lw=1, label="θ̈ from the load encoder")
    ax.plot(
        s["t"][rows],
        -a * np.sin(theta[rows]) - beta * w[rows],
        "--",
        lw=1,
        label="fit: −(mgl/J) sin θ − (b/J) θ̇",
    )
    j = ident.estimates["inertia"]["inertia_kgm2"]
    ax.set_title(f"free swing: mgl/J = {a:.4g} 1/s², J = {j.value:.4g} ± {j.sigma:.2g} kg·m²")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("load acceleration [rad/s²]")


_FIGURES: dict[str, Callable[[Identification, Config, list[Any]], None]] = {
    "backlash": _backlash_figure,
    "friction": _friction_figure,
    "gravity": _gravity_figure,
    "inertia": _inertia_figure,
}
"""Each test's figure, drawn into the panels :func:`_figure` made."""
_FIGSIZE = {"backlash": (2, 10.0), "friction": (1, 7.0), "gravity": (1, 7.0), "inertia": (1, 8.0)}
"""Each figure's panels and width in inches."""


def write_config(ident: Identification, cfg: Config, path: Path) -> Path:
    """The whole config with the estimates filled in, validated (as ``check-config`` will) before writing."""
    changes = ident.config_changes(cfg)
    new = cfg.with_changes(**changes)
    raw = to_dict(new)
    parse_config(raw, source=str(path))
    header = (
        "# dad-hil config with the rig parameters identified by `dad-hil identify`\n"
        f"# from {cfg.source}; identified keys: {', '.join(sorted(changes))}\n"
    )
    with writing(path):
        path.write_text(header + yaml.safe_dump(raw, sort_keys=False, allow_unicode=True), encoding="utf-8")
    return path


def format_estimates(ident: Identification, cfg: Config) -> list[str]:
    """The estimates as lines for the terminal, then rig seconds per experiment."""
    lines = []
    for test, values in ident.estimates.items():
        lines.append(f"== {test} ==")
        for key, e in values.items():
            lines.append(f"  {key:<34} {e.value:>12.5g} ± {e.sigma:<9.2g} {e.unit:<10} {e.note}")
    secs = ident.rig_seconds()
    lines.append(
        "rig time: "
        + ", ".join(f"{k} {v:.1f} s" for k, v in secs.items())
        + f" (total {sum(secs.values()):.1f} s)"
    )
    return lines
