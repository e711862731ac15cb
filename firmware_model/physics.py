"""Rig physics: two DC motors behind current-controlled drives, two gear meshes with backlash,
one pendulum. Fixed-step, deterministic, jitted (numba) so that a 60 s run takes well under a second.

Model (load-side quantities unless said otherwise; motor angles are in motor radians)::

    state x = [theta_L, omega_L, theta_m1, omega_m1, i_1, theta_m2, omega_m2, i_2]

    J_L  dω_L/dt = Σ_j τ_mesh,j + s·m·g·l_c·sin θ_L − b_L ω_L − k_g·τ_grab·ω_L
    J_m  dω_mj/dt = K_t i_j − b_m ω_mj − F_j − τ_mesh,j/(N·η_eff)

- ``s`` is +1 for the inverted (upright, unstable) pendulum with θ = 0 up, −1 for the hanging
  one with θ = 0 down.
- Mesh j: deflection δ = θ_mj/N − θ_L with a total gap 2α. Elastic dead zone *with the no-pull
  fix* (Modelica ``ElastoBacklash``): inside the gap τ = 0 exactly; in contact the spring part
  τ_s = k(δ ∓ α) and the damping part c·dδ/dt is clipped to ``[-|τ_s|, |τ_s|]`` so the mesh can
  push but never pull at separation (the naive spring-damper pulls the teeth together).
- η_eff = η when the motor drives the load (power flows motor → load) and 1/η when the load
  back-drives the motor, so the gear always loses power.
- τ_grab = min(|τ_mesh,1|, |τ_mesh,2|) when the two meshes push in opposite directions (the
  paper's grabbing torque τ_g), else 0; k_g is the paper's grabbing-friction coefficient.
- Dry friction F_j of each rotor (``rig.motor.friction_model``): ``tanh`` is T_c·tanh(ω/ω_s),
  smooth, with no true stiction (below ω_s it acts as a stiff viscous damper: the rotor creeps
  under any torque); ``karnopp`` is Karnopp's model with true stiction: inside the stick band
  |ω| < Δv the friction holds the rotor at rest against up to T_s (break-away torque), beyond
  it the rotor slides against T_c. See :func:`_friction`.
- Each drive's current loop is an exactly discretised first-order lag of bandwidth f_c towards
  the setpoint, clamped to the current limit and to what the supply voltage can drive against
  the back-EMF: (−V − K_e ω)/R ≤ i ≤ (V − K_e ω)/R. The current is held over one substep
  (zero-order hold) while RK4 integrates the mechanics; this is why the armature inductance
  (τ_e = L/R ≈ 0.1 ms) does not force a 10 µs step.
- Disengaged motor: its mesh transmits nothing (a single-drive rig is this physics with motor 2
  disengaged). A locked load (test fixture) holds θ_L fixed.

Encoders count whole increments: counts = floor(θ·cpr/2π). The drive does not see the true
state; :func:`sample_counts` is the only way sensor data leaves this module for the controller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from dad_hil.config import FrictionModel, RigConfig
from dad_hil.jit import njit

__all__ = [
    "D_GAP_OPEN_SUBSTEPS",
    "D_PEAK_MESH",
    "D_SAT_SUBSTEPS",
    "D_TAU1",
    "D_TAU2",
    "N_DIAG",
    "N_STATE",
    "TRUTH_SIGNALS",
    "Rig",
    "advance",
    "energy",
    "make_params",
    "mesh_torque",
    "mesh_torques",
    "sample_counts",
    "warm_up",
]

G = 9.80665

# State vector indices.
X_TL, X_WL, X_TM1, X_WM1, X_I1, X_TM2, X_WM2, X_I2 = range(8)
N_STATE = 8

# Parameter vector indices (packed float64 array so numba sees plain data).
(
    P_JL,
    P_MGL,
    P_SGN,
    P_BL,
    P_N,
    P_ETA,
    P_ALPHA,
    P_K,
    P_C,
    P_KG,
    P_KT,
    P_R,
    P_JM,
    P_BM,
    P_TC,
    P_WS,
    P_VS,
    P_IMAX,
    P_ILAG,
    P_ENG1,
    P_ENG2,
    P_LOCK,
    P_DT,
    P_CPR_L,
    P_CPR_M,
    P_KARNOPP,
    P_TS,
    P_DV,
) = range(28)
N_PARAM = 28

TRUTH_SIGNALS = (
    "true_theta",
    "true_omega",
    "true_i1",
    "true_i2",
    "true_mesh_tau1",
    "true_mesh_tau2",
    "true_gap_open_fraction",
    "true_saturated_fraction",
    "true_peak_mesh_tau",
)
"""The plant truth recorded per control cycle, by the offline simulator and the emulator alike:
the state at the sampling instant (angle, velocity, currents, mesh torques), then the period
quantities that follow it (gap-open and current-limited fractions, peak |mesh torque|)."""

# Per-period diagnostics written by advance() (true plant quantities, for figures and tests;
# the controller never sees them).
D_TAU1, D_TAU2, D_GAP_OPEN_SUBSTEPS, D_PEAK_MESH, D_SAT_SUBSTEPS, D_CONTACT1, D_CONTACT2 = range(7)
N_DIAG = 7


def make_params(
    rig: RigConfig,
    engaged: tuple[bool, bool] = (True, True),
    load_locked: bool = False,
    substep_s: float | None = None,
) -> npt.NDArray[np.float64]:
    """Pack a rig config into the parameter vector used by the jitted kernels."""
    p = np.zeros(N_PARAM)
    pend, gear, mot, drv = rig.pendulum, rig.gear, rig.motor, rig.drive
    dt = rig.substep_s if substep_s is None else substep_s
    p[P_JL] = pend.inertia_kgm2
    p[P_MGL] = pend.mass_kg * G * pend.com_distance_m
    p[P_SGN] = 1.0 if pend.configuration == "inverted" else -1.0
    p[P_BL] = pend.viscous_friction_nms
    p[P_N] = gear.ratio
    p[P_ETA] = gear.efficiency
    p[P_ALPHA] = gear.half_gap_rad
    p[P_K] = gear.stiffness_nm_per_rad
    p[P_C] = gear.damping_nms
    p[P_KG] = gear.grab_friction_per_nm
    p[P_KT] = mot.torque_constant_nm_per_a
    p[P_R] = mot.resistance_ohm
    p[P_JM] = mot.rotor_inertia_kgm2
    p[P_BM] = mot.viscous_friction_nms
    p[P_TC] = mot.coulomb_friction_nm
    p[P_WS] = mot.coulomb_smoothing_rad_s
    p[P_VS] = drv.supply_voltage_v
    p[P_IMAX] = drv.current_limit_a
    p[P_ILAG] = math.exp(-2.0 * math.pi * drv.current_loop_bandwidth_hz * dt)
    p[P_ENG1] = 1.0 if engaged[0] else 0.0
    p[P_ENG2] = 1.0 if engaged[1] else 0.0
    p[P_LOCK] = 1.0 if load_locked else 0.0
    p[P_DT] = dt
    p[P_CPR_L] = rig.sensors.load_encoder_cpr
    p[P_CPR_M] = rig.sensors.motor_encoder_cpr
    p[P_KARNOPP] = 1.0 if mot.friction_model == FrictionModel.KARNOPP else 0.0
    p[P_TS] = mot.stiction_friction_nm if mot.stiction_friction_nm > 0.0 else mot.coulomb_friction_nm
    p[P_DV] = mot.stick_velocity_rad_s
    return p


@njit(cache=True)
def _friction(w: float, applied: float, p: npt.NDArray[np.float64]) -> float:
    """Dry friction on one rotor turning at ``w`` under the other torques ``applied`` (motor side).

    ``tanh``: T_c·tanh(ω/ω_s). ``karnopp``: outside the stick band |ω| < Δv, T_c·sgn(ω); inside
    it the friction takes whatever value up to the stiction T_s holds the rotor, plus what brings
    its residual velocity to rest within two substeps (so a stuck rotor does not drift at up to
    Δv); a rotor whose applied torque exceeds T_s breaks away with Coulomb friction against it.
    """
    if p[P_KARNOPP] == 0.0:
        return p[P_TC] * math.tanh(w / p[P_WS])
    if abs(w) >= p[P_DV]:
        return p[P_TC] if w > 0.0 else -p[P_TC]
    hold = applied + p[P_JM] * w / (2.0 * p[P_DT])
    if abs(hold) <= p[P_TS]:
        return hold
    return p[P_TC] if applied > 0.0 else -p[P_TC]


@njit(cache=True)
def mesh_torque(delta: float, ddelta: float, alpha: float, k: float, c: float) -> float:
    """Torque one mesh puts on the load for deflection ``delta`` and its rate (no-pull dead zone)."""
    if delta > alpha:
        ts = k * (delta - alpha)
        td = c * ddelta
        # No pull: damping may at most cancel the spring, never reverse the contact force.
        if td < -ts:
            td = -ts
        elif td > ts:
            td = ts
        return ts + td
    if delta < -alpha:
        ts = k * (delta + alpha)  # negative
        td = c * ddelta
        if td > -ts:
            td = -ts
        elif td < ts:
            td = ts
        return ts + td
    return 0.0


@njit(cache=True)
def mesh_torques(x: npt.NDArray[np.float64], p: npt.NDArray[np.float64]) -> tuple[float, float]:
    """The two meshes' torques on the load in state ``x`` (a disengaged mesh carries 0)."""
    n = p[P_N]
    t1 = 0.0
    t2 = 0.0
    if p[P_ENG1] != 0.0:
        t1 = mesh_torque(x[X_TM1] / n - x[X_TL], x[X_WM1] / n - x[X_WL], p[P_ALPHA], p[P_K], p[P_C])
    if p[P_ENG2] != 0.0:
        t2 = mesh_torque(x[X_TM2] / n - x[X_TL], x[X_WM2] / n - x[X_WL], p[P_ALPHA], p[P_K], p[P_C])
    return t1, t2


