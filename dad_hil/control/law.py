r"""The tracking law, the velocity estimator and the drive / anti-drive torque allocation.

Everything here works from *measured* signals only -- the load encoder's whole counts -- never
from the plant's true state. It is jitted scalar code called once per control cycle by the
offline simulator, the real-time loop and replay alike, so all three compute the same numbers.

Derivation of the law (paper §3, re-derived with consistent signs)
------------------------------------------------------------------
Rigid-gear model of the load as the controller sees it (θ = 0 is upright for the ``inverted``
pendulum, hanging straight down for ``hanging``; s = +1 / −1 respectively)::

    J θ̈ = τ_d + s·m·g·l·sin θ − b·ω − k_g·τ_g·ω − T_c·sgn(ω)                       (1)

with τ_d the net driving torque at the load (τ_1 − τ_2 for D-AD), J = J_load + n·J_m·N² the
inertia seen at the load with n engaged rotors, b = b_load + n·b_m·N² the viscous friction seen
there, and k_g·τ_g·ω the paper's grabbing friction of the opposed preload (zero for a single
drive), T_c = n·T_c,motor·N the engaged rotors' Coulomb friction at the load. The paper writes
u for τ_d/J and drops signs; here it is kept in torque.

Tracking errors e1 = θ − r, e2 = ω − ṙ, and (optional) z = ∫e1 dt. Choosing::

    τ_d = J·(r̈ − k1·e1 − k2·e2 − ki·z) − s·m·g·l·sin θ + b·ω + k_g·τ_g·ω
          + T_c·tanh(ṙ/ω_s)                                                         (2)

cancels gravity and friction in (1) (feedback linearisation) and leaves the error dynamics::

    ë1 + k2·ė1 + k1·e1 + ki·z = 0,   ż = e1

i.e. characteristic polynomial λ³ + k2·λ² + k1·λ + ki, Hurwitz iff k1, k2, ki > 0 and
k1·k2 > ki (ki = 0: λ² + k2·λ + k1, ω_n = √k1, ζ = k2/(2√k1)). The defaults k1 = 25, k2 = 10
give ω_n = 5 rad/s, ζ = 1. The Coulomb term is a feed-forward on the *reference* velocity (an
extension beyond the paper, ``control.friction_feedforward``): it removes the friction lag
while tracking and, being zero for a fixed set-point, does nothing during regulation. What (2)
cannot cancel -- backlash, stiction near rest, encoder quantisation, the one-cycle actuation
delay -- is exactly what the comparison studies; the integral term removes the steady offset
that friction would otherwise leave at a set-point.

θ is the load encoder angle; ω is a first-order low-pass (cut-off ``velocity_filter_hz``) of
the finite difference of θ over one period, as a drive estimates speed from an encoder.
The integrator stops while a current setpoint is clamped (conditional integration, no wind-up).

Allocation (τ_k signed, at the load; drive 2 pushes in the negative direction)::

    single:        τ_1 = τ_d,                   τ_2 = 0      (motor 2 not engaged)
    dad-constant:  τ_1 = τ_g + max(τ_d, 0),     τ_2 = −(τ_g + max(−τ_d, 0))

so τ_1 + τ_2 = τ_d and min(|τ_1|, |τ_2|) = τ_g always: both meshes stay loaded on opposite
flanks and the backlash never opens. Current setpoints i_k = τ_k / (N·K_t·η), clamped to the
current limit (each clamp is counted), then quantised to the protocol's current LSB so that
what the simulator applies is exactly what a frame can carry.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from dad_hil._jit import njit
from dad_hil.config import Config
from dad_hil.control.reference import reference

__all__ = [
    "ALLOC_DAD_CONSTANT",
    "ALLOC_SINGLE",
    "N_OUT",
    "N_STATE",
    "O_CLAMPED",
    "O_E",
    "O_I1",
    "O_I2",
    "O_OMEGA",
    "O_R",
    "O_T1",
    "O_T2",
    "O_TAU_D",
    "O_THETA",
    "control_step",
    "make_controller_params",
    "new_controller_state",
]

G = 9.80665
ALLOC_SINGLE, ALLOC_DAD_CONSTANT, ALLOC_DAD_FADING = 0, 1, 2
_ALLOC = {"single": ALLOC_SINGLE, "dad-constant": ALLOC_DAD_CONSTANT, "dad-fading": ALLOC_DAD_FADING}

# Controller parameter indices.
(
    C_J,
    C_MGL,
    C_SGN,
    C_B,
    C_K1,
    C_K2,
    C_KI,
    C_KG,
    C_PRELOAD,
    C_N,
    C_KT,
    C_ETA,
    C_IMAX,
    C_T,
    C_VBETA,
    C_CPR_L,
    C_ALLOC,
    C_LSB,
    C_TC,
    C_WS,
) = range(20)
N_PARAM = 20

# Controller state indices.
S_PREV_THETA, S_OMEGA, S_INTEGRAL, S_INIT, S_CLAMPS, S_LAST_CLAMPED = range(6)
N_STATE = 6

# Output indices.
(O_I1, O_I2, O_TAU_D, O_T1, O_T2, O_THETA, O_OMEGA, O_E, O_CLAMPED, O_R, O_RD, O_RDD) = range(12)
N_OUT = 12


def make_controller_params(
    cfg: Config, current_lsb_a: float, allocation: str | None = None
) -> npt.NDArray[np.float64]:
    """Pack the controller's nominal model, gains and limits from a config.

    The model uses the rig's nameplate values (what an engineer would enter for a real rig);
    it never reads the emulator's state.
    """
    rig, ctl = cfg.rig, cfg.control
    alloc = allocation or ctl.allocation
    n_engaged = 1 if alloc == "single" else 2
    c = np.zeros(N_PARAM)
    n = rig.gear.ratio
    c[C_J] = rig.pendulum.inertia_kgm2 + n_engaged * rig.motor.rotor_inertia_kgm2 * n * n
    c[C_MGL] = rig.pendulum.mass_kg * G * rig.pendulum.com_distance_m
    c[C_SGN] = 1.0 if rig.pendulum.configuration == "inverted" else -1.0
    c[C_B] = rig.pendulum.viscous_friction_nms + n_engaged * rig.motor.viscous_friction_nms * n * n
    c[C_K1] = ctl.gains.k1
    c[C_K2] = ctl.gains.k2
    c[C_KI] = ctl.gains.ki
    c[C_KG] = rig.gear.grab_friction_per_nm
    c[C_PRELOAD] = ctl.preload_nm if alloc != "single" else 0.0
    c[C_N] = n
    c[C_KT] = rig.motor.torque_constant_nm_per_a
    c[C_ETA] = rig.gear.efficiency
    c[C_IMAX] = rig.drive.current_limit_a
    c[C_T] = ctl.period_s
    c[C_VBETA] = 1.0 - math.exp(-2.0 * math.pi * ctl.velocity_filter_hz * ctl.period_s)
    c[C_CPR_L] = rig.sensors.load_encoder_cpr
    c[C_ALLOC] = _ALLOC[alloc]
    c[C_LSB] = current_lsb_a
    # Coulomb-friction feed-forward: the engaged rotors' nameplate friction seen at the load,
    # switched by the *reference* velocity (not the measured one, which would chatter at rest).
    c[C_TC] = n_engaged * rig.motor.coulomb_friction_nm * n if ctl.friction_feedforward else 0.0
    c[C_WS] = rig.motor.coulomb_smoothing_rad_s / n
    return c


def new_controller_state() -> npt.NDArray[np.float64]:
    """Fresh controller state (no previous sample, integrator at zero)."""
    return np.zeros(N_STATE)


@njit(cache=True)
def _quantize(i: float, lsb: float) -> float:
    return round(i / lsb) * lsb


@njit(cache=True)
def control_step(
    c: npt.NDArray[np.float64],
    s: npt.NDArray[np.float64],
    q: npt.NDArray[np.float64],
    k: float,
    load_counts: float,
    motor1_counts: float,
    motor2_counts: float,
    out: npt.NDArray[np.float64],
) -> None:
    """One control cycle: the encoders latched at SYNC ``k`` → two current setpoints in ``out``.

    ``c`` controller parameters, ``s`` controller state (updated in place), ``q`` reference
    parameters. ``k`` is the cycle index (the unwrapped SYNC counter): the sample time is k·T and
    the interval since the previous call is (k − k_prev)·T. ``out`` receives currents, torques,
    estimates and the clamp flag (O_* indices).
    """
    period = c[C_T]
    t = k * period
    theta = load_counts * (2.0 * math.pi / c[C_CPR_L])
    if s[S_INIT] == 0.0:
        s[S_PREV_THETA] = theta
        s[S_OMEGA] = 0.0
        s[S_INIT] = 1.0
    raw_omega = (theta - s[S_PREV_THETA]) / period
    s[S_PREV_THETA] = theta
    omega = s[S_OMEGA] + c[C_VBETA] * (raw_omega - s[S_OMEGA])
    s[S_OMEGA] = omega

    r, rd, rdd = reference(q, t)
    e1 = theta - r
    e2 = omega - rd
    if c[C_KI] != 0.0 and s[S_LAST_CLAMPED] == 0.0:
        s[S_INTEGRAL] += e1 * period
    z = s[S_INTEGRAL]

    preload = c[C_PRELOAD]
    tau_d = (
        c[C_J] * (rdd - c[C_K1] * e1 - c[C_K2] * e2 - c[C_KI] * z)
        - c[C_SGN] * c[C_MGL] * math.sin(theta)
        + c[C_B] * omega
        + c[C_KG] * preload * omega
        + c[C_TC] * math.tanh(rd / c[C_WS])
    )

    if int(c[C_ALLOC]) == ALLOC_SINGLE:
        t1 = tau_d
        t2 = 0.0
    elif int(c[C_ALLOC]) == ALLOC_DAD_CONSTANT:
        t1 = preload + max(tau_d, 0.0)
        t2 = -(preload + max(-tau_d, 0.0))
    else:
        # dad-fading: the bias b = max(τ_g − |τ_d|/2, 0) fades as the demand grows.
        bias = max(preload - 0.5 * abs(tau_d), 0.0)
        t1 = 0.5 * tau_d + bias
        t2 = 0.5 * tau_d - bias

    scale = 1.0 / (c[C_N] * c[C_KT] * c[C_ETA])
    imax = c[C_IMAX]
    i1 = t1 * scale
    i2 = t2 * scale
    clamped = 0.0
    if i1 > imax:
        i1 = imax
        clamped = 1.0
    elif i1 < -imax:
        i1 = -imax
        clamped = 1.0
    if i2 > imax:
        i2 = imax
        clamped = 1.0
    elif i2 < -imax:
        i2 = -imax
        clamped = 1.0
    s[S_LAST_CLAMPED] = clamped
    s[S_CLAMPS] += clamped
    lsb = c[C_LSB]
    out[O_I1] = _quantize(i1, lsb)
    out[O_I2] = _quantize(i2, lsb)
    out[O_TAU_D] = tau_d
    out[O_T1] = t1
    out[O_T2] = t2
    out[O_THETA] = theta
    out[O_OMEGA] = omega
    out[O_E] = e1
    out[O_CLAMPED] = clamped
    out[O_R] = r
    out[O_RD] = rd
    out[O_RDD] = rdd
