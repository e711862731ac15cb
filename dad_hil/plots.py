"""PNG figures in the style of the paper: position/error (Fig. 4 left), drive torques (Fig. 3),
single vs D-AD error (Fig. 4 right). Used by simulate, compare, run and analyze alike.

matplotlib is imported lazily with the non-interactive Agg backend, so nothing needs a display.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["plot_error_comparison", "plot_position", "plot_torques"]

Series = Mapping[str, npt.NDArray[np.float64]]


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_position(series: Series, path: Path, title: str) -> Path:
    """Load angle with its reference (top) and the tracking error (bottom)."""
    plt = _plt()
    t = series["t"]
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(8, 5.5))
    ax1.plot(t, series["r"], "k--", lw=1.0, label="reference r")
    ax1.plot(t, series["theta"], "C0", lw=1.0, label="load angle θ (encoder)")
    ax1.set_ylabel("angle [rad]")
    ax1.legend(loc="best")
    ax1.grid(True, alpha=0.3)
    ax1.set_title(title)
    ax2.plot(t, series["theta"] - series["r"], "C3", lw=0.8)
    ax2.set_ylabel("error θ − r [rad]")
    ax2.set_xlabel("time [s]")
    ax2.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_torques(series: Series, path: Path, title: str) -> Path:
    """Net driving torque τ_d with the two drives' commanded torques at the load (paper Fig. 3)."""
    plt = _plt()
    t = series["t"]
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(t, series["tau1_cmd"], "C0", lw=0.8, label="drive 1 τ₁")
    ax.plot(t, series["tau2_cmd"], "C1", lw=0.8, label="drive 2 τ₂ (anti-drive)")
    ax.plot(t, series["tau_d"], "k", lw=1.0, label="net τ_d = τ₁ + τ₂")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("torque at the load [N·m]")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_error_comparison(runs: Sequence[tuple[str, Series]], path: Path, title: str) -> Path:
    """Tracking error of several runs on one axis (paper Fig. 4 right: single vs D-AD)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 4))
    colors = {"single": "C0", "dad-constant": "C3"}
    for label, s in runs:
        ax.plot(s["t"], s["theta"] - s["r"], color=colors.get(label), lw=0.9, label=label)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("error θ − r [rad]")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
