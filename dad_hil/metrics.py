"""Performance metrics of one run -- one implementation for the offline simulator, live runs and logs.

Inputs are only what crosses the bus (so a recorded log gives the same numbers as the run that
wrote it): time, reference, load angle from the load encoder, both motor encoders, commanded
and measured currents. Definitions (all angles at the load, radians):

- **error** e = θ − r.
- **t0**: the step instant for a step reference, else 0. Integrals and settling are from t0.
- **steady window**: the second half of [t0, t_end] -- long enough to contain several periods of
  the limit cycles this rig shows (single drive: seconds), short enough to exclude the transient.
- **settling band** (MATLAB ``stepinfo`` convention): |e| ≤ p·S with p = 2 % or 5 % and S the size
  of the reference (step height |final − initial|; amplitude for sine/chirp). The settling
  time is the first time after t0 from which the error stays inside the band to the end of the
  run. If that instant falls inside the steady window (the run was not settled for the whole
  steady window), the run is reported as **never settled**: ``null``.
- **overshoot_pct**: for steps, the largest excursion past the final value in the step's
  direction, in % of S; ``null`` for non-step references.
- **IAE/ISE/ITAE**: ∫|e|, ∫e², ∫(t − t0)|e| dt over [t0, t_end].
- **limit cycle** (steady window): amplitude = half the peak-to-peak of e; it counts as a
  sustained limit cycle when the amplitude exceeds one load-encoder count and e crosses a
  hysteresis band of ±amplitude/2 around its mean at least twice; the frequency is then the
  number of full cycles over the window length, else ``null``.
- **gap open / contact** from the encoders: mesh j deflection δ_j = θ_mj/N − θ; it is taken as
  in contact when |δ_j| ≥ α − (q_L + q_m/N), with q the encoders' count sizes (the quantisation
  uncertainty). The load is *free in the gap* when no engaged mesh is in contact;
  ``gap_open_time_s`` sums that time, ``contact_losses`` counts entries into it lasting ≥ 2
  samples. This assumes encoders zeroed with the meshes centred, as the emulator starts.
- **currents**: RMS and peak of the measured currents per drive; ``current_saturation_time_s``
  is the time any setpoint sat at the current limit; ``copper_loss_j`` = ∫R(i1² + i2²) dt.
- **mechanical_loss_j** (paper §3): ∫[τ_g(1 + k_g|ω|)|ω| + b·ω²] dt with ω the filtered encoder
  velocity, τ_g the configured preload (0 for a single drive) and b the load-side viscous friction.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from dad_hil._jit import njit
from dad_hil.config import Config
from dad_hil.control.reference import step_size

__all__ = ["MEASURED_SIGNALS", "METRIC_KEYS", "MetricSpec", "compute_metrics"]

# What the controller sees and sends each cycle, recorded under these names by the offline
# simulator, the real-time loop and log analysis alike (each may add signals of its own).
MEASURED_SIGNALS = (
    "t",
    "r",
    "theta",
    "error",
    "omega_est",
    "tau_d",
    "tau1_cmd",
    "tau2_cmd",
    "i1_cmd",
    "i2_cmd",
    "i1_meas",
    "i2_meas",
    "load_counts",
    "motor1_counts",
    "motor2_counts",
    "clamped",
)

METRIC_KEYS = (
    "settling_time_2pct_s",
    "settling_time_5pct_s",
    "overshoot_pct",
    "iae",
    "ise",
    "itae",
    "rms_error_steady_rad",
    "max_abs_error_steady_rad",
    "limit_cycle_amplitude_rad",
    "limit_cycle_frequency_hz",
    "limit_cycle_detected",
    "gap_open_time_s",
    "contact_losses",
    "rms_current_a",
    "peak_current_a",
    "current_saturation_time_s",
    "copper_loss_j",
    "mechanical_loss_j",
    "duration_s",
    "cycles",
)

Array = npt.NDArray[np.float64]


@dataclass(frozen=True, kw_only=True)
class MetricSpec:
    """The few rig/controller facts the metrics need, taken from a config."""

    reference_type: str
    step_time_s: float
    reference_final_rad: float
    reference_initial_rad: float
    size_rad: float
    half_gap_rad: float
    ratio: float
    load_cpr: int
    motor_cpr: int
    engaged: tuple[bool, bool]
    resistance_ohm: float
    current_limit_a: float
    current_lsb_a: float
    preload_nm: float
    grab_coeff: float
    viscous_b: float
    velocity_beta: float

    @classmethod
    def from_config(cls, cfg: Config, allocation: str | None, current_lsb_a: float) -> MetricSpec:
        """Build from a config and the allocation that ran."""
        alloc = allocation or cfg.control.allocation
        ref = cfg.control.reference
        n = cfg.rig.gear.ratio
        return cls(
            reference_type=ref.type,
            step_time_s=ref.step_time_s if ref.type == "step" else 0.0,
            reference_final_rad=ref.final_rad,
            reference_initial_rad=ref.initial_rad,
            size_rad=step_size(ref),
            half_gap_rad=cfg.rig.gear.half_gap_rad,
            ratio=n,
            load_cpr=cfg.rig.sensors.load_encoder_cpr,
            motor_cpr=cfg.rig.sensors.motor_encoder_cpr,
            engaged=(True, alloc != "single"),
            resistance_ohm=cfg.rig.motor.resistance_ohm,
            current_limit_a=cfg.rig.drive.current_limit_a,
            current_lsb_a=current_lsb_a,
            preload_nm=cfg.control.preload_nm if alloc != "single" else 0.0,
            grab_coeff=cfg.rig.gear.grab_friction_per_nm,
            viscous_b=cfg.rig.pendulum.viscous_friction_nms,
            velocity_beta=1.0
            - math.exp(-2.0 * math.pi * cfg.control.velocity_filter_hz * cfg.control.period_s),
        )


@njit(cache=True)
def _lowpass(x: Array, beta: float) -> Array:
    """y_k = y_{k-1} + β(x_k − y_{k-1}), y_{-1} = 0: the controller's velocity filter."""
    y = np.empty_like(x)
    acc = 0.0
    for k in range(len(x)):
        acc += beta * (x[k] - acc)
        y[k] = acc
    return y


