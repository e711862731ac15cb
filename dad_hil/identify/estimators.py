"""Estimators of ``dad-hil identify``: rig parameters from encoder counts and measured currents.

Every fit is a linear least-squares one (:func:`numpy.linalg.lstsq` through :func:`_fit`), with
the standard error of each coefficient from the residuals (σ²·(AᵀA)⁻¹). Inputs are only what
crossed the bus: the encoder counts and the drives' measured currents of the run's series
(:data:`dad_hil.series.LOOP_SIGNALS`), never the ``true_*`` rows.

- **Backlash** (:func:`fit_backlash`), per mesh, from a reversal run: at every load-encoder edge
  the load's angle is known exactly (the count boundary it just crossed: no quantisation error
  but the one period's travel since the last latch), and where the reversing motor moves with
  the load its angle / N minus the load's is the mesh's contact offset on one flank or the
  other: c ± α plus the mesh deflection. The offsets fall in two clusters; least squares over
  both, with the measured current and the motor's direction as regressors for the deflection
  and the rotor friction, gives the two flank offsets at zero load: their difference is the gap
  2α, their mean the gap centre c (used by the later experiments to keep a motor in its gap).
- **Friction** (:func:`fit_follower_friction`, :func:`fit_driver`): the motor that keeps to the
  middle of its gap carries nothing but its own rotor, so on each constant-speed segment its
  mean current times K_t is its friction at the segment's mean speed (Δangle/Δt): T_c·sgn(ω) +
  b·ω over the segments. The driving motor's torque N·K_t·i at the load is, sample by sample on
  the constant-speed segments, N·T_c,j·sgn(ω) + (N²·b_j + b_L)·ω + m·g·l·sin θ + J_tot·θ̈ (the
  hanging pendulum, θ = 0 down): the gravity term, and the load side's share of the friction once
  the driver's own friction (from its run as the follower) is taken off.
- **Inertia** (:func:`fit_swing`): the free swing with both motors in their gaps obeys
  θ̈ = −(m·g·l/J)·sin θ − (b_L/J)·θ̇; θ̇ and θ̈ from a Savitzky-Golay filter of the load encoder
  (count centres). With m·g·l from the sweeps: J and b_L.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.signal import savgol_filter

from dad_hil.config import Config
from dad_hil.errors import DadHilError
from dad_hil.identify.experiments import Mode, Plan

__all__ = ["Estimate", "fit_backlash", "fit_driver", "fit_follower_friction", "fit_swing"]

Series = dict[str, npt.NDArray[np.float64]]


@dataclass
class Estimate:
    """One identified parameter: value, standard uncertainty, unit, and how it was found."""

    value: float
    sigma: float
    unit: str
    note: str = ""

    def as_dict(self) -> dict[str, Any]:
        """Plain data (``--json``)."""
        return {"value": self.value, "sigma": self.sigma, "unit": self.unit, "note": self.note}


def _fit(
    a: npt.NDArray[np.float64], y: npt.NDArray[np.float64]
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], float]:
    """Least squares y ≈ a·x: (x, standard error of each x, residual RMS)."""
    if a.shape[0] <= a.shape[1]:
        raise DadHilError(f"identify: too few samples to fit ({a.shape[0]} for {a.shape[1]} unknowns)")
    x, _, rank, _ = np.linalg.lstsq(a, y, rcond=None)
    if rank < a.shape[1]:
        raise DadHilError("identify: the experiment did not excite every parameter (rank-deficient fit)")
    res = y - a @ x
    dof = a.shape[0] - a.shape[1]
    s2 = float(res @ res) / dof
    cov = s2 * np.linalg.inv(a.T @ a)
    se: npt.NDArray[np.float64] = np.sqrt(np.diag(cov))
    return np.asarray(x, dtype=np.float64), se, math.sqrt(float(np.mean(res**2)))


def _angles(
    cfg: Config, series: Series
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """(motor 1 / N, motor 2 / N, load at its count centres) in load radians."""
    n = cfg.rig.gear.ratio
    qm = 2.0 * math.pi / cfg.rig.sensors.motor_encoder_cpr
    ql = 2.0 * math.pi / cfg.rig.sensors.load_encoder_cpr
    return (
        series["motor1_counts"] * qm / n,
        series["motor2_counts"] * qm / n,
        (series["load_counts"] + 0.5) * ql,
    )


def _cycles(plan: Plan, series: Series) -> npt.NDArray[np.int64]:
    """The plan's cycle index of each recorded row (rows of skipped or held cycles are kept)."""
    k = np.rint(series["t"] / plan.period_s).astype(np.int64)
    return np.clip(k, 0, plan.cycles - 1)