@njit(cache=True)
def _derivs(
    tl: float,
    wl: float,
    tm1: float,
    wm1: float,
    tm2: float,
    wm2: float,
    i1: float,
    i2: float,
    p: npt.NDArray[np.float64],
) -> tuple[float, float, float, float, float, float, float, float]:
    n = p[P_N]
    alpha, k, c = p[P_ALPHA], p[P_K], p[P_C]
    t1 = 0.0
    t2 = 0.0
    if p[P_ENG1] != 0.0:
        t1 = mesh_torque(tm1 / n - tl, wm1 / n - wl, alpha, k, c)
    if p[P_ENG2] != 0.0:
        t2 = mesh_torque(tm2 / n - tl, wm2 / n - wl, alpha, k, c)
    eta = p[P_ETA]
    # Reaction on each motor; efficiency losses always oppose the power flow.
    r1 = t1 / n / eta if t1 * wm1 >= 0.0 else t1 / n * eta
    r2 = t2 / n / eta if t2 * wm2 >= 0.0 else t2 / n * eta
    bm, kt, jm = p[P_BM], p[P_KT], p[P_JM]
    f1 = kt * i1 - bm * wm1 - r1
    f2 = kt * i2 - bm * wm2 - r2
    am1 = (f1 - _friction(wm1, f1, p)) / jm
    am2 = (f2 - _friction(wm2, f2, p)) / jm
    if p[P_LOCK] != 0.0:
        al = 0.0
        wl_eff = 0.0
    else:
        grab = 0.0
        if t1 * t2 < 0.0:
            grab = min(abs(t1), abs(t2))
        al = (t1 + t2 + p[P_SGN] * p[P_MGL] * math.sin(tl) - p[P_BL] * wl - p[P_KG] * grab * wl) / p[P_JL]
        wl_eff = wl
    return wl_eff, al, wm1, am1, wm2, am2, t1, t2


