"""The commissioning experiments of ``dad-hil identify``: open-loop plans, run as the loop's setpoint source.

An :class:`Experiment` takes the law's place in the :class:`~dad_hil.loop.controller.Controller`
(:attr:`~dad_hil.loop.controller.Controller.step`, the same signature as
:func:`dad_hil.control.law.control_step`): each cycle it gets the encoder counts latched at SYNC k
-- nothing else, never the plant's state -- and returns two current setpoints. Its plan is fixed
in advance (a :class:`Plan`: per cycle and per motor a mode and a load-side reference), so the
estimators know which samples belong to which segment.

Each motor is in one of three modes:

- ``ZERO``: no current (the motor is dragged along, or rests, behind its backlash).
- ``TRACK``: a gentle PD servo on the motor's own encoder towards N·(x_ref + offset), x_ref a
  load-side trajectory: the motor pushes the load through its mesh.
- ``FOLLOW``: the same servo towards N·(θ_L + c), θ_L the load encoder (the centre of its
  count) and c the motor's gap centre found by the backlash test: the motor keeps to the middle
  of its gap and transmits nothing, so the load swings freely, or only the other motor drives
  it (D-AD's ability to drive each motor alone), and this motor's current is its own friction.

The PD gains come from the config's nominal inertias: the derivative gain is 0.3·J_rotor/T (a
free rotor under a one-period delay stays well damped), the proportional gain gives a critically
damped loop on the rotor plus the reflected load. They are deliberately soft: the experiments
read what the rig does, not how well a servo holds it.

Bounds (``identify:``): currents are clamped to ``identify.current_limit_a``; a load angle
outside ``|θ| <= identify.window_rad`` raises :class:`~dad_hil.errors.SafetyStop` inside the
cycle, which ends the run through the controller's one safe stop (zero setpoints, DISABLE).
"""

from __future__ import annotations

import enum
import itertools
import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from dad_hil.config import Config, ConfigError
from dad_hil.control import law
from dad_hil.errors import SafetyStop

__all__ = [
    "Experiment",
    "Mode",
    "Plan",
    "backlash_plan",
    "check_servo",
    "ramp_profile",
    "servo_gains",
    "sweep_plan",
    "swing_plan",
]

SETTLE_S = 0.3
"""Every plan starts with this long at zero current: the velocity filters start, the rig rests."""
VELOCITY_FILTER_HZ = 100.0
"""First-order low-pass on the motors' finite-difference velocities (the servo's damping term)."""
LOAD_FILTER_HZ = 10.0
"""First-order low-pass on the load's finite-difference velocity (FOLLOW's velocity reference)."""
REST_COUNTS = 2
"""How many load-encoder counts the load may move while settling (no current) and still count as
at rest: a count's flicker at an edge, never a swing."""


class Mode(enum.IntEnum):
    """What a motor does in a cycle of a plan."""

    ZERO = 0
    TRACK = 1
    FOLLOW = 2


@dataclass
class Plan:
    """An experiment's plan, one entry per cycle: per motor a mode, the load-side reference
    (position and speed, TRACK only) and an offset (TRACK: added to x_ref; FOLLOW: the gap centre)."""

    name: str
    period_s: float
    mode: npt.NDArray[np.int64]
    """(2, n) :class:`Mode` per motor and cycle."""
    x_ref: npt.NDArray[np.float64]
    """(2, n) load-side reference of each motor [rad]."""
    v_ref: npt.NDArray[np.float64]
    """(2, n) its speed [rad/s]."""
    segment: npt.NDArray[np.int64]
    """(n,) the constant-speed segment a cycle belongs to (-1: none, or a ramp)."""
    offset: list[float | None] = field(default_factory=lambda: [None, None])
    """Per motor: TRACK's base (None: the motor's start, motor angle / N) or FOLLOW's gap centre."""
    release_cycle: int = -1
    """Swing: the first cycle both motors follow (the load swings freely from here)."""

    @property
    def cycles(self) -> int:
        """Planned length in cycles."""
        return int(self.mode.shape[1])

    @property
    def duration_s(self) -> float:
        """Planned length in seconds (rig time)."""
        return self.cycles * self.period_s