def fit_backlash(cfg: Config, plan: Plan, series: Series, motor: int) -> dict[str, Any]:
    """The gap of ``motor``'s mesh (degrees at the load) and its centre, from a reversal run."""
    ql = 2.0 * math.pi / cfg.rig.sensors.load_encoder_cpr
    mot = _angles(cfg, series)[motor]
    counts = series["load_counts"]
    current = series["i1_meas" if motor == 0 else "i2_meas"]
    k = _cycles(plan, series)
    step = np.diff(counts)
    edge = np.nonzero(step)[0] + 1
    w = np.gradient(mot)
    # Where the reversing motor moves with the load (the other one has no current: it cannot).
    edge = edge[(np.sign(w[edge]) == np.sign(step[edge - 1])) & (plan.mode[motor, k[edge]] == Mode.TRACK)]
    if len(edge) < 8:
        raise DadHilError(
            f"identify {plan.name}: the load moved past only {len(edge)} encoder edges with the motor;"
            " raise identify.backlash_travel_rad (it must exceed half the gap)"
        )
    delta = mot[edge] - np.maximum(counts[edge], counts[edge - 1]) * ql
    upper = _two_clusters(delta)
    a = np.column_stack([upper, ~upper, current[edge], np.sign(w[edge])]).astype(float)
    x, se, rms = _fit(a, delta)
    width = x[0] - x[1]
    sigma_fit = math.hypot(se[0], se[1])
    speed = cfg.identify.backlash_speed_rad_s
    # The encoders' share: the load edge is latched up to one period late (uniform), the motor
    # angle is one count coarse (uniform), for each of the two flanks' means.
    q_motor = 2.0 * math.pi / cfg.rig.sensors.motor_encoder_cpr / cfg.rig.gear.ratio
    per_sample = math.hypot(speed * plan.period_s, q_motor) / math.sqrt(12.0)
    sigma_q = per_sample * math.sqrt(1.0 / max(1, upper.sum()) + 1.0 / max(1, (~upper).sum()))
    # The deflection/friction correction is a model: half its size counts as its uncertainty.
    plain = float(np.mean(delta[upper]) - np.mean(delta[~upper]))
    sigma_model = 0.5 * abs(plain - width)
    sigma = math.sqrt(sigma_fit**2 + sigma_q**2 + sigma_model**2)
    return {
        "backlash_deg": Estimate(
            math.degrees(width),
            math.degrees(sigma),
            "deg",
            f"{len(edge)} load-encoder edges; encoder quantisation's share of the uncertainty"
            f" {100 * (sigma_q / sigma) ** 2:.0f} % of the variance (fit {100 * (sigma_fit / sigma) ** 2:.0f} %,"
            f" deflection model {100 * (sigma_model / sigma) ** 2:.0f} %); one load count is"
            f" {math.degrees(ql):.3f} deg",
        ),
        "centre_rad": Estimate(
            0.5 * (x[0] + x[1]), 0.5 * sigma, "rad", "motor angle / N − load angle, mid-gap"
        ),
        "edges": edge,
        "delta": delta,
        "upper": upper,
        "rms_rad": rms,
    }


def _two_clusters(v: npt.NDArray[np.float64]) -> npt.NDArray[np.bool_]:
    """Split ``v`` into two clusters (1-D 2-means from its extremes): True for the upper one."""
    lo, hi = float(np.min(v)), float(np.max(v))
    upper = v > 0.5 * (lo + hi)
    for _ in range(20):
        if upper.all() or not upper.any():
            break
        mid = 0.5 * (float(np.mean(v[upper])) + float(np.mean(v[~upper])))
        new = v > mid
        if np.array_equal(new, upper):
            break
        upper = new
    if upper.all() or not upper.any():
        raise DadHilError("identify backlash: the motor never reached both flanks of its gap (one cluster)")
    return upper


