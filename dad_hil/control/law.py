r"""The tracking law, the velocity estimator and the drive / anti-drive torque allocation.

Everything here works from *measured* signals only -- the encoders' whole counts and the law's
own past commands -- never from the plant's true state. It is jitted scalar code called once per control cycle by the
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
          + F̂(ω_1, ω_2, u)                                                          (2)

cancels gravity and friction in (1) (feedback linearisation) and leaves the error dynamics::

    ë1 + k2·ė1 + k1·e1 + ki·z = 0,   ż = e1

i.e. characteristic polynomial λ³ + k2·λ² + k1·λ + ki, Hurwitz iff k1, k2, ki > 0 and
k1·k2 > ki (ki = 0: λ² + k2·λ + k1, ω_n = √k1, ζ = k2/(2√k1)). The defaults k1 = 25, k2 = 10
give ω_n = 5 rad/s, ζ = 1; the shipped config places all three poles at −5 ((λ+5)³). F̂ is the
friction compensation (an extension beyond the paper, ``control.friction_feedforward``; see
"Friction compensation" below). What (2) cannot cancel -- backlash, stiction near rest, encoder quantisation, the one-cycle actuation
delay -- is exactly what the comparison studies; the integral term removes the steady offset
that friction would otherwise leave at a set-point.

Estimation (``control.estimator``)
---------------------------------
``fused`` (default): the drives send three encoders each cycle; the motor encoders (4096 counts
× N = 66 → 23 µrad at the load) are 68× finer than the load encoder (1.57 mrad).

- *Position*: a motor pushing on the flank of its torque's sign σ_j sits at
  θ_mj/N = θ + σ_j·α + τ_j/k (mesh deflection under its torque), so p_j = θ_mj/N − σ_j·α − τ_j/k
  is the load angle up to that encoder's zero b_j. b_j is calibrated on load-encoder *edges*:
  when the count steps by one, the load was on the edge between the counts about halfway
  through the last interval -- an exact sample, unlike the count itself (±½ count). θ is the
  mean of the motors in contact (|τ_j| ≥ ½τ_g; every allocation here keeps each motor on its
  own flank, see below). With none (the single drive), θ is the
  middle of the load count (unbiased; the old estimator's floor is biased by −½ count).
- *Velocity*: each motor's filtered difference over the true interval; ω is the mean over the
  motors in contact, else the load encoder's (the single drive: a motor in its gap does not
  move with the load). ṙ goes through the same low-pass so e2 has no filter lag when tracking.

``load-encoder`` (the previous estimator, kept for comparison): θ = floor count × q, ω the
low-pass (``velocity_filter_hz``) of its finite difference.

Measured on the default rig (60 s, plant truth): D-AD's 2 % settling 20.3 s → 1.60 s (the
linear error dynamics' own: 1.58 s), steady RMS 0.76 → 0.04 mrad.

Sample interval: the law is called with the cycle index k (the unwrapped SYNC counter); it
differences, filters (β = 1 − e^(−2π f_c Δt)) and integrates over Δt = (k − k_prev)·T, so a
skipped slot or a cycle without feedback is a longer interval, not a spike. The counter, not
timestamps: the real-time schedule is an absolute grid (SYNC k leaves at start + k·T plus a
lateness of ~µs), and the counter keeps lockstep runs and ``replay --controller`` exact.

Friction compensation
---------------------
``control.friction_compensation: velocity`` (default): each engaged motor's nameplate Coulomb
friction is fed forward on *its own* measured velocity, T_c·N·tanh(ω_j/ω_b), ω_b =
:data:`FRICTION_BAND_FACTOR` × the nameplate smoothing (why 1.5×: see there). ``reference``
switches it by ṙ instead (zero during regulation: the previous law). For a rig configured with
Karnopp friction (true stiction) the band is the stick band, and a break-away term
T_s·N·tanh(u/u_b)·max(0, 1 − |ω_j|/ω_b) pushes a stuck rotor in the direction the linear law
u = J·(r̈ − k1·e1 − k2·e2 − ki·z) asks for, fading as it starts to slide (a drive engineer's
stiction compensation; without it D-AD sticks and slips in a 5 mrad limit cycle).
The integrator stops while a current setpoint is clamped (conditional integration, no wind-up).

Actuation delay: the torque computed from the sample of SYNC k acts from SYNC k+1 on, so the
law evaluates the reference at t + Δ and predicts the state there with the last commanded
acceleration a: θ + ω·Δ + a·Δ²/2, ω + a·Δ, Δ = :data:`DELAY_CYCLES`·T (what this is worth is
measured there: 4× less tracking error).

Allocation (τ_k signed, at the load; drive 2 pushes in the negative direction)::

    single:        τ_1 = τ_d,                   τ_2 = 0      (motor 2 not engaged)
    dad-constant:  τ_1 = τ_g + max(τ_d, 0),     τ_2 = −(τ_g + max(−τ_d, 0))
    dad-fading:    b = max(τ_g − |τ_d|/2, h + f·τ_g)
                   τ_1 = b + max(τ_d, 0),       τ_2 = −(b + max(−τ_d, 0))

so τ_1 + τ_2 = τ_d and τ_1 > 0 > τ_2 always: both motors push on opposite flanks. dad-fading
lowers the opposing bias b as the demand grows, from τ_g at rest down to what keeps the
*holding* motor (the one pushing against the demand) on its flank: its mesh carries
τ_j − F_j − J_r·a (its own rotor's friction F_j and inertia J_r = J_m·N² take the rest), which
keeps its sign while b ≥ h = max(0, ∓(F_j + J_r·a)) (− for motor 2, + for motor 1), plus a
margin f·τ_g (f = :data:`FADE_FLOOR`). With a nameplate that matches the rig both meshes stay
loaded at every instant, so the backlash never opens and no motor ever crosses its gap; at
|τ_d| ≥ 2τ_g the anti-drive pushes back with little more than its rotor needs and most of the
preload's copper loss is gone (tracking scenario, truth: 42 % less copper at half the error of
dad-constant). Two variants in which both motors share the demand in the same direction at large demand were
built and measured (tracking scenario, truth). Letting the bias reach zero sends a motor across
its gap at every change of flank, and its impact at the far flank bounced the load free (2.5 s
of 30 s with no mesh in contact, 1.8× the tracking error). With a velocity loop of its own for
the crossing motor (the other carrying the whole demand meanwhile, hysteresis on the regime) the
mesh stayed closed and the copper fell 43–58 % against dad-constant, but the tracking error
ranged from 0.33 to 1.5 mrad for small changes of the crossing's speed and braking: the landing
on the new flank decides it, and a robust soft landing is work of its own.

Efficiency: a motor's mesh part (τ_j − F_j − J_r·a) goes through the gear, the rest is spent
before it. A motor that drives the load loses to the gear, i ∝ mesh/η; a back-driven one is
helped, i ∝ mesh·η (the plant's model); the switch is blended over ω_b because at rest the
direction of power is unknown, and anticipated by the reference's acceleration over the filter
lag and Δ (the loss flips at every reversal). Currents are clamped to the limit (each clamp
counted), then quantised to the protocol's current LSB so that what the simulator applies is
exactly what a frame can carry.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np
import numpy.typing as npt

from dad_hil.config import Config, Estimator, FrictionCompensation, FrictionModel
from dad_hil.control.allocations import Allocation, resolve_allocation
from dad_hil.control.reference import reference
from dad_hil.jit import njit

__all__ = [
    "ALLOC_CODE",
    "ALLOC_DAD_CONSTANT",
    "ALLOC_SINGLE",
    "EST_CODE",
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
    "StepFn",
    "control_step",
    "make_controller_params",
    "new_controller_state",
    "warm_up",
]

G = 9.80665
# The jitted law takes plain numbers: each choice's integer code, from these tables only.
ALLOC_SINGLE, ALLOC_DAD_CONSTANT, ALLOC_DAD_FADING = 0, 1, 2
ALLOC_CODE: dict[Allocation, int] = {
    Allocation.SINGLE: ALLOC_SINGLE,
    Allocation.DAD_CONSTANT: ALLOC_DAD_CONSTANT,
    Allocation.DAD_FADING: ALLOC_DAD_FADING,
}
EST_LOAD, EST_FUSED = 0, 1
EST_CODE: dict[Estimator, int] = {Estimator.LOAD_ENCODER: EST_LOAD, Estimator.FUSED: EST_FUSED}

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
    C_FC,
    C_CPR_L,
    C_ALLOC,
    C_LSB,
    C_TC,
    C_WS,
    C_EST,
    C_CPR_M,
    C_ALPHA,
    C_KMESH,
    C_EDGE_GAIN,
    C_TC_FB,
    C_WS_FB,
    C_TS_FB,
    C_UBAND,
    C_JR,
    C_DELAY,
    C_NO_LOAD_ENC,
) = range(32)
N_PARAM = 32

# Controller state indices (per-motor entries j = 1, 2 are adjacent: index + j − 1).
(
    S_PREV_THETA,
    S_OMEGA,
    S_INTEGRAL,
    S_INIT,
    S_CLAMPS,
    S_LAST_CLAMPED,
    S_PREV_K,
    S_PREV_LC,
    S_T1_1,
    S_T2_1,
    S_T1_2,
    S_T2_2,
    S_RD_F,
    S_OFF1,
    S_OFF2,
    S_EDGES1,
    S_EDGES2,
    S_PREV_P1,
    S_PREV_P2,
    S_IN1,
    S_IN2,
    S_PREV_M1,
    S_PREV_M2,
    S_W1,
    S_W2,
    S_ACC,
) = range(26)
N_STATE = 26

# Output indices.
(O_I1, O_I2, O_TAU_D, O_T1, O_T2, O_THETA, O_OMEGA, O_E, O_CLAMPED, O_R, O_RD, O_RDD) = range(12)
N_OUT = 12

EDGE_GAIN = 0.05
"""Weight of each new load-encoder edge in the motor-to-load offset estimate (≈ the last 20 edges)."""

FRICTION_BAND_FACTOR = 1.5
"""The velocity feed-forward's tanh band, in units of the nameplate Coulomb smoothing ω_s.