def ramp_profile(
    waypoints: list[float], speed: float, accel: float, period: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    """(x, v, segment) per cycle through ``waypoints``: trapezoidal moves at ``speed`` (ramps at
    ``accel``); segment ``i`` marks move i's constant-speed part, -1 the ramps."""
    xs: list[float] = []
    vs: list[float] = []
    seg: list[int] = []
    for i, (a, b) in enumerate(itertools.pairwise(waypoints)):
        dist = abs(b - a)
        sgn = 1.0 if b >= a else -1.0
        t_acc = min(speed / accel, math.sqrt(dist / accel))
        v_top = accel * t_acc
        t_flat = max(0.0, (dist - accel * t_acc**2) / v_top) if v_top > 0 else 0.0
        total = 2 * t_acc + t_flat
        for t in np.arange(0.0, total, period):
            if t < t_acc:
                x, v, s = 0.5 * accel * t * t, accel * t, -1
            elif t < t_acc + t_flat:
                x, v, s = 0.5 * accel * t_acc**2 + v_top * (t - t_acc), v_top, i
            else:
                td = total - t
                x, v, s = dist - 0.5 * accel * td * td, accel * td, -1
            xs.append(a + sgn * x)
            vs.append(sgn * v)
            seg.append(s)
    return np.array(xs), np.array(vs), np.array(seg, dtype=np.int64)


def _plan(name: str, cfg: Config, n: int) -> Plan:
    """An all-ZERO plan of ``n`` cycles after the settle time."""
    period = cfg.control.period_s
    total = n + round(SETTLE_S / period)
    return Plan(
        name,
        period,
        np.zeros((2, total), dtype=np.int64),
        np.zeros((2, total)),
        np.zeros((2, total)),
        np.full(total, -1, dtype=np.int64),
    )


def _checked(plan: Plan, cfg: Config) -> Plan:
    """``plan`` if it fits ``identify.max_time_s``, else a one-line refusal."""
    limit = cfg.identify.max_time_s
    if plan.duration_s > limit:
        raise ConfigError(
            f"identify {plan.name}: the experiment takes {plan.duration_s:.1f} s of rig time, more than"
            f" identify.max_time_s = {limit:g} s (lower the speeds' count or the amplitude, or raise the limit)"
        )
    return plan


def backlash_plan(cfg: Config, motor: int) -> Plan:
    """Slow reversals of ``motor`` (0 or 1) about its start, ±``backlash_travel_rad``, the other at zero."""
    ident, period = cfg.identify, cfg.control.period_s
    a = ident.backlash_travel_rad
    x, v, seg = ramp_profile([0.0, a, -a, a, -a, 0.0], ident.backlash_speed_rad_s, 1.0, period)
    plan = _plan(f"backlash (motor {motor + 1})", cfg, len(x))
    start = plan.cycles - len(x)
    plan.mode[motor, start:] = Mode.TRACK
    plan.x_ref[motor, start:] = x
    plan.v_ref[motor, start:] = v
    plan.segment[start:] = seg
    return _checked(plan, cfg)


def sweep_plan(cfg: Config, driver: int, centres: tuple[float, float]) -> Plan:
    """Constant-speed sweeps of the load over ±``sweep_amplitude_rad`` by ``driver`` alone, at each
    of ``sweep_speeds_rad_s``; the other motor follows in the middle of its gap (``centres``)."""
    ident, period = cfg.identify, cfg.control.period_s
    amp = ident.sweep_amplitude_rad
    parts = [
        ramp_profile([0.0, amp, -amp, 0.0], speed, ident.sweep_acceleration_rad_s2, period)
        for speed in ident.sweep_speeds_rad_s
    ]
    n_moves = 3
    x = np.concatenate([p[0] for p in parts])
    v = np.concatenate([p[1] for p in parts])
    seg = np.concatenate([np.where(p[2] >= 0, p[2] + n_moves * i, -1) for i, p in enumerate(parts)])
    plan = _plan(f"sweep (motor {driver + 1} drives)", cfg, len(x))
    start = plan.cycles - len(x)
    other = 1 - driver
    plan.mode[driver, start:] = Mode.TRACK
    plan.x_ref[driver, start:] = x
    plan.v_ref[driver, start:] = v
    plan.mode[other, start:] = Mode.FOLLOW
    plan.segment[start:] = seg
    plan.offset = [centres[0], centres[1]]
    return _checked(plan, cfg)


def swing_plan(cfg: Config, centres: tuple[float, float]) -> Plan:
    """Motor 1 lifts the load to ``swing_angle_rad`` (motor 2 follows), holds, then both follow:
    the load swings freely for ``swing_time_s``."""
    ident, period = cfg.identify, cfg.control.period_s
    x, v, _ = ramp_profile([0.0, ident.swing_angle_rad], 0.3, 2.0, period)
    hold = round(1.0 / period)
    free = round(ident.swing_time_s / period)
    plan = _plan("swing", cfg, len(x) + hold + free)
    start = plan.cycles - len(x) - hold - free
    lift = slice(start, start + len(x) + hold)
    plan.mode[0, lift] = Mode.TRACK
    plan.x_ref[0, start : start + len(x)] = x
    plan.x_ref[0, start + len(x) : start + len(x) + hold] = x[-1]
    plan.v_ref[0, start : start + len(x)] = v
    plan.mode[1, start:] = Mode.FOLLOW
    plan.release_cycle = start + len(x) + hold
    plan.mode[0, plan.release_cycle :] = Mode.FOLLOW
    plan.offset = [centres[0], centres[1]]
    return _checked(plan, cfg)


def servo_gains(cfg: Config) -> tuple[float, float, float]:
    """The experiments' PD gains from the config's nominal inertias: (Kp TRACK, Kd, Kp FOLLOW).

    Kd = 0.3·J_rotor/T keeps a free rotor well damped under the one-period delay; Kp makes TRACK
    critically damped on the rotor plus the reflected load. FOLLOW moves a free rotor: critically
    damped on the rotor alone, stiffer, so that its lag behind the load stays inside the gap. All
    three scale with 1/T², so a slow cycle leaves a soft servo (:func:`check_servo`).
    """
    rig, period = cfg.rig, cfg.control.period_s
    j_rotor = rig.motor.rotor_inertia_kgm2
    j_eff = j_rotor + rig.pendulum.inertia_kgm2 / rig.gear.ratio**2
    kd = 0.3 * j_rotor / period
    return j_eff * (kd / (2.0 * j_eff)) ** 2, kd, kd**2 / (4.0 * j_rotor)


def check_servo(cfg: Config) -> None:
    """Refuse, in one line, a control period too slow for the experiments' servo.

    The servo's stiffness is bounded by the one-period delay (:func:`servo_gains`), so a motor
    lags its target by its Coulomb friction / Kp. In the backlash test the motor must still push
    the load past its flank: the lag (at the load) has to stay below the reversal amplitude less
    half the nominal gap; in FOLLOW it has to stay inside half the gap. Both lags grow as T².
    """
    rig, period = cfg.rig, cfg.control.period_s
    kp, _kd, kp_free = servo_gains(cfg)
    friction, n = rig.motor.coulomb_friction_nm, rig.gear.ratio
    half_gap = 0.5 * math.radians(rig.gear.backlash_deg)
    travel = cfg.identify.backlash_travel_rad
    checks = (
        (friction / kp / n, travel - half_gap, "identify.backlash_travel_rad less half the gap"),
        (friction / kp_free / n, half_gap, "half the gap (a following motor would touch its flank)"),
    )
    failed = [(lag, room, what) for lag, room, what in checks if lag >= room]
    if not failed:
        return
    lag, room, what = failed[0]
    # Both lags grow as T²: the longest period that passes every check.
    fastest = period * min(math.sqrt(max(r, 0.0) / g) for g, r, _w in failed)
    # A longer travel helps only when the backlash run's check is the one that failed.
    other = (
        f" or raise identify.backlash_travel_rad above {1.5 * lag + half_gap:.3g} rad"
        if [c[2] for c in failed] == [checks[0][2]]
        else ""
    )
    raise ConfigError(
        f"identify: control.period_s = {period:g} s is too slow for the experiments' servo: its"
        f" stiffness at this period leaves the motors {lag:.4f} rad (at the load) behind their"
        f" targets against Coulomb friction, not less than {what} ({room:.4f} rad); use a period"
        f" below {fastest:.3g} s{other}"
    )


class Experiment:
    """A :class:`Plan` as the controller's setpoint source (call signature of ``control_step``).

    Reads only the counts it is given. ``out`` gets the two currents (``O_I1``, ``O_I2``), the
    load angle and its filtered speed (``O_THETA``, ``O_OMEGA``) and the driving motor's reference
    (``O_R``); the rest is zero (no law runs).
    """

    def __init__(self, cfg: Config, plan: Plan) -> None:
        rig, ident = cfg.rig, cfg.identify
        self.plan, self.period = plan, cfg.control.period_s
        self.n = rig.gear.ratio
        self.kt = rig.motor.torque_constant_nm_per_a
        self.q_load = 2.0 * math.pi / rig.sensors.load_encoder_cpr
        self.q_motor = 2.0 * math.pi / rig.sensors.motor_encoder_cpr
        self.window = ident.window_rad
        self.i_max = ident.current_limit_a
        self.kp, self.kd, self.kp_free = servo_gains(cfg)
        self.a_m = 1.0 - math.exp(-2.0 * math.pi * VELOCITY_FILTER_HZ * self.period)
        self.a_l = 1.0 - math.exp(-2.0 * math.pi * LOAD_FILTER_HZ * self.period)
        self.base = [0.0, 0.0]
        self.prev: list[float] | None = None
        self.k_prev = 0.0
        self.w = [0.0, 0.0, 0.0]  # motor 1, motor 2 (motor rad/s), load (rad/s): filtered
        self.settle_cycles = round(SETTLE_S / self.period)
        # The load counts seen while settling; None once checked.
        self.rest_range: list[float] | None = [math.inf, -math.inf]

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
        """One cycle: counts latched at SYNC ``k`` → two current setpoints in ``out``."""
        pos = [motor1_counts * self.q_motor, motor2_counts * self.q_motor, (load_counts + 0.5) * self.q_load]
        self._filter(pos, k)
        theta = pos[2]
        i = min(int(k), self.plan.cycles - 1)
        if abs(theta) > self.window:
            raise SafetyStop(
                f"identify {self.plan.name}: the load left its angle window: {theta:+.3f} rad beyond"
                f" ±{self.window:g} rad (identify.window_rad) at t = {k * self.period:.3f} s;"
                " both currents set to zero"
            )
        if self.rest_range is not None:
            self._check_rest(i, load_counts)
        out[:] = 0.0
        for m in (0, 1):
            out[law.O_I1 if m == 0 else law.O_I2] = self._current(m, i, pos)
        out[law.O_THETA] = theta
        out[law.O_OMEGA] = self.w[2]
        out[law.O_R] = float(
            self.plan.x_ref[0, i] if self.plan.mode[0, i] == Mode.TRACK else self.plan.x_ref[1, i]
        )

    def _check_rest(self, i: int, load_counts: float) -> None:
        """While settling (no current): the load must rest. A swinging load would be read as
        backlash and friction, so one that moved over the settle time stops the experiment (zero
        currents) in one line, at the settle's last cycle (the window's stop comes first)."""
        assert self.rest_range is not None
        lo, hi = self.rest_range
        lo, hi = min(lo, load_counts), max(hi, load_counts)
        self.rest_range = [lo, hi]
        if i < self.settle_cycles - 1:  # a real-time loop may skip the last slot: ">=" below
            return
        self.rest_range = None
        moved = hi - lo
        if moved > REST_COUNTS:
            raise SafetyStop(
                f"identify {self.plan.name}: the load is not at rest: it moved {moved:.0f} load-encoder"
                f" counts in the first {(i + 1) * self.period:.2f} s without current; let the pendulum"
                " hang still, then start again (both currents set to zero)"
            )

    def _filter(self, pos: list[float], k: float) -> None:
        """Update the filtered velocities from cycle ``k``'s positions (the first cycle: at rest).
        The interval is (k − k_prev)·T: a real-time loop skips the slots it was too late for."""
        prev, self.prev = self.prev, pos
        k_prev, self.k_prev = self.k_prev, k
        if prev is None:
            self.base = [pos[0] / self.n, pos[1] / self.n]
            return
        dt = max(1.0, k - k_prev) * self.period
        for j, a in ((0, self.a_m), (1, self.a_m), (2, self.a_l)):
            raw = (pos[j] - prev[j]) / dt
            self.w[j] += a * (raw - self.w[j])

    def _current(self, m: int, i: int, pos: list[float]) -> float:
        """Motor ``m``'s setpoint in cycle ``i`` of the plan (A, clamped to the limit)."""
        plan, n = self.plan, self.n
        mode = plan.mode[m, i]
        if mode == Mode.ZERO:
            return 0.0
        offset = plan.offset[m]
        if mode == Mode.TRACK:
            base = self.base[m] if offset is None else offset
            target, speed = n * (plan.x_ref[m, i] + base), n * plan.v_ref[m, i]
            kp = self.kp
        else:
            # The speed to follow: the driving motor's when the other one drives (it moves with
            # the load and its encoder is fine), else the load's own (filtered) speed.
            other = 1 - m
            driving = plan.mode[other, i] == Mode.TRACK
            target = n * (pos[2] + (offset or 0.0))
            speed, kp = (self.w[other] if driving else n * self.w[2]), self.kp_free
        torque = kp * (target - pos[m]) + self.kd * (speed - self.w[m])
        return max(-self.i_max, min(self.i_max, torque / self.kt))
