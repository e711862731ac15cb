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

Plant truth (:func:`truth_metrics`, simulation only -- the law never sees any of it): the same
keys, computed from the plant's true state recorded at each sampling instant (``true_*`` series):

- **error** e = θ_true − r; settling, overshoot, IAE/ISE/ITAE, steady RMS and max as above.
- **limit cycle** as above, but with a physical detection threshold instead of one load-encoder
  count: :data:`TRUTH_LIMIT_CYCLE_THRESHOLD_RAD` = 0.1 mrad at the load -- about four counts of
  the finest sensor on the rig (a 4096-count motor encoder through N = 66 resolves 23 µrad at the
  load), so an oscillation above it is one the rig could in principle observe, and far above the
  integration error (~1e-9 rad). It is 1/16 of a load-encoder count, so truth sees the cycles the
  load encoder hides.
- **gap open / contact**: a cycle counts as *free* when the load was free in the gap (no engaged
  mesh in contact) during any physics substep of its period (``true_gap_open_fraction`` > 0);
  ``gap_open_time_s`` = Σ fraction·Δt (the time actually free), ``contact_losses`` counts entries
  into free runs after the start (a run of one cycle counts: there is no quantisation to filter
  out). The start itself, meshes centred in their gaps, is not a loss.
- **currents / copper loss** from the true currents at the latch (``true_i1``, ``true_i2``) when
  recorded, else from the measured ones (measured to 1 mA, so the difference is small).
- **mechanical_loss_j** with ω the true load velocity ``true_omega``.

:func:`linear_settling_time` gives the settling time of the ideal linear error dynamics that
the gains place (what a perfect feedback linearisation would achieve), as a yardstick.

Memory: :func:`compute_metrics` reads its series :data:`BLOCK_SAMPLES` at a time (they may be
``np.memmap``s bigger than RAM) and carries every metric's state from block to block: running
sums, extremes and counts; the settling search (the last sample outside the band); the open
gap run; the velocity filter; the previous angle and the next block's first timestamp for the
finite differences. The limit cycle needs the steady window's extremes before it can count
crossings, so it reads the window twice. The last sample's duration is the median step, found
exactly by radix selection (:mod:`dad_hil.results.orderstats`). Elementwise arithmetic is the unblocked
one operation for operation; sums are numpy's pairwise sums within a block, added up across
blocks with compensation, so the result does not depend on the block size beyond ~1e-15
relative, and for a run of one block it is the unblocked computation exactly.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from dad_hil.config import Config, GainsConfig
from dad_hil.control.allocations import Allocation, resolve_allocation
from dad_hil.control.reference import step_size
from dad_hil.jit import njit
from dad_hil.results.orderstats import select

__all__ = [
    "BLOCK_SAMPLES",
    "MEASURED_SIGNALS",
    "METRIC_KEYS",
    "TRUTH_EXTRA_KEYS",
    "TRUTH_LIMIT_CYCLE_THRESHOLD_RAD",
    "TRUTH_SIGNALS",
    "MetricSpec",
    "compute_metrics",
    "linear_settling_time",
    "truth_extras",
    "truth_metrics",
    "warm_up",
]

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

# Plant-truth series :func:`truth_metrics` needs besides the measured ones (``true_i1``/``true_i2``
# are used when present).
TRUTH_SIGNALS = ("true_theta", "true_omega", "true_gap_open_fraction")

TRUTH_EXTRA_KEYS = (
    "peak_mesh_torque_nm",
    "drive_current_limited_time_s",
    "gap_open_after_first_contact_s",
    "last_gap_open_s",
)
"""Keys of :func:`truth_extras` (plant-truth figures with no measured counterpart)."""

TRUTH_LIMIT_CYCLE_THRESHOLD_RAD: Final = 1e-4
"""Amplitude above which a truth error oscillation can count as a limit cycle (see the module docstring)."""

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
    def from_config(
        cls, cfg: Config, allocation: Allocation | str | None, current_lsb_a: float
    ) -> MetricSpec:
        """Build from a config and the allocation that ran."""
        dad = resolve_allocation(allocation, cfg.control.allocation).is_dad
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
            engaged=(True, dad),
            resistance_ohm=cfg.rig.motor.resistance_ohm,
            current_limit_a=cfg.rig.drive.current_limit_a,
            current_lsb_a=current_lsb_a,
            preload_nm=cfg.control.preload_nm if dad else 0.0,
            grab_coeff=cfg.rig.gear.grab_friction_per_nm,
            viscous_b=cfg.rig.pendulum.viscous_friction_nms,
            velocity_beta=1.0
            - math.exp(-2.0 * math.pi * cfg.control.velocity_filter_hz * cfg.control.period_s),
        )


