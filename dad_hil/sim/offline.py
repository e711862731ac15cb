"""Offline simulator: the rig physics and the control law in one jitted loop, no bus.

This is the fast path for design studies (``dad-hil simulate`` / ``compare``). It runs exactly the
cycle the real bus runs (DESIGN §3), so a lockstep run over CAN reproduces it:

    at SYNC k (t_k = k·T):  drives latch encoders/current  →  feedback y_k
                            drives apply the setpoint u_{k−1} received in cycle k−1
                            physics advances one period under u_{k−1}
                            controller computes u_k from y_k (one cycle of actuation delay)

The quantisation is the wire's: positions in whole encoder counts, measured currents and
current setpoints in the protocol's current LSB (1 mA native; one per mille of the rated
torque 0x6076 for the cia402 profile, :func:`dad_hil.wire.cia402.current_lsb_a`; a float32
torque at the motor for odrive, whose Iq is polled every few cycles and whose load angle, with
no load encoder, is motor 1's through the gear: :func:`wire_params`). The controller sees only y_k. The plant truth
(``true_*``) is recorded beside it at the same latch instant t_k, so ``true_theta[k]`` is the
angle the load encoder of cycle k floored.

It imports both sides (physics from :mod:`firmware_model`, the law from :mod:`dad_hil.control`)
because it *is* the harness that connects them; the law itself never imports the emulator.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from dad_hil.config import Config, ConfigError
from dad_hil.control import law
from dad_hil.control.allocations import Allocation, resolve_allocation
from dad_hil.control.law import control_step, make_controller_params, new_controller_state
from dad_hil.control.reference import make_reference_params
from dad_hil.errors import UsageError
from dad_hil.jit import njit
from dad_hil.series import (
    CLAMPED,
    ERROR,
    I1_CMD,
    I1_MEAS,
    I2_CMD,
    I2_MEAS,
    LOAD_COUNTS,
    MOTOR1_COUNTS,
    MOTOR2_COUNTS,
    OMEGA_EST,
    SIM_SIGNALS,
    TAU1_CMD,
    TAU2_CMD,
    TAU_D,
    THETA,
    TRUE_GAP_OPEN,
    TRUE_I1,
    TRUE_I2,
    TRUE_MESH_TAU1,
    TRUE_MESH_TAU2,
    TRUE_OMEGA,
    TRUE_PEAK_MESH,
    TRUE_SATURATED,
    TRUE_THETA,
    R,
    T,
    as_series,
)
from dad_hil.wire.cia402 import current_lsb_a
from dad_hil.wire.odrive import IQ_POLL_CYCLES
from firmware_model import physics
from firmware_model.physics import (
    advance,
    initial_state,
    make_params,
    mesh_torques,
    sample_counts,
)

__all__ = ["SIGNALS", "SimResult", "simulate"]

# Recorded signals, one row each, in the order of :data:`dad_hil.series.SIM_SIGNALS`. Measured =
# what the controller saw / sent; "true_" = plant truth, available only in simulation (figures,
# truth metrics and checks, never the law). Instantaneous truth (angle, velocity, currents, mesh
# torques) is the plant state at the sampling instant t_k, where the drives latch the encoders; the
# period quantities (gap-open and current-limited fractions, peak mesh torque) cover the period
# (t_k, t_k+1] that follows it.
SIGNALS = SIM_SIGNALS
_IDX = {name: i for i, name in enumerate(SIGNALS)}


@dataclass
class SimResult:
    """Named time series of one run, shaped (signal, time), plus the config that produced it."""

    config: Config
    allocation: Allocation
    data: npt.NDArray[np.float64]
    extra: dict[str, Any] = field(default_factory=dict)

    def __getitem__(self, name: str) -> npt.NDArray[np.float64]:
        return self.data[_IDX[name]]

    @property
    def signals(self) -> tuple[str, ...]:
        """Names of the recorded signals."""
        return SIGNALS

    def as_dict(self) -> dict[str, npt.NDArray[np.float64]]:
        """Signal name → 1-D array."""
        return as_series(self.data, SIGNALS)


# The profile's wire, beyond the current LSB (:func:`wire_params`); the last two carry the held
# measured currents from one chunk of cycles to the next.
W_IQ_EVERY, W_LOAD_FROM_MOTOR, W_CPR_M, W_RATIO, W_I1M, W_I2M = range(6)


def wire_params(cfg: Config) -> npt.NDArray[np.float64]:
    """What the profile's wire does to the feedback besides the current LSB: how often the
    measured currents are refreshed (odrive: Get_Iq every :data:`dad_hil.wire.odrive.IQ_POLL_CYCLES`
    cycles, else every cycle) and whether the load angle is motor 1's through the gear (odrive
    without a load encoder, :func:`dad_hil.wire.odrive.load_counts_from_motor`). A CiA 406 load
    encoder adds nothing to model: it latches the load at the drives' SYNC, ``floor(θ · cpr / 2π)``
    as the drives' own load counts (cia402: 0x60E4:1, native: FEEDBACK), so cia402 and native
    with or without one are the same simulation (lockstep equals it bit for bit:
    tests/test_cia402_cia406.py, tests/test_native_cia406.py), and odrive with one reads the
    load counts as those profiles do."""
    from dad_hil.config import DriveProfile

    w = np.zeros(6)
    odrive = cfg.profile is DriveProfile.ODRIVE
    w[W_IQ_EVERY] = IQ_POLL_CYCLES if odrive else 1
    w[W_LOAD_FROM_MOTOR] = (
        1.0 if odrive and not cfg.load_encoder.present else 0.0
    )  # CiA 406: the load encoder
    w[W_CPR_M] = cfg.rig.sensors.motor_encoder_cpr
    w[W_RATIO] = cfg.rig.gear.ratio
    return w


@njit(cache=True)
def _run(
    x: npt.NDArray[np.float64],
    p: npt.NDArray[np.float64],
    c: npt.NDArray[np.float64],
    s: npt.NDArray[np.float64],
    q: npt.NDArray[np.float64],
    n_sub: int,
    period: float,
    lsb: float,
    u: npt.NDArray[np.float64],
    k0: int,
    k1: int,
    rec: npt.NDArray[np.float64],
    wire: npt.NDArray[np.float64],
) -> None:
    diag = np.zeros(physics.N_DIAG)
    out = np.zeros(law.N_OUT)
    rad_per_count = 2.0 * math.pi / p[physics.P_CPR_L]
    iq_every = int(wire[W_IQ_EVERY])
    load_from_motor = wire[W_LOAD_FROM_MOTOR] != 0.0
    i1m, i2m = wire[W_I1M], wire[W_I2M]
    for k in range(k0, k1):
        t = k * period
        # 1. Drives latch their sensors at SYNC; the truth is recorded at the same instant.
        lc, m1, m2 = sample_counts(x, p)
        if load_from_motor:  # odrive without a load encoder: motor 1 through the gear
            lc = math.floor(float(m1) * p[physics.P_CPR_L] / (wire[W_CPR_M] * wire[W_RATIO]))
        if k % iq_every == 0:  # odrive: Get_Iq is polled every iq_every cycles, held between
            if lsb == 0.0:  # a float32 (odrive's Iq)
                i1m = float(np.float32(x[physics.X_I1]))
                i2m = float(np.float32(x[physics.X_I2]))
            else:
                i1m = round(x[physics.X_I1] / lsb) * lsb
                i2m = round(x[physics.X_I2] / lsb) * lsb
        rec[TRUE_THETA, k] = x[physics.X_TL]
        rec[TRUE_OMEGA, k] = x[physics.X_WL]
        rec[TRUE_I1, k] = x[physics.X_I1]
        rec[TRUE_I2, k] = x[physics.X_I2]
        tau_mesh1, tau_mesh2 = mesh_torques(x, p)
        rec[TRUE_MESH_TAU1, k] = tau_mesh1
        rec[TRUE_MESH_TAU2, k] = tau_mesh2
        # 2. ... apply the setpoints of the previous cycle and the plant moves one period.
        advance(x, p, u[0], u[1], n_sub, diag)
        # 3. The controller answers this cycle's feedback (applied at the next SYNC).
        control_step(c, s, q, float(k), float(lc), float(m1), float(m2), out)
        u[0] = out[law.O_I1]
        u[1] = out[law.O_I2]
        rec[T, k] = t
        rec[R, k] = out[law.O_R]
        rec[THETA, k] = lc * rad_per_count  # the load encoder's angle, as a log gives it back
        rec[ERROR, k] = out[law.O_E]
        rec[OMEGA_EST, k] = out[law.O_OMEGA]
        rec[TAU_D, k] = out[law.O_TAU_D]
        rec[TAU1_CMD, k] = out[law.O_T1]
        rec[TAU2_CMD, k] = out[law.O_T2]
        rec[I1_CMD, k] = out[law.O_I1]
        rec[I2_CMD, k] = out[law.O_I2]
        rec[I1_MEAS, k] = i1m
        rec[I2_MEAS, k] = i2m
        rec[LOAD_COUNTS, k] = lc
        rec[MOTOR1_COUNTS, k] = m1
        rec[MOTOR2_COUNTS, k] = m2
        rec[CLAMPED, k] = out[law.O_CLAMPED]
        # Period quantities of (t_k, t_k+1], attributed to cycle k.
        rec[TRUE_GAP_OPEN, k] = diag[physics.D_GAP_OPEN_SUBSTEPS] / n_sub
        rec[TRUE_SATURATED, k] = diag[physics.D_SAT_SUBSTEPS] / n_sub
        rec[TRUE_PEAK_MESH, k] = diag[physics.D_PEAK_MESH]
    wire[W_I1M], wire[W_I2M] = i1m, i2m


def simulate(
    cfg: Config,
    allocation: Allocation | str | None = None,
    duration_s: float | None = None,
    progress: Callable[[float], None] | None = None,
) -> SimResult:
    """Run the rig offline for ``duration_s`` (default: the config's) and return the time series.

    ``allocation`` overrides ``control.allocation``; ``single`` also disengages motor 2 (a
    single-drive rig is the same physics with one motor). ``progress`` is called with the
    fraction done, about once per simulated second.
    """
    alloc = resolve_allocation(allocation, cfg.control.allocation)
    if alloc.is_dad and cfg.control.preload_nm <= 0:
        raise ConfigError(f"allocation {alloc} needs control.preload_nm > 0")
    duration = cfg.control.duration_s if duration_s is None else duration_s
    if not (duration > 0 and math.isfinite(duration)):
        raise UsageError(f"duration must be a positive number of seconds, got {duration}")
    period = cfg.control.period_s
    n_cycles = max(1, round(duration / period))
    engaged = (True, alloc.is_dad)
    p = make_params(cfg.rig, engaged=engaged)
    x = initial_state(cfg.rig)
    lsb = current_lsb_a(cfg)  # the wire's: 1 mA native, one per mille of 0x6076 for cia402
    c = make_controller_params(cfg, lsb, allocation=alloc)
    s = new_controller_state()
    q = make_reference_params(cfg.control.reference)
    u = np.zeros(2)
    rec = np.zeros((len(SIGNALS), n_cycles))
    wire = wire_params(cfg)
    chunk = max(1, round(1.0 / period))
    for k0 in range(0, n_cycles, chunk):
        k1 = min(n_cycles, k0 + chunk)
        _run(x, p, c, s, q, cfg.substeps_per_period, period, lsb, u, k0, k1, rec, wire)
        if progress is not None:
            progress(k1 / n_cycles)
    return SimResult(config=cfg, allocation=alloc, data=rec, extra={"clamp_cycles": int(s[law.S_CLAMPS])})


def progress_bar(label: str, stream: Any = None) -> Callable[[float], None] | None:
    """A minimal terminal progress bar (None when the stream is not a terminal)."""
    out = stream if stream is not None else sys.stderr
    if not getattr(out, "isatty", lambda: False)():
        return None

    def update(frac: float) -> None:
        width = 30
        n = round(frac * width)
        out.write(f"\r{label} [{'#' * n}{'.' * (width - n)}] {frac * 100:5.1f}%")
        if frac >= 1.0:
            out.write("\n")
        out.flush()

    return update