@njit(cache=True)
def _current_target(cmd: float, w: float, p: npt.NDArray[np.float64]) -> tuple[float, bool]:
    imax = p[P_IMAX]
    sat = False
    target = cmd
    if target > imax:
        target = imax
        sat = True
    elif target < -imax:
        target = -imax
        sat = True
    # The supply can only push current against the back-EMF K_e·ω (K_e = K_t in SI units).
    emf = p[P_KT] * w
    hi = (p[P_VS] - emf) / p[P_R]
    lo = (-p[P_VS] - emf) / p[P_R]
    if target > hi:
        target = hi
        sat = True
    elif target < lo:
        target = lo
        sat = True
    return target, sat


@njit(cache=True)
def advance(
    x: npt.NDArray[np.float64],
    p: npt.NDArray[np.float64],
    i1_cmd: float,
    i2_cmd: float,
    n_sub: int,
    diag: npt.NDArray[np.float64],
) -> None:
    """Advance the state ``x`` in place by ``n_sub`` substeps with current setpoints held.

    ``diag`` (length N_DIAG) receives the period's true mesh torques at the end, the number of
    substeps with no engaged mesh in contact, the peak |mesh torque| and the number of substeps
    in which a drive's current was limited.
    """
    dt = p[P_DT]
    lag = p[P_ILAG]
    h2 = 0.5 * dt
    alpha = p[P_ALPHA]
    n = p[P_N]
    gap_open = 0.0
    peak = 0.0
    sat_count = 0.0
    t1 = 0.0
    t2 = 0.0
    for _ in range(n_sub):
        tl, wl, tm1, wm1, i1, tm2, wm2, i2 = x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7]
        # Current loop: exact first-order lag towards the (limited) setpoint.
        tg1, s1 = _current_target(i1_cmd, wm1, p)
        tg2, s2 = _current_target(i2_cmd, wm2, p)
        if p[P_ENG2] == 0.0 and i2_cmd == 0.0:
            s2 = False
        i1 = tg1 + (i1 - tg1) * lag
        i2 = tg2 + (i2 - tg2) * lag
        if s1 or s2:
            sat_count += 1.0
        # Classical RK4 on the mechanics, currents held over the substep.
        a1, b1, c1, d1, e1, f1, t1, t2 = _derivs(tl, wl, tm1, wm1, tm2, wm2, i1, i2, p)
        a2, b2, c2, d2, e2, f2, _u, _v = _derivs(
            tl + h2 * a1, wl + h2 * b1, tm1 + h2 * c1, wm1 + h2 * d1, tm2 + h2 * e1, wm2 + h2 * f1, i1, i2, p
        )
        a3, b3, c3, d3, e3, f3, _u, _v = _derivs(
            tl + h2 * a2, wl + h2 * b2, tm1 + h2 * c2, wm1 + h2 * d2, tm2 + h2 * e2, wm2 + h2 * f2, i1, i2, p
        )
        a4, b4, c4, d4, e4, f4, _u, _v = _derivs(
            tl + dt * a3, wl + dt * b3, tm1 + dt * c3, wm1 + dt * d3, tm2 + dt * e3, wm2 + dt * f3, i1, i2, p
        )
        s6 = dt / 6.0
        x[0] = tl + s6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        x[1] = wl + s6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        x[2] = tm1 + s6 * (c1 + 2.0 * c2 + 2.0 * c3 + c4)
        x[3] = wm1 + s6 * (d1 + 2.0 * d2 + 2.0 * d3 + d4)
        x[4] = i1
        x[5] = tm2 + s6 * (e1 + 2.0 * e2 + 2.0 * e3 + e4)
        x[6] = wm2 + s6 * (f1 + 2.0 * f2 + 2.0 * f3 + f4)
        x[7] = i2
        if p[P_LOCK] != 0.0:
            x[1] = 0.0
        # Contact bookkeeping at the end of the substep.
        c1_on = p[P_ENG1] != 0.0 and abs(x[2] / n - x[0]) > alpha
        c2_on = p[P_ENG2] != 0.0 and abs(x[5] / n - x[0]) > alpha
        if not (c1_on or c2_on):
            gap_open += 1.0
        m = max(abs(t1), abs(t2))
        if m > peak:
            peak = m
    # Mesh torques at the end state (for figures), recomputed so they match x exactly.
    _a, _b, _c, _d, _e, _f, t1, t2 = _derivs(x[0], x[1], x[2], x[3], x[5], x[6], x[4], x[7], p)
    diag[D_TAU1] = t1
    diag[D_TAU2] = t2
    diag[D_GAP_OPEN_SUBSTEPS] = gap_open
    diag[D_PEAK_MESH] = peak
    diag[D_SAT_SUBSTEPS] = sat_count
    diag[D_CONTACT1] = 1.0 if (p[P_ENG1] != 0.0 and abs(x[2] / n - x[0]) > alpha) else 0.0
    diag[D_CONTACT2] = 1.0 if (p[P_ENG2] != 0.0 and abs(x[5] / n - x[0]) > alpha) else 0.0