BLOCK_SAMPLES: Final = 1 << 18
"""Samples processed at a time by :func:`compute_metrics` (its memory is this, not the run's length)."""


@njit(cache=True)
def _lowpass(x: Array, beta: float, acc: float) -> tuple[Array, float]:
    """y_k = y_{k-1} + β(x_k − y_{k-1}) from y_{-1} = ``acc``: the controller's velocity filter.

    Returns the block's output and the filter state to start the next block with.
    """
    y = np.empty_like(x)
    for k in range(len(x)):
        acc += beta * (x[k] - acc)
        y[k] = acc
    return y, acc


@njit(cache=True)
def _crossings(e: Array, mean: float, h: float, state: int, crossings: int) -> tuple[int, int]:
    """Hysteresis crossings of ``e − mean`` through ±h, continuing from (``state``, ``crossings``).

    Counts each passage from above +h to below −h and back; the state is carried across blocks.
    """
    for k in range(len(e)):
        c = e[k] - mean
        if c > h and state != 1:
            if state == -1:
                crossings += 1
            state = 1
        elif c < -h and state != -1:
            if state == 1:
                crossings += 1
            state = -1
    return state, crossings


@njit(cache=True)
def _runs(
    free: npt.NDArray[np.bool_], run: int, from_start: bool, count: int, first: bool, min_len: int
) -> tuple[int, bool, int]:
    """Entries into ``free`` lasting ≥ ``min_len`` samples, continuing the open run across blocks.

    ``run`` is the length of the run open at the end of the previous block (0: none),
    ``from_start`` whether it began at the very first sample (not a *loss* of contact), ``first``
    whether this block starts the series.
    """
    for k in range(len(free)):
        if free[k]:
            if run == 0:
                from_start = first and k == 0
            run += 1
        else:
            if run >= min_len and not from_start:
                count += 1
            run = 0
    return run, from_start, count


class _Sum:
    """A running sum of block sums (Neumaier-compensated, so the order of blocks costs ~1 ulp).

    Within a block numpy's pairwise sum is used, exactly as an unblocked ``np.sum`` would, so one
    block gives the unblocked result bit for bit and many blocks agree with it to ~1e-15.
    """

    __slots__ = ("comp", "total")

    def __init__(self) -> None:
        self.total = 0.0
        self.comp = 0.0

    def add(self, values: Array) -> None:
        x = float(np.sum(values))
        t = self.total + x
        if abs(self.total) >= abs(x):
            self.comp += (self.total - t) + x
        else:
            self.comp += (x - t) + self.total
        self.total = t

    @property
    def value(self) -> float:
        return self.total + self.comp


def warm_up() -> None:
    """Compile (or load from the disk cache) the metrics' kernels, with the argument types
    :func:`compute_metrics` and :func:`truth_metrics` give them (they are typed by those, not by
    the values): what a run needs at its end, compiled ahead (:mod:`dad_hil.compile_ahead`)."""
    _lowpass(np.zeros(2), 0.5, 0.0)
    _crossings(np.zeros(2), 0.0, 0.5, 0, 0)
    _runs(np.zeros(2, dtype=np.bool_), 0, False, 0, True, 1)


def _nanmax(a: float, b: float) -> float:
    """max that propagates NaN, as ``np.max`` over the concatenation would."""
    return float(np.maximum(a, b))


def _nanmin(a: float, b: float) -> float:
    return float(np.minimum(a, b))


def _blocks(n: int, block: int) -> Iterator[tuple[int, int]]:
    for s in range(0, n, block):
        yield s, min(n, s + block)


def _col(series: Mapping[str, Any], name: str) -> npt.NDArray[Any]:
    """A series as an array without copying (a memmap stays a memmap; lists become arrays)."""
    x = series[name]
    return x if isinstance(x, np.ndarray) else np.asarray(x, dtype=float)


def _f(x: npt.NDArray[Any], s: int, e: int) -> Array:
    """Samples [s, e) as float64 (only this block is read from a memmap)."""
    return np.asarray(x[s:e], dtype=np.float64)