def _segments(
    plan: Plan, series: Series, settle_s: float = 0.15, min_s: float = 0.25
) -> list[npt.NDArray[np.int64]]:
    """Row indices of each constant-speed segment, without its first ``settle_s``; segments left
    shorter than ``min_s`` are dropped (the fastest sweeps' short moves: the follower is still
    catching up after the ramp there, which biased the viscous term by a third on the default rig)."""
    k = _cycles(plan, series)
    seg = plan.segment[k]
    skip = round(settle_s / plan.period_s)
    out = []
    for s in np.unique(seg[seg >= 0]):
        rows = np.nonzero(seg == s)[0][skip:]
        if len(rows) * plan.period_s >= min_s:
            out.append(rows)
    return out


def fit_follower_friction(cfg: Config, plan: Plan, series: Series, motor: int) -> dict[str, Any]:
    """Coulomb and viscous friction of ``motor`` (motor side) from its run in the middle of its gap."""
    kt = cfg.rig.motor.torque_constant_nm_per_a
    mot = _angles(cfg, series)[motor] * cfg.rig.gear.ratio
    current = series["i1_meas" if motor == 0 else "i2_meas"]
    t = series["t"]
    speeds, torques = [], []
    for rows in _segments(plan, series):
        speeds.append((mot[rows[-1]] - mot[rows[0]]) / (t[rows[-1]] - t[rows[0]]))
        torques.append(kt * float(np.mean(current[rows])))
    w, tau = np.array(speeds), np.array(torques)
    x, se, rms = _fit(np.column_stack([np.sign(w), w]), tau)
    return {
        "coulomb_friction_nm": Estimate(
            float(x[0]), float(se[0]), "N·m", "motor side, from the motor in its gap"
        ),
        "viscous_friction_nms": Estimate(float(x[1]), float(se[1]), "N·m·s/rad", "motor side"),
        "speeds_rad_s": w,
        "torques_nm": tau,
        "rms_nm": rms,
    }


def fit_driver(cfg: Config, plan: Plan, series: Series, motor: int) -> dict[str, Any]:
    """The driving motor's torque at the load on the sweeps: [N·T_c + T_c,L, N²·b + b_L, m·g·l, J_tot]."""
    n, kt = cfg.rig.gear.ratio, cfg.rig.motor.torque_constant_nm_per_a
    load = _angles(cfg, series)[2]
    current = series["i1_meas" if motor == 0 else "i2_meas"]
    # Speed and acceleration from the load encoder: the motor's encoder is finer but carries the
    # mesh's vibration, which biased the friction terms (measured against the emulator's truth).
    window = round(0.1 / plan.period_s) | 1
    w = savgol_filter(load, window, 3, deriv=1, delta=plan.period_s)
    acc = savgol_filter(load, window, 3, deriv=2, delta=plan.period_s)
    rows = np.concatenate(_segments(plan, series))
    a = np.column_stack([np.sign(w[rows]), w[rows], np.sin(load[rows]), acc[rows]])
    # The current measured in a cycle was latched at its SYNC, with the setpoint of the cycle before.
    y = n * kt * current[rows]
    x, se, rms = _fit(a, y)
    return {"x": x, "se": se, "rms_nm": rms, "rows": rows, "speed": w, "torque": n * kt * current}


def fit_swing(cfg: Config, plan: Plan, series: Series) -> dict[str, Any]:
    """(m·g·l/J, b_L/J) of the free swing from the load encoder, with standard errors."""
    load = _angles(cfg, series)[2]
    k = _cycles(plan, series)
    rows = np.nonzero(k >= plan.release_cycle + round(0.3 / plan.period_s))[0]
    if len(rows) < round(1.0 / plan.period_s):
        raise DadHilError(f"identify {plan.name}: less than 1 s of free swing recorded")
    window = round(0.15 / plan.period_s) | 1
    theta = savgol_filter(load, window, 4)
    w = savgol_filter(load, window, 4, deriv=1, delta=plan.period_s)
    acc = savgol_filter(load, window, 4, deriv=2, delta=plan.period_s)
    inner = rows[window : len(rows) - window]
    x, se, rms = _fit(np.column_stack([-np.sin(theta[inner]), -w[inner]]), acc[inner])
    return {"x": x, "se": se, "rms": rms, "rows": inner, "theta": theta, "acc": acc}