@njit(cache=True)
def sample_counts(x: npt.NDArray[np.float64], p: npt.NDArray[np.float64]) -> tuple[int, int, int]:
    """Encoder readings (load, motor 1, motor 2) in whole counts, as the drives latch them at SYNC."""
    two_pi = 2.0 * math.pi
    load = math.floor(x[X_TL] * p[P_CPR_L] / two_pi)
    m1 = math.floor(x[X_TM1] * p[P_CPR_M] / two_pi)
    m2 = math.floor(x[X_TM2] * p[P_CPR_M] / two_pi)
    return load, m1, m2


@njit(cache=True)
def energy(x: npt.NDArray[np.float64], p: npt.NDArray[np.float64]) -> float:
    """Total mechanical energy: kinetic of load and rotors, gravity, and mesh spring energy.

    Potential is measured so that it is consistent with the gravity torque s·m·g·l·sin θ:
    V = s·m·g·l·cos θ (inverted: highest at θ = 0).
    """
    n = p[P_N]
    e = 0.5 * p[P_JL] * x[X_WL] ** 2 + 0.5 * p[P_JM] * (x[X_WM1] ** 2 + x[X_WM2] ** 2)
    e += p[P_SGN] * p[P_MGL] * math.cos(x[X_TL])
    alpha, k = p[P_ALPHA], p[P_K]
    for j in range(2):
        if p[P_ENG1 + j] != 0.0:
            d = x[X_TM1 + 3 * j] / n - x[X_TL]
            if d > alpha:
                e += 0.5 * k * (d - alpha) ** 2
            elif d < -alpha:
                e += 0.5 * k * (d + alpha) ** 2
    return e


