"""Is an encoder reading physically possible? The bound of one period's motion, from the config.

A drive's FEEDBACK can be well formed and still wrong: an encoder glitch (a count jump from a
noisy line, a lost index) is a valid frame with an impossible position. The controller must not
act on it, so :class:`EncoderGate` rejects a load position that moved more since the last
accepted one than the rig can move in that time (:func:`load_step_bound_rad`), and the same for
each motor encoder (:func:`motor_step_bound_rad`: the fused estimator takes the load angle from
the motor encoders, so a motor glitch would be acted on as surely as a load one).

The bound, per control period T, with a generous margin on each term (docs/design.md §3):

* the fastest the load can turn: the motors' no-load speed at the supply, V / (K_t · N) (the
  drives cannot push faster, back-EMF eats the supply), *plus* the speed the pendulum gains
  falling through its whole swing under gravity, sqrt(4 · m·g·l / J_L) (back-driving the motors;
  the sum covers both at once);
* the most it can gain in one period: (2 · N · K_t · I_max + m·g·l) / J_L · T (both motors at
  the current limit plus gravity on the bare load);
* the whole backlash gap 2α (the load may rattle across it), and one count of quantisation.

A motor is bound by the load's motion through the gear, N times the above (the gap, too, is N
times wider at the motor), plus what its bare rotor gains in one period at the current limit
inside the gap, K_t · I_max / J_r · T: a motor is free of the load while it crosses the gap.
The motor bound is ~N times coarser than the load's in angle; at 4096 counts per motor turn it
is ~2000 counts for the default rig, so it catches lost counts in the upper bits (a wrap, a
lost index, a flipped high bit) and no glitch that a real motion could produce.

Over n periods since the last accepted reading the speed terms scale with n, so a reading after
a few missed cycles is judged by the time that really passed.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Final

from dad_hil.config import Config

if TYPE_CHECKING:
    from dad_hil.loop.controller import LoopStats
    from dad_hil.wire.protocol import FeedbackFrame

__all__ = [
    "EncoderGate",
    "FeedbackGate",
    "load_step_bound_counts",
    "load_step_bound_rad",
    "motor_step_bound_counts",
    "motor_step_bound_rad",
]

_G: Final = 9.80665
"""m/s², as the physics uses it (this module imports no physics)."""


def _speed_and_gap(cfg: Config) -> tuple[float, float]:
    """(the largest load speed [rad/s] incl. one period's acceleration, the gap [rad])."""
    rig, period = cfg.rig, cfg.control.period_s
    pend, gear, mot, drv = rig.pendulum, rig.gear, rig.motor, rig.drive
    mgl = pend.mass_kg * _G * pend.com_distance_m
    j_load = pend.inertia_kgm2
    no_load = drv.supply_voltage_v / (mot.torque_constant_nm_per_a * gear.ratio)
    falling = math.sqrt(4.0 * mgl / j_load)
    accel = (2.0 * gear.ratio * mot.torque_constant_nm_per_a * drv.current_limit_a + mgl) / j_load
    return no_load + falling + accel * period, 2.0 * gear.half_gap_rad


def load_step_bound_rad(cfg: Config, periods: int = 1) -> float:
    """The most the load can move in ``periods`` control periods (see the module docstring)."""
    speed, gap = _speed_and_gap(cfg)
    return speed * periods * cfg.control.period_s + gap


def load_step_bound_counts(cfg: Config, periods: int = 1) -> int:
    """:func:`load_step_bound_rad` in load-encoder counts, rounded up, plus one count."""
    counts_per_rad = cfg.rig.sensors.load_encoder_cpr / (2.0 * math.pi)
    return math.ceil(load_step_bound_rad(cfg, periods) * counts_per_rad) + 1


def _motor_speed_and_gap(cfg: Config) -> tuple[float, float]:
    """(the largest motor speed [rad/s] incl. one period's free acceleration, the gap at the motor [rad])."""
    speed, gap = _speed_and_gap(cfg)
    ratio, mot = cfg.rig.gear.ratio, cfg.rig.motor
    free = mot.torque_constant_nm_per_a * cfg.rig.drive.current_limit_a / mot.rotor_inertia_kgm2
    return ratio * speed + free * cfg.control.period_s, ratio * gap


def motor_step_bound_rad(cfg: Config, periods: int = 1) -> float:
    """The most a motor can turn in ``periods`` control periods (see the module docstring)."""
    speed, gap = _motor_speed_and_gap(cfg)
    return speed * periods * cfg.control.period_s + gap


def motor_step_bound_counts(cfg: Config, periods: int = 1) -> int:
    """:func:`motor_step_bound_rad` in motor-encoder counts, rounded up, plus one count."""
    counts_per_rad = cfg.rig.sensors.motor_encoder_cpr / (2.0 * math.pi)
    return math.ceil(motor_step_bound_rad(cfg, periods) * counts_per_rad) + 1


class EncoderGate:
    """Per drive: the last accepted position of one encoder (wire value) and the periods since.

    ``bits`` is the wire width of the position (it wraps): jumps are taken modulo it. The gate
    judges the load encoder, or with ``motor=True`` the drive's motor encoder.
    """

    def __init__(self, cfg: Config, nodes: list[int], bits: int, *, motor: bool = False) -> None:
        sensors = cfg.rig.sensors
        cpr = sensors.motor_encoder_cpr if motor else sensors.load_encoder_cpr
        counts_per_rad = cpr / (2.0 * math.pi)
        speed, gap = _motor_speed_and_gap(cfg) if motor else _speed_and_gap(cfg)
        self.encoder: str = "motor" if motor else "load"
        """Which encoder it judges (for the stop's line)."""
        self._per_period = speed * cfg.control.period_s * counts_per_rad
        self._fixed = gap * counts_per_rad + 1.0
        self._modulus = 1 << bits
        self._half = self._modulus >> 1
        self._last: dict[int, int | None] = dict.fromkeys(nodes)
        self._age = dict.fromkeys(nodes, 1)
        # The bound at each node's age, kept up to date (the check is on the hot path).
        self._bound = {n: self._bound_at(1) for n in nodes}
        self.last_jump = 0
        """The rejected jump of the latest :meth:`check` that failed (counts)."""
        self.last_bound = 0
        """The bound it was judged by (counts)."""

    def _bound_at(self, age: int) -> int:
        return math.ceil(self._fixed + self._per_period * age)

    def fits(self, node: int, raw: int) -> bool:
        """Whether ``raw`` is a possible position for ``node`` now (remembers nothing but the
        rejected jump and its bound, :attr:`last_jump` / :attr:`last_bound`)."""
        last = self._last[node]
        if last is None:
            return True
        jump = abs((raw - last + self._half) % self._modulus - self._half)
        if jump > self._bound[node]:
            self.last_jump, self.last_bound = jump, self._bound[node]
            return False
        return True

    def accept(self, node: int, raw: int) -> None:
        """``raw`` is ``node``'s position now: the next reading is judged from it."""
        self._last[node] = raw
        if self._age[node] != 1:
            self._age[node] = 1
            self._bound[node] = self._bound_at(1)

    def missed(self, node: int) -> None:
        """No reading from ``node`` this cycle: the next one is judged over one more period."""
        self._age[node] += 1
        self._bound[node] = self._bound_at(self._age[node])


class FeedbackGate:
    """Both encoders of every drive's feedback: a frame is usable only when its load *and*
    its motor position are possible (one :class:`EncoderGate` each)."""

    def __init__(self, cfg: Config, nodes: list[int], load_bits: int, motor_bits: int) -> None:
        self.load = EncoderGate(cfg, nodes, load_bits)
        self.motor = EncoderGate(cfg, nodes, motor_bits, motor=True)
        self.why: dict[int, str] = {}
        """Per drive: why its latest frame was rejected (cleared by the next usable one)."""

    def plausible(self, node: int, frame: FeedbackFrame, stats: LoopStats) -> bool:
        """Whether ``frame``'s positions are possible (:meth:`check`); a rejection is counted in
        ``stats.implausible_feedback`` and its reason kept in :attr:`why`."""
        why = self.check(node, frame.load_counts, frame.motor_counts)
        if why is None:
            self.why.pop(node, None)
            return True
        stats.implausible_feedback += 1
        self.why[node] = why
        return False

    def check(self, node: int, load: int, motor: int) -> str | None:
        """None when both positions are possible (both remembered); else why not, in a few words
        (neither remembered: the next frame is judged over one more period)."""
        lg, mg = self.load, self.motor
        if lg.fits(node, load) and mg.fits(node, motor):  # the hot path: both plausible
            lg.accept(node, load)
            mg.accept(node, motor)
            return None
        gate = mg if lg.fits(node, load) else lg
        self.missed(node)
        return f"implausible {gate.encoder} encoder (jump of {gate.last_jump} counts > {gate.last_bound})"

    def missed(self, node: int) -> None:
        """No frame from ``node`` this cycle."""
        self.load.missed(node)
        self.motor.missed(node)