def _median_step(t: npt.NDArray[Any], block: int) -> float:
    """``np.median(np.diff(t))`` exactly, in bounded memory.

    In one block it *is* that call. Beyond, the middle order statistics of the steps are found by
    radix selection (:func:`dad_hil.results.orderstats.select`), recomputing the steps block by block on
    each of its passes -- no sort, nothing the size of the run -- and averaged as np.median does.
    """
    n = len(t)
    if n <= block:
        return float(np.median(np.diff(np.asarray(t, dtype=np.float64))))
    m = n - 1  # number of steps

    def steps() -> Iterator[Array]:
        for s, e in _blocks(m, block):
            yield np.diff(_f(t, s, e + 1))

    if any(np.isnan(d).any() for d in steps()):
        return math.nan  # np.median of anything with a NaN
    ranks = [m // 2] if m % 2 else [m // 2 - 1, m // 2]
    return float(np.median(np.array(select(steps, ranks))))


def _block_dt(t_all: npt.NDArray[Any], t: Array, s: int, e: int, last_dt: float) -> Array:
    """Each sample's duration in block [s, e): the step to the next sample; the last one lasts ``last_dt``."""
    n = len(t_all)
    if e < n:
        return np.diff(_f(t_all, s, e + 1))
    return np.append(np.diff(t), last_dt) if n >= 2 else np.zeros_like(t)


def _mech_power(omega: Array, spec: MetricSpec) -> Array:
    """Paper §3 loss power τ_g(1 + k_g|ω|)|ω| + b·ω² at load velocity ω."""
    aw = np.abs(omega)
    return spec.preload_nm * (1.0 + spec.grab_coeff * aw) * aw + spec.viscous_b * omega**2


def _opt(v: float | None) -> float | None:
    return None if v is None else float(v)


@dataclass
class _Settle:
    """Settling state for one band: where the error was last outside it, across blocks."""

    band: float
    outside: bool = False
    """Some sample after t0 was outside the band."""
    pending: bool = False
    """The last outside sample seen so far is the last sample seen so far (its successor not yet)."""
    t_settle: float = math.nan
    """Time of the sample after the last outside one."""

    def add(self, ta: Array, ea: Array) -> None:
        if len(ta) == 0:
            return
        out = np.flatnonzero(np.abs(ea) > self.band)
        if len(out):
            self.outside = True
            last = int(out[-1])
            self.pending = last + 1 >= len(ta)
            if not self.pending:
                self.t_settle = float(ta[last + 1])
        elif self.pending:
            self.pending = False
            self.t_settle = float(ta[0])

    def result(self, any_after: bool, t0: float, t_steady: float) -> float | None:
        if not any_after or self.band <= 0:
            return None
        if not self.outside:
            return 0.0
        if self.pending or self.t_settle > t_steady:
            return None
        return self.t_settle - t0


@dataclass(frozen=True)
class _Block:
    """Samples [s, e) of a run, read once and shared by every metric's step."""

    s: int
    e: int
    t: Array
    theta: Array
    err: Array
    """e = θ − r."""
    dt: Array
    """Each sample's duration (:func:`_block_dt`)."""
    after: npt.NDArray[np.bool_]
    """Samples at or after t0."""
    steady: npt.NDArray[np.bool_]
    """Samples in the steady window."""


@dataclass
class _ErrorFromT0:
    """Settling (2 % and 5 %), overshoot and IAE/ISE/ITAE: the error from t0 on."""

    spec: MetricSpec
    t0: float
    settle: list[_Settle]
    n_after: int = 0
    excursion_max: float = -math.inf

    def __post_init__(self) -> None:
        self.iae, self.ise, self.itae = _Sum(), _Sum(), _Sum()
        self.is_step = self.spec.reference_type == "step" and self.spec.size_rad > 0
        self.direction = math.copysign(1.0, self.spec.reference_final_rad - self.spec.reference_initial_rad)

    def add(self, b: _Block) -> None:
        ea, dta, ta = b.err[b.after], b.dt[b.after], b.t[b.after]
        self.n_after += len(ta)
        for st in self.settle:
            st.add(ta, ea)
        if self.is_step and len(ta):
            excursion = self.direction * (b.theta[b.after] - self.spec.reference_final_rad)
            self.excursion_max = _nanmax(self.excursion_max, float(excursion.max()))
        aea = np.abs(ea)
        self.iae.add(aea * dta)
        self.ise.add(ea**2 * dta)
        self.itae.add((ta - self.t0) * aea * dta)

    def result(self, t_steady: float) -> dict[str, Any]:
        overshoot: float | None = None
        if self.is_step:
            overshoot = max(0.0, self.excursion_max) / self.spec.size_rad * 100.0 if self.n_after else 0.0
        settle2, settle5 = (st.result(self.n_after > 0, self.t0, t_steady) for st in self.settle)
        return {
            "settling_time_2pct_s": _opt(settle2),
            "settling_time_5pct_s": _opt(settle5),
            "overshoot_pct": _opt(overshoot),
            "iae": self.iae.value,
            "ise": self.ise.value,
            "itae": self.itae.value,
        }


@dataclass
class _SteadyWindow:
    """The error over the steady window: RMS, max |e|, and the extremes and sum the limit cycle needs."""

    n: int = 0
    abs_max: float = -math.inf
    e_min: float = math.inf
    e_max: float = -math.inf
    t_first: float = math.nan
    t_last: float = math.nan

    def __post_init__(self) -> None:
        self.sq, self.sum = _Sum(), _Sum()

    def add(self, b: _Block) -> None:
        es = b.err[b.steady]
        if not len(es):
            return
        ts = b.t[b.steady]
        if self.n == 0:
            self.t_first = float(ts[0])
        self.t_last = float(ts[-1])
        self.n += len(es)
        self.sq.add(es**2)
        self.sum.add(es)
        self.abs_max = _nanmax(self.abs_max, float(np.max(np.abs(es))))
        self.e_min = _nanmin(self.e_min, float(es.min()))
        self.e_max = _nanmax(self.e_max, float(es.max()))

    def result(self) -> dict[str, Any]:
        return {
            "rms_error_steady_rad": float(np.sqrt(self.sq.value / self.n)) if self.n else None,
            "max_abs_error_steady_rad": self.abs_max if self.n else None,
        }


@dataclass
class _MeshContact:
    """Time free in the gap and contact losses, from the encoders' mesh deflections."""

    spec: MetricSpec
    cols: Mapping[str, npt.NDArray[Any]]
    run: int = 0
    from_start: bool = False
    losses: int = 0

    def __post_init__(self) -> None:
        q_l = 2.0 * math.pi / self.spec.load_cpr
        q_m = 2.0 * math.pi / self.spec.motor_cpr / self.spec.ratio
        self.contact_threshold = self.spec.half_gap_rad - (q_l + q_m)
        self.rad_per_motor_count = 2.0 * math.pi / self.spec.motor_cpr
        self.gap_time = _Sum()

    def add(self, b: _Block) -> None:
        in_contact = np.zeros(len(b.t), dtype=bool)
        for j, engaged in enumerate(self.spec.engaged):
            if engaged:
                motor = _f(self.cols[f"motor{j + 1}_counts"], b.s, b.e) * self.rad_per_motor_count
                in_contact |= np.abs(motor / self.spec.ratio - b.theta) >= self.contact_threshold
        free = ~in_contact
        self.gap_time.add(b.dt[free])
        self.run, self.from_start, self.losses = _runs(
            free, self.run, self.from_start, self.losses, b.s == 0, 2
        )

    def result(self) -> dict[str, Any]:
        losses = self.losses
        if self.run >= 2 and not self.from_start:
            losses += 1  # a run still open at the end counts (the series is padded with "in contact")
        return {"gap_open_time_s": self.gap_time.value, "contact_losses": losses}


@dataclass
class _Currents:
    """RMS and peak measured current per drive, time at the current limit, copper loss."""

    spec: MetricSpec
    cols: Mapping[str, npt.NDArray[Any]]

    def __post_init__(self) -> None:
        self.i_sq = [_Sum(), _Sum()]
        self.i_peak = [-math.inf, -math.inf]
        self.sat_time, self.copper = _Sum(), _Sum()
        # A setpoint within half an LSB of the limit is at it (the wire rounds to the LSB).
        self.limit = self.spec.current_limit_a - 0.5 * self.spec.current_lsb_a

    def add(self, b: _Block) -> None:
        i_meas = [_f(self.cols["i1_meas"], b.s, b.e), _f(self.cols["i2_meas"], b.s, b.e)]
        for j, i in enumerate(i_meas):
            self.i_sq[j].add(i**2)
            self.i_peak[j] = _nanmax(self.i_peak[j], float(np.max(np.abs(i))))
        i1_cmd, i2_cmd = _f(self.cols["i1_cmd"], b.s, b.e), _f(self.cols["i2_cmd"], b.s, b.e)
        at_limit = (np.abs(i1_cmd) >= self.limit) | (np.abs(i2_cmd) >= self.limit)
        self.sat_time.add(b.dt[at_limit])
        self.copper.add(self.spec.resistance_ohm * (i_meas[0] ** 2 + i_meas[1] ** 2) * b.dt)

    def result(self, n: int) -> dict[str, Any]:
        return {
            "rms_current_a": [float(np.sqrt(q.value / n)) for q in self.i_sq],
            "peak_current_a": self.i_peak,
            "current_saturation_time_s": self.sat_time.value,
            "copper_loss_j": self.copper.value,
        }


@dataclass
class _MechanicalLoss:
    """Paper §3 mechanical loss at the velocity the controller estimates from the load encoder."""

    spec: MetricSpec
    theta_prev: float = math.nan
    acc: float = 0.0

    def __post_init__(self) -> None:
        self.mech = _Sum()

    def add(self, b: _Block) -> None:
        # Velocity as the controller estimates it: filtered finite difference of the encoder angle.
        theta = b.theta
        raw_w = np.diff(theta, prepend=theta[0] if b.s == 0 else self.theta_prev) / np.where(
            b.dt > 0, b.dt, 1.0
        )
        self.theta_prev = float(theta[-1])
        omega, self.acc = _lowpass(
            np.ascontiguousarray(raw_w, dtype=np.float64), self.spec.velocity_beta, self.acc
        )
        self.mech.add(_mech_power(omega, self.spec) * b.dt)

    def result(self) -> dict[str, Any]:
        return {"mechanical_loss_j": self.mech.value}


_COLUMNS = ("r", "theta", "i1_cmd", "i2_cmd", "i1_meas", "i2_meas", "motor1_counts", "motor2_counts")


def compute_metrics(
    series: Mapping[str, Array],
    spec: MetricSpec,
    *,
    block_samples: int = BLOCK_SAMPLES,
    limit_cycle_threshold_rad: float | None = None,
) -> dict[str, Any]:
    """Metrics of one run from its measured signals (see the module docstring for definitions).

    ``series`` needs ``t, r, theta, i1_cmd, i2_cmd, i1_meas, i2_meas, motor1_counts, motor2_counts``
    (numpy arrays or ``np.memmap``s of any length). They are read ``block_samples`` at a time with
    the state of every metric carried from block to block (see "Memory" in the module docstring),
    so the memory used is bounded by the block size, not the run's length.
    ``limit_cycle_threshold_rad`` is the amplitude a limit cycle must exceed (default: one
    load-encoder count).
    """
    if block_samples < 1:
        raise ValueError("block_samples must be at least 1")
    t_all = _col(series, "t")
    n = len(t_all)
    if n == 0:
        raise ValueError("no samples to compute metrics from")
    cols = {name: _col(series, name) for name in _COLUMNS}
    t_first, t_end = float(t_all[0]), float(t_all[-1])
    t0 = spec.step_time_s + t_first if spec.reference_type == "step" else t_first
    t_steady = t0 + 0.5 * (t_end - t0)
    last_dt = _median_step(t_all, block_samples) if n >= 2 else 0.0

    size = spec.size_rad
    error = _ErrorFromT0(spec, t0, [_Settle(0.02 * size), _Settle(0.05 * size)])
    steady = _SteadyWindow()
    contact = _MeshContact(spec, cols)
    currents = _Currents(spec, cols)
    mech = _MechanicalLoss(spec)
    for s, e in _blocks(n, block_samples):
        t = _f(t_all, s, e)
        theta = _f(cols["theta"], s, e)
        dt = _block_dt(t_all, t, s, e, last_dt)
        block = _Block(s, e, t, theta, theta - _f(cols["r"], s, e), dt, t >= t0, t >= t_steady)
        for step in (error, steady, contact, currents, mech):
            step.add(block)

    amp, freq, detected = _limit_cycle(
        t_all, cols, n, steady.n, t_steady, steady.e_min, steady.e_max, steady.sum.value,
        steady.t_last - steady.t_first,
        2.0 * math.pi / spec.load_cpr if limit_cycle_threshold_rad is None else limit_cycle_threshold_rad,
        block_samples,
    )  # fmt: skip

    return {
        **error.result(t_steady),
        **steady.result(),
        "limit_cycle_amplitude_rad": amp,
        "limit_cycle_frequency_hz": _opt(freq),
        "limit_cycle_detected": detected,
        **contact.result(),
        **currents.result(n),
        **mech.result(),
        "duration_s": float(t_end - t_first + last_dt),
        "cycles": n,
    }


def _limit_cycle(
    t_all: npt.NDArray[Any],
    cols: Mapping[str, npt.NDArray[Any]],
    n: int,
    n_steady: int,
    t_steady: float,
    e_min: float,
    e_max: float,
    e_sum: float,
    span: float,
    count_rad: float,
    block: int,
) -> tuple[float, float | None, bool]:
    """Limit cycle of the steady window from its first pass (min, max, sum), then a crossing pass.

    The hysteresis band ±amplitude/2 needs the whole window's extremes, hence the two passes.
    """
    if n_steady < 3:
        return 0.0, None, False
    amp = 0.5 * float(e_max - e_min)
    if amp <= count_rad:
        return amp, None, False
    mean = e_sum / n_steady
    h = 0.5 * amp
    state, crossings = 0, 0
    for s, e in _blocks(n, block):
        t = _f(t_all, s, e)
        err = _f(cols["theta"], s, e) - _f(cols["r"], s, e)
        state, crossings = _crossings(np.ascontiguousarray(err[t >= t_steady]), mean, h, state, crossings)
    if crossings < 2:
        return amp, None, False
    return amp, (crossings / 2.0) / span if span > 0 else None, True


def truth_metrics(
    series: Mapping[str, Array],
    spec: MetricSpec,
    *,
    block_samples: int = BLOCK_SAMPLES,
    limit_cycle_threshold_rad: float = TRUTH_LIMIT_CYCLE_THRESHOLD_RAD,
) -> dict[str, Any]:
    """The keys of :func:`compute_metrics`, computed in plant truth (definitions: module docstring).

    ``series`` needs what :func:`compute_metrics` needs plus :data:`TRUTH_SIGNALS` (and uses
    ``true_i1``/``true_i2`` when present). Error-based metrics are ``compute_metrics`` on the same
    series with θ replaced by the true angle; gap, contact and mechanical loss come from the
    true gap-open fraction and the true velocity.
    """
    missing = [name for name in TRUTH_SIGNALS if name not in series]
    if missing:
        raise ValueError(f"truth metrics need the plant-truth series {', '.join(missing)}")
    view: dict[str, Any] = dict(series)
    view["theta"] = series["true_theta"]
    if "true_i1" in series and "true_i2" in series:
        view["i1_meas"], view["i2_meas"] = series["true_i1"], series["true_i2"]
    m = compute_metrics(
        view, spec, block_samples=block_samples, limit_cycle_threshold_rad=limit_cycle_threshold_rad
    )

    t_all = _col(series, "t")
    frac_all = _col(series, "true_gap_open_fraction")
    omega_all = _col(series, "true_omega")
    n = len(t_all)
    last_dt = _median_step(t_all, block_samples) if n >= 2 else 0.0
    gap_time, mech = _Sum(), _Sum()
    run, from_start, losses = 0, False, 0
    for s, e in _blocks(n, block_samples):
        t = _f(t_all, s, e)
        dt = _block_dt(t_all, t, s, e, last_dt)
        frac = _f(frac_all, s, e)
        gap_time.add(frac * dt)
        run, from_start, losses = _runs(frac > 0.0, run, from_start, losses, s == 0, 1)
        mech.add(_mech_power(_f(omega_all, s, e), spec) * dt)
    if run >= 1 and not from_start:
        losses += 1  # a free run still open at the end counts, as in compute_metrics
    m["gap_open_time_s"] = gap_time.value
    m["contact_losses"] = losses
    m["mechanical_loss_j"] = mech.value
    return m


def truth_extras(series: Mapping[str, Array]) -> dict[str, float | None]:
    """Plant-truth figures with no measured counterpart.

    - ``peak_mesh_torque_nm``: the largest |mesh torque| of any substep.
    - ``drive_current_limited_time_s``: substeps in which a drive's current loop was held at its
      current limit or by the supply against the back-EMF (unlike ``current_saturation_time_s``,
      which is about the setpoints).
    - ``gap_open_after_first_contact_s``: time free in the gap after the start-up, i.e. after the
      first cycle in which some mesh was in contact for the whole period (the run starts with
      the meshes centred in their gaps, free by construction); 0 means the mesh never reopened.
    - ``last_gap_open_s``: the start of the last cycle in which the load was free (``null``:
      never free).
    """
    t = np.asarray(series["t"], dtype=np.float64)
    period = float(np.median(np.diff(t))) if len(t) >= 2 else 0.0
    # Each row's own interval: after skipped slots a row covers several periods.
    dt = np.append(np.diff(t), period) if len(t) else t
    frac = np.asarray(series["true_gap_open_fraction"], dtype=np.float64)
    free = frac > 0.0
    first_contact = int(np.argmax(~free)) if (~free).any() else len(free)
    free_at = np.flatnonzero(free)
    sat = np.asarray(_col(series, "true_saturated_fraction"), dtype=np.float64)
    return {
        "peak_mesh_torque_nm": float(np.max(_col(series, "true_peak_mesh_tau"))),
        "drive_current_limited_time_s": float(np.sum(sat * dt)),
        "gap_open_after_first_contact_s": float(np.sum((frac * dt)[first_contact:])),
        "last_gap_open_s": float(t[free_at[-1]]) if len(free_at) else None,
    }


def linear_settling_time(
    gains: GainsConfig, band: float, size: float = 1.0, *, dt: float | None = None
) -> float:
    """Settling time of the ideal linear error dynamics the gains place, for band ``band`` (0.02 = 2 %).

    The law's error dynamics are ë + k2·ė + k1·e + ki·z = 0, ż = e (with ki = 0: no z), i.e.
    e''' + k2·e'' + k1·e' + ki·e = 0. From the step's initial condition -- e(0) = ``size``
    (initial − final), ė(0) = 0, integral state z(0) = 0, hence ë(0) = −k1·e(0) -- the error is
    computed exactly on a grid (matrix exponential of the state matrix, steps of ``dt``, default
    1/100 of the fastest pole's time constant) and the settling time is the last instant |e|
    leaves the band ``band·|size|``, found between grid points with Brent's method (MATLAB
    ``stepinfo`` convention). A linear system's settling time does not depend on ``size``.
    Raises ``ValueError`` if the gains are not Hurwitz or the band is not in (0, 1).
    """
    from scipy.linalg import expm
    from scipy.optimize import brentq

    if not 0.0 < band < 1.0:
        raise ValueError(f"settling band must be a fraction in (0, 1), got {band}")
    if size == 0:
        return 0.0
    k1, k2, ki = gains.k1, gains.k2, gains.ki
    if ki > 0:
        a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-ki, -k1, -k2]])  # state (z, e, ė)
        x0, row = np.array([0.0, size, 0.0]), 1
    else:
        a = np.array([[0.0, 1.0], [-k1, -k2]])  # state (e, ė)
        x0, row = np.array([size, 0.0]), 0
    poles = np.linalg.eigvals(a)
    if np.max(poles.real) >= 0.0:
        raise ValueError(f"gains k1={k1:g}, k2={k2:g}, ki={ki:g} do not give stable error dynamics")
    sigma = -float(np.max(poles.real))
    step = dt if dt is not None else 1e-2 / float(np.max(np.abs(poles)))
    threshold = band * abs(size)
    phi = expm(a * step)
    horizon = 20.0 / sigma
    while True:
        n = math.ceil(horizon / step) + 1
        xs = np.empty((n, len(x0)))
        x = x0.copy()
        for k in range(n):
            xs[k] = x
            x = phi @ x
        e = xs[:, row]
        # Settled for good when the last half of the horizon stays two decades inside the band.
        if np.max(np.abs(e[n // 2 :])) < 0.01 * threshold:
            break
        horizon *= 2.0
    outside = np.flatnonzero(np.abs(e) > threshold)
    if len(outside) == 0:
        return 0.0
    last = int(outside[-1])

    def excess(t: float) -> float:
        return abs(float((expm(a * t) @ x0)[row])) - threshold

    return float(brentq(excess, last * step, (last + 1) * step, xtol=1e-12))