def _dt(t: Array) -> Array:
    """Per-sample durations (forward differences; the last sample gets the median step)."""
    if len(t) < 2:
        return np.zeros_like(t)
    d = np.diff(t)
    return np.append(d, np.median(d))


def _settling(t: Array, e: Array, band: float, t0: float, t_steady: float) -> float | None:
    mask = t >= t0
    tt, ee = t[mask], e[mask]
    if len(tt) == 0 or band <= 0:
        return None
    outside = np.nonzero(np.abs(ee) > band)[0]
    if len(outside) == 0:
        return 0.0
    last = outside[-1]
    if last + 1 >= len(tt):
        return None
    t_settle = float(tt[last + 1])
    if t_settle > t_steady:
        return None
    return t_settle - t0


def _limit_cycle(t: Array, e: Array, count_rad: float) -> tuple[float, float | None, bool]:
    if len(e) < 3:
        return 0.0, None, False
    amp = 0.5 * float(e.max() - e.min())
    if amp <= count_rad:
        return amp, None, False
    centred = e - e.mean()
    h = 0.5 * amp
    # Hysteresis crossings: count each passage from above +h to below -h and back.
    state = 0
    crossings = 0
    above = centred > h
    below = centred < -h
    for up, down in zip(above, below, strict=True):
        if up and state != 1:
            if state == -1:
                crossings += 1
            state = 1
        elif down and state != -1:
            if state == 1:
                crossings += 1
            state = -1
    if crossings < 2:
        return amp, None, False
    span = float(t[-1] - t[0])
    return amp, (crossings / 2.0) / span if span > 0 else None, True


def _free_in_gap(series: Mapping[str, Array], spec: MetricSpec) -> npt.NDArray[np.bool_]:
    theta = np.asarray(series["theta"], dtype=float)
    q_l = 2.0 * math.pi / spec.load_cpr
    q_m = 2.0 * math.pi / spec.motor_cpr / spec.ratio
    threshold = spec.half_gap_rad - (q_l + q_m)
    in_contact = np.zeros(len(theta), dtype=bool)
    for j, engaged in enumerate(spec.engaged):
        if not engaged:
            continue
        motor = np.asarray(series[f"motor{j + 1}_counts"], dtype=float) * (2.0 * math.pi / spec.motor_cpr)
        delta = motor / spec.ratio - theta
        in_contact |= np.abs(delta) >= threshold
    return ~in_contact