@dataclass
class Rig:
    """Convenience wrapper: a rig's parameters and state, advanced one control period at a time."""

    params: npt.NDArray[np.float64]
    state: npt.NDArray[np.float64]
    substeps: int
    diag: npt.NDArray[np.float64]

    @classmethod
    def from_config(
        cls,
        rig: RigConfig,
        period_s: float,
        engaged: tuple[bool, bool] = (True, True),
        load_locked: bool = False,
    ) -> Rig:
        """A rig at its configured initial condition, both meshes centred in their gaps."""
        p = make_params(rig, engaged=engaged, load_locked=load_locked)
        return cls(
            params=p,
            state=initial_state(rig),
            substeps=round(period_s / rig.substep_s),
            diag=np.zeros(N_DIAG),
        )

    def step(self, i1_cmd: float, i2_cmd: float) -> None:
        """Advance one control period with the two current setpoints held."""
        advance(self.state, self.params, i1_cmd, i2_cmd, self.substeps, self.diag)

    def counts(self) -> tuple[int, int, int]:
        """Encoder counts (load, motor 1, motor 2) of the current state."""
        return sample_counts(self.state, self.params)

    def energy(self) -> float:
        """Total mechanical energy of the current state (J)."""
        return float(energy(self.state, self.params))


def initial_state(rig: RigConfig) -> npt.NDArray[np.float64]:
    """Initial state: pendulum at its configured angle/velocity, both motors at rest, meshes centred."""
    x = np.zeros(N_STATE)
    th0 = rig.pendulum.initial_angle_rad
    w0 = rig.pendulum.initial_velocity_rad_s
    n = rig.gear.ratio
    x[X_TL] = th0
    x[X_WL] = w0
    x[X_TM1] = th0 * n
    x[X_WM1] = w0 * n
    x[X_TM2] = th0 * n
    x[X_WM2] = w0 * n
    return x


def warm_up(x: npt.NDArray[np.float64] | None = None, p: npt.NDArray[np.float64] | None = None) -> None:
    """Compile (or load from the disk cache) the kernels the emulator and the simulator step with.

    ``x`` / ``p`` a state and parameters (default: the shipped rig's; ``x`` is not changed). numba
    types the kernels by their arguments' types, not their values, so one warm-up covers every rig.
    """
    if x is None or p is None:
        from dad_hil.config import load_config

        rig = load_config().rig
        x, p = initial_state(rig) if x is None else x, make_params(rig) if p is None else p
    sample_counts(x, p)
    advance(x.copy(), p, 0.0, 0.0, 0, np.zeros(N_DIAG))
    mesh_torques(x, p)