Chosen by measurement on the backlash × mass grid (60 s runs, plant truth): at 1× the
compensation's slope at rest equals the friction's and estimation error makes the net damping
negative there (a 1.3 mrad limit cycle on the default rig); at 2× the residual damping at rest
(half the friction's slope) is enough to stick the rotors 2 mrad short of the set-point on a
light pendulum (0.15 kg, 0.5°: stick-slip, 2 % settling 5.9 s); at 1.5× every cell of the grid
settles within 2 % of the linear error dynamics' time with a residual hunt of ≤ 0.22 mrad."""

DELAY_CYCLES = 1.0
"""The law predicts the state this many periods ahead: the torque computed from the sample of
SYNC k acts from SYNC k+1 on. Chosen by measurement (tracking scenario, dad-constant, truth
RMS): 0 → 0.85 mrad, 0.75 → 0.34, 1 → 0.39, 1.25 → 0.55, 1.5 → 0.75, 2 → 1.25 mrad; dad-fading
is best at 1 (0.20 mrad). Regulation is unchanged within 2 ms of settling time."""

FADE_FLOOR = 0.1
"""dad-fading's least bias, as a fraction of τ_g (see the module docstring)."""

STICTION_ERROR_BAND_RAD = 2e-5
"""The break-away compensation reaches full strength when the linear demand equals that of this
error (about one motor-encoder count at the load): below it the rotors may stay stuck, which is
where the law is content to stop (measured on the default rig with Karnopp friction: 5e-5 rad
steady RMS at 2e-5, 9e-5 at 1e-4)."""

CONTACT_FRACTION = 0.02
"""A motor's mesh counts as loaded on the flank of its torque's sign when |τ_j| ≥ this × τ_g."""


def make_controller_params(
    cfg: Config, current_lsb_a: float, allocation: Allocation | str | None = None
) -> npt.NDArray[np.float64]:
    """Pack the controller's nominal model, gains and limits from a config.

    The model uses the rig's nameplate values (what an engineer would enter for a real rig);
    it never reads the emulator's state.
    """
    rig, ctl = cfg.rig, cfg.control
    alloc = resolve_allocation(allocation, ctl.allocation)
    n_engaged = 2 if alloc.is_dad else 1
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
    c[C_PRELOAD] = ctl.preload_nm if alloc.is_dad else 0.0
    c[C_N] = n
    c[C_KT] = rig.motor.torque_constant_nm_per_a
    c[C_ETA] = rig.gear.efficiency
    c[C_IMAX] = rig.drive.current_limit_a
    c[C_T] = ctl.period_s
    c[C_FC] = ctl.velocity_filter_hz
    c[C_CPR_L] = rig.sensors.load_encoder_cpr
    c[C_CPR_M] = rig.sensors.motor_encoder_cpr
    c[C_ALLOC] = ALLOC_CODE[alloc]
    c[C_LSB] = current_lsb_a
    c[C_EST] = EST_CODE[ctl.estimator]
    c[C_ALPHA] = rig.gear.half_gap_rad
    c[C_KMESH] = rig.gear.stiffness_nm_per_rad
    c[C_EDGE_GAIN] = EDGE_GAIN
    # Coulomb-friction feed-forward: the engaged rotors' nameplate friction seen at the load,
    # switched by the reference velocity or by the motors' measured velocity.
    tc = n_engaged * rig.motor.coulomb_friction_nm * n if ctl.friction_feedforward else 0.0
    by_velocity = ctl.friction_compensation == FrictionCompensation.VELOCITY
    c[C_TC] = 0.0 if by_velocity else tc
    c[C_WS] = rig.motor.coulomb_smoothing_rad_s / n
    c[C_TC_FB] = tc if by_velocity else 0.0
    c[C_WS_FB] = FRICTION_BAND_FACTOR * rig.motor.coulomb_smoothing_rad_s / n
    if rig.motor.friction_model == FrictionModel.KARNOPP and by_velocity and ctl.friction_feedforward:
        # A rig with true stiction: break-away compensation, and the Coulomb term switched over
        # the nameplate stick band instead of the tanh smoothing.
        ts = rig.motor.stiction_friction_nm or rig.motor.coulomb_friction_nm
        c[C_TS_FB] = n_engaged * ts * n
        c[C_WS_FB] = rig.motor.stick_velocity_rad_s / n
    c[C_UBAND] = c[C_J] * ctl.gains.k1 * STICTION_ERROR_BAND_RAD
    c[C_JR] = rig.motor.rotor_inertia_kgm2 * n * n
    c[C_DELAY] = DELAY_CYCLES * ctl.period_s
    # No load encoder (odrive, ``load_encoder.profile: none``): the "load count" is motor 1's own
    # through the gear, so its edges cannot calibrate the motors' zeros (they would put the load
    # on motor 1, half a gap off): the motor encoders' zero is the load's (the fused estimator's
    # known-flank model alone).
    c[C_NO_LOAD_ENC] = 1.0 if cfg.load_from_motor else 0.0
    return c


def new_controller_state() -> npt.NDArray[np.float64]:
    """Fresh controller state (no previous sample, integrator at zero)."""
    return np.zeros(N_STATE)


@njit(cache=True)
def _quantize(i: float, lsb: float, kt: float) -> float:
    if lsb == 0.0:  # odrive: a float32 torque at the motor (dad_hil.wire.odrive.wire_current)
        return float(np.float32(i * kt)) / kt
    return round(i / lsb) * lsb


@njit(cache=True)
def _clamp(i: float, imax: float) -> tuple[float, float]:
    if i > imax:
        return imax, 1.0
    if i < -imax:
        return -imax, 1.0
    return i, 0.0


@njit(cache=True)
def _current(tau: float, mesh: float, omega: float, c: npt.NDArray[np.float64]) -> float:
    """Current that makes motor torque ``tau`` (signed, at the load) of which ``mesh`` crosses the gear.

    What the rotor's own friction and inertia take (τ − mesh) is spent before the gear; the mesh
    part goes through its efficiency in the direction of the power: a motor that drives the load
    (mesh·ω > 0) loses to the gear and needs mesh/η, a back-driven one (mesh·ω < 0) is helped by
    it and needs mesh·η (the plant's model). The switch is blended over the friction
    feed-forward's velocity band, mesh·η^(−g) with g = tanh(sgn(mesh)·ω/ω_b), because at rest
    the direction of power is unknown: a hard switch on a noisy velocity would chatter by
    mesh·(1/η − η).
    """
    g = math.tanh(math.copysign(1.0, mesh) * omega / c[C_WS_FB])
    return (tau - mesh + mesh * c[C_ETA] ** (-g)) / (c[C_N] * c[C_KT])


@njit(cache=True)
def _estimate(
    c: npt.NDArray[np.float64],
    s: npt.NDArray[np.float64],
    load_counts: float,
    m1: float,
    m2: float,
    dt: float,
    beta: float,
) -> tuple[float, float, float, float]:
    """Fused estimate (θ, ω) and the two motors' velocities at the load, from one sample.

    Each motor j pushing on the flank of its torque's sign σ_j (|τ_j| ≥ CONTACT_FRACTION·τ_g)
    sits at θ_mj/N = θ + σ_j·α + τ_j/k, so p_j = θ_mj/N − σ_j·α − τ_j/k is the load angle up to
    that encoder's own zero b_j. b_j is calibrated on load-encoder edges: when the load count
    steps by one, the load was on the edge between the two counts about halfway through the last
    interval. θ is the mean
    of the motors in contact, ω the mean of their filtered velocities; with none in contact (the
    single drive, or both switching) the load encoder's middle of the count and its velocity are
    used. The torques are those acting at this sample: commanded two cycles ago (one cycle of
    transport, one of hold).
    """
    q_load = 2.0 * math.pi / c[C_CPR_L]
    theta_mid = (load_counts + 0.5) * q_load
    w_load = s[S_OMEGA] + beta * ((theta_mid - s[S_PREV_THETA]) / dt - s[S_OMEGA])
    s[S_OMEGA] = w_load
    scale = 2.0 * math.pi / (c[C_CPR_M] * c[C_N])
    d_lc = load_counts - s[S_PREV_LC]
    edge = max(load_counts, s[S_PREV_LC]) * q_load
    total_theta = 0.0
    total_w = 0.0
    used = 0
    w = (0.0, 0.0)
    for j in range(2):
        m = m1 if j == 0 else m2
        wj = s[S_W1 + j] + beta * ((m - s[S_PREV_M1 + j]) * scale / dt - s[S_W1 + j])
        s[S_W1 + j] = wj
        s[S_PREV_M1 + j] = m
        w = (wj, w[1]) if j == 0 else (w[0], wj)
        tau = s[S_T1_2 + j]
        if c[C_PRELOAD] <= 0.0 or abs(tau) < CONTACT_FRACTION * c[C_PRELOAD]:
            s[S_IN1 + j] = 0.0
            continue
        sigma = 1.0 if tau > 0.0 else -1.0
        pj = (m + 0.5) * scale - sigma * c[C_ALPHA] - tau / c[C_KMESH]
        if c[C_NO_LOAD_ENC] != 0.0:
            pass  # no load encoder to calibrate on: b_j = 0
        elif s[S_EDGES1 + j] == 0.0:
            s[S_OFF1 + j] = theta_mid - pj  # no edge seen yet: the middle of the count
        if c[C_NO_LOAD_ENC] == 0.0 and s[S_IN1 + j] != 0.0 and (d_lc == 1.0 or d_lc == -1.0):
            sample = edge + 0.5 * (pj - s[S_PREV_P1 + j]) - pj
            if s[S_EDGES1 + j] == 0.0:
                s[S_OFF1 + j] = sample
            else:
                s[S_OFF1 + j] += c[C_EDGE_GAIN] * (sample - s[S_OFF1 + j])
            s[S_EDGES1 + j] += 1.0
        s[S_PREV_P1 + j] = pj
        s[S_IN1 + j] = 1.0
        total_theta += pj + s[S_OFF1 + j]
        total_w += wj
        used += 1
    s[S_PREV_THETA] = theta_mid
    s[S_PREV_LC] = load_counts
    if used == 0:
        return theta_mid, w_load, w[0], w[1]
    return total_theta / used, total_w / used, w[0], w[1]


@njit(cache=True)
def _load_encoder(
    c: npt.NDArray[np.float64], s: npt.NDArray[np.float64], load_counts: float, dt: float, beta: float
) -> float:
    """Today's estimator (``control.estimator: load-encoder``): filtered difference of the count's edge."""
    theta = load_counts * (2.0 * math.pi / c[C_CPR_L])
    omega = s[S_OMEGA] + beta * ((theta - s[S_PREV_THETA]) / dt - s[S_OMEGA])
    s[S_OMEGA] = omega
    s[S_PREV_THETA] = theta
    return omega


@njit(cache=True)
def _measure(
    c: npt.NDArray[np.float64],
    s: npt.NDArray[np.float64],
    k: float,
    load_counts: float,
    m1: float,
    m2: float,
    rd: float,
) -> tuple[float, float, float, float, float, float]:
    """(θ, ω, ω_1, ω_2, ṙ as compared with ω, Δt) of the sample of SYNC ``k``.

    Differences are taken over the true interval Δt = (k − k_prev)·T, and the low-pass is
    discretised for it.
    """
    period = c[C_T]
    fused = int(c[C_EST]) == EST_FUSED
    if s[S_INIT] == 0.0:
        q_load = 2.0 * math.pi / c[C_CPR_L]
        s[S_PREV_THETA] = (load_counts + 0.5) * q_load if fused else load_counts * q_load
        s[S_PREV_LC] = load_counts
        s[S_PREV_M1] = m1
        s[S_PREV_M2] = m2
        s[S_PREV_K] = k - 1.0
        s[S_RD_F] = rd
        s[S_INIT] = 1.0
    dt = (k - s[S_PREV_K]) * period
    if dt <= 0.0:
        dt = period
    s[S_PREV_K] = k
    beta = 1.0 - math.exp(-2.0 * math.pi * c[C_FC] * dt)
    if fused:
        theta, omega, w1, w2 = _estimate(c, s, load_counts, m1, m2, dt, beta)
        # The same low-pass on ṙ, so that e2 compares like with like (no filter lag while tracking).
        s[S_RD_F] += beta * (rd - s[S_RD_F])
        return theta, omega, w1, w2, s[S_RD_F], dt
    theta = load_counts * (2.0 * math.pi / c[C_CPR_L])
    omega = _load_encoder(c, s, load_counts, dt, beta)
    return theta, omega, omega, omega, rd, dt


@njit(cache=True)
def _friction(
    c: npt.NDArray[np.float64], w1: float, w2: float, u_lin: float, single: bool
) -> tuple[float, float, float, float]:
    """Each engaged motor's friction compensation (f_1, f_2) and how far each is at rest (0..1).

    Coulomb feed-forward, each motor on its own velocity (its friction acts on it); with true
    stiction a rotor at rest is held by up to T_s, so it is broken away in the direction the linear
    law asks for, fading out as it starts to slide (then the Coulomb term acts).
    """
    share = 1.0 if single else 0.5
    f1 = share * c[C_TC_FB] * math.tanh(w1 / c[C_WS_FB])
    f2 = 0.0 if single else share * c[C_TC_FB] * math.tanh(w2 / c[C_WS_FB])
    rest1 = max(0.0, 1.0 - abs(w1) / c[C_WS_FB])
    rest2 = max(0.0, 1.0 - abs(w2) / c[C_WS_FB])
    if c[C_TS_FB] != 0.0:
        push = share * c[C_TS_FB] * math.tanh(u_lin / c[C_UBAND])
        f1 += push * rest1
        if not single:
            f2 += push * rest2
    return f1, f2, rest1, rest2


@njit(cache=True)
def _allocate(
    c: npt.NDArray[np.float64], tau_d: float, f1: float, f2: float, jr_a: float
) -> tuple[float, float]:
    """Split the net demand τ_d between the motors (module docstring, "Allocation")."""
    preload = c[C_PRELOAD]
    alloc = int(c[C_ALLOC])
    if alloc == ALLOC_SINGLE:
        return tau_d, 0.0
    if alloc == ALLOC_DAD_CONSTANT:
        return preload + max(tau_d, 0.0), -(preload + max(-tau_d, 0.0))
    # dad-fading: the holding motor's bias fades as the demand grows, down to what keeps its own
    # rotor on its flank while the load accelerates. The holding motor is motor 2 for τ_d ≥ 0
    # (on its negative flank), else motor 1.
    hold = max(0.0, -(f2 + jr_a)) if tau_d >= 0.0 else max(0.0, f1 + jr_a)
    bias = max(preload - 0.5 * abs(tau_d), hold + FADE_FLOOR * preload)
    return bias + max(tau_d, 0.0), -(bias + max(-tau_d, 0.0))


@njit(cache=True)
def _power_direction(
    c: npt.NDArray[np.float64],
    w1: float,
    w2: float,
    rdd: float,
    u_lin: float,
    rest1: float,
    rest2: float,
) -> tuple[float, float]:
    """The velocity each motor's gear loss is taken at (its sign: the direction of power).

    The direction of power when this torque acts: the filtered velocities lag by 1/(2π·f_c)
    and the torque acts one transport delay later, so a reversal of the reference (where the
    gear's loss flips) is anticipated by its acceleration. Not by the commanded one: at rest
    that is noise, and the direction of power is better left undecided (the blend) -- unless
    the rig has true stiction: a rotor at rest then moves, if at all, the way the law pushes
    it, and the gear's loss (the preload's τ_g·(1/η − η)) is broken away in that direction too.
    """
    ahead = (c[C_DELAY] + 1.0 / (2.0 * math.pi * c[C_FC])) * rdd
    d1 = w1 + ahead
    d2 = w2 + ahead
    if c[C_TS_FB] != 0.0:
        toward = c[C_WS_FB] * math.tanh(u_lin / c[C_UBAND])
        d1 += toward * rest1
        d2 += toward * rest2
    return d1, d2


class StepFn(Protocol):
    """The setpoint source's call signature: :func:`control_step`'s (``dad-hil identify``'s
    experiments take the law's place with it; :attr:`dad_hil.loop.controller.Controller.step`)."""

    def __call__(
        self,
        c: npt.NDArray[np.float64],
        s: npt.NDArray[np.float64],
        q: npt.NDArray[np.float64],
        k: float,
        load_counts: float,
        motor1_counts: float,
        motor2_counts: float,
        out: npt.NDArray[np.float64],
    ) -> None:
        """One cycle: the encoder counts latched at SYNC ``k`` → the setpoints in ``out``."""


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
    delay = c[C_DELAY]
    r, rd, rdd = reference(q, k * c[C_T] + delay)
    theta, omega, w1, w2, rd_cmp, dt = _measure(c, s, k, load_counts, motor1_counts, motor2_counts, rd)

    # The torque computed now acts from the next SYNC on: predict the state there with the last
    # commanded acceleration.
    acc = s[S_ACC]
    theta = theta + omega * delay + 0.5 * acc * delay * delay
    omega = omega + acc * delay
    e1 = theta - r
    e2 = omega - rd_cmp
    if c[C_KI] != 0.0 and s[S_LAST_CLAMPED] == 0.0:
        s[S_INTEGRAL] += e1 * dt
    z = s[S_INTEGRAL]

    preload = c[C_PRELOAD]
    u_lin = c[C_J] * (rdd - c[C_K1] * e1 - c[C_K2] * e2 - c[C_KI] * z)
    s[S_ACC] = u_lin / c[C_J]
    single = int(c[C_ALLOC]) == ALLOC_SINGLE
    f1, f2, rest1, rest2 = _friction(c, w1, w2, u_lin, single)
    friction = c[C_TC] * math.tanh(rd / c[C_WS]) + f1 + f2
    tau_d = (
        u_lin - c[C_SGN] * c[C_MGL] * math.sin(theta) + c[C_B] * omega + c[C_KG] * preload * omega + friction
    )
    # What each rotor's own inertia takes of the commanded acceleration.
    jr_a = c[C_JR] * u_lin / c[C_J]
    t1, t2 = _allocate(c, tau_d, f1, f2, jr_a)

    # What each mesh is expected to carry: the motor's torque less what its own rotor's friction
    # and inertia take (the efficiency applies to it alone; the estimator's deflection term).
    mesh1 = t1 - f1 - jr_a
    mesh2 = 0.0 if single else t2 - f2 - jr_a
    d1, d2 = _power_direction(c, w1, w2, rdd, u_lin, rest1, rest2)
    imax = c[C_IMAX]
    i1, cl1 = _clamp(_current(t1, mesh1, d1, c), imax)
    i2, cl2 = _clamp(_current(t2, mesh2, d2, c), imax)
    clamped = max(cl1, cl2)
    s[S_LAST_CLAMPED] = clamped
    s[S_CLAMPS] += clamped
    s[S_T1_2] = s[S_T1_1]
    s[S_T2_2] = s[S_T2_1]
    s[S_T1_1] = mesh1
    s[S_T2_1] = mesh2
    lsb = c[C_LSB]
    out[O_I1] = _quantize(i1, lsb, c[C_KT])
    out[O_I2] = _quantize(i2, lsb, c[C_KT])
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


def warm_up(c: npt.NDArray[np.float64] | None = None, q: npt.NDArray[np.float64] | None = None) -> None:
    """Compile (or load from the disk cache) :func:`control_step`: one cycle from a fresh state.

    ``c`` / ``q`` the controller's and the reference's parameters (default: the shipped
    config's, with the DBC's 1 mA current step). numba types the kernel by its arguments'
    types, not their values, so one warm-up covers every config (:mod:`dad_hil.compile_ahead`
    runs this in a child process).
    """
    if c is None or q is None:
        from dad_hil.config import load_config
        from dad_hil.control.reference import make_reference_params

        cfg = load_config()
        c = make_controller_params(cfg, 0.001) if c is None else c
        q = make_reference_params(cfg.control.reference) if q is None else q
    control_step(c, new_controller_state(), q, 0.0, 0.0, 0.0, 0.0, np.zeros(N_OUT))