def _count_entries(free: npt.NDArray[np.bool_], min_len: int = 2) -> int:
    if len(free) == 0:
        return 0
    padded = np.concatenate(([False], free, [False]))
    d = np.diff(padded.astype(np.int8))
    starts = np.nonzero(d == 1)[0]
    ends = np.nonzero(d == -1)[0]
    lengths = ends - starts
    # An interval already open at the very start is not a *loss* of contact.
    valid = lengths >= min_len
    if len(starts) and starts[0] == 0:
        valid[0] = False
    return int(np.count_nonzero(valid))


def _opt(v: float | None) -> float | None:
    return None if v is None else float(v)


def compute_metrics(series: Mapping[str, Array], spec: MetricSpec) -> dict[str, Any]:
    """Metrics of one run from its measured signals (see the module docstring for definitions).

    ``series`` needs ``t, r, theta, i1_cmd, i2_cmd, i1_meas, i2_meas, motor1_counts, motor2_counts``.
    """
    t = np.asarray(series["t"], dtype=float)
    r = np.asarray(series["r"], dtype=float)
    theta = np.asarray(series["theta"], dtype=float)
    if len(t) == 0:
        raise ValueError("no samples to compute metrics from")
    e = theta - r
    dt = _dt(t)
    t0 = spec.step_time_s + float(t[0]) if spec.reference_type == "step" else float(t[0])
    t_end = float(t[-1])
    t_steady = t0 + 0.5 * (t_end - t0)
    after = t >= t0
    steady = t >= t_steady
    ea, dta, ta = e[after], dt[after], t[after]

    size = spec.size_rad
    if spec.reference_type == "step" and size > 0:
        direction = math.copysign(1.0, spec.reference_final_rad - spec.reference_initial_rad)
        excursion = direction * (theta[after] - spec.reference_final_rad)
        overshoot: float | None = max(0.0, float(excursion.max())) / size * 100.0 if len(excursion) else 0.0
    else:
        overshoot = None

    es = e[steady]
    count_rad = 2.0 * math.pi / spec.load_cpr
    amp, freq, detected = _limit_cycle(t[steady], es, count_rad)

    free = _free_in_gap(series, spec)
    i_meas = [np.asarray(series["i1_meas"], dtype=float), np.asarray(series["i2_meas"], dtype=float)]
    i_cmd = [np.asarray(series["i1_cmd"], dtype=float), np.asarray(series["i2_cmd"], dtype=float)]
    at_limit = np.zeros(len(t), dtype=bool)
    for ic in i_cmd:
        at_limit |= np.abs(ic) >= spec.current_limit_a - 0.5 * spec.current_lsb_a

    # Velocity as the controller estimates it: filtered finite difference of the encoder angle.
    raw_w = np.diff(theta, prepend=theta[0]) / np.where(dt > 0, dt, 1.0)
    omega = _lowpass(np.ascontiguousarray(raw_w, dtype=np.float64), spec.velocity_beta)
    aw = np.abs(omega)
    p_mech = spec.preload_nm * (1.0 + spec.grab_coeff * aw) * aw + spec.viscous_b * omega**2

    return {
        "settling_time_2pct_s": _opt(_settling(t, e, 0.02 * size, t0, t_steady)),
        "settling_time_5pct_s": _opt(_settling(t, e, 0.05 * size, t0, t_steady)),
        "overshoot_pct": _opt(overshoot),
        "iae": float(np.sum(np.abs(ea) * dta)),
        "ise": float(np.sum(ea**2 * dta)),
        "itae": float(np.sum((ta - t0) * np.abs(ea) * dta)),
        "rms_error_steady_rad": float(np.sqrt(np.mean(es**2))) if len(es) else None,
        "max_abs_error_steady_rad": float(np.max(np.abs(es))) if len(es) else None,
        "limit_cycle_amplitude_rad": amp,
        "limit_cycle_frequency_hz": _opt(freq),
        "limit_cycle_detected": detected,
        "gap_open_time_s": float(np.sum(dt[free])),
        "contact_losses": _count_entries(free),
        "rms_current_a": [float(np.sqrt(np.mean(i**2))) for i in i_meas],
        "peak_current_a": [float(np.max(np.abs(i))) for i in i_meas],
        "current_saturation_time_s": float(np.sum(dt[at_limit])),
        "copper_loss_j": float(np.sum(spec.resistance_ohm * (i_meas[0] ** 2 + i_meas[1] ** 2) * dt)),
        "mechanical_loss_j": float(np.sum(p_mech * dt)),
        "duration_s": float(t_end - t[0] + dt[-1]),
        "cycles": len(t),
    }
