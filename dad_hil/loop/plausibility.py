"""Is a load-encoder reading physically possible? The bound of one period's motion, from the config.

A drive's FEEDBACK can be well formed and still wrong: an encoder glitch (a count jump from a
noisy line, a lost index) is a valid frame with an impossible position. The controller must not
act on it, so :class:`EncoderGate` rejects a load position that moved more since the last
accepted one than the rig can move in that time (:func:`load_step_bound_rad`).

The bound, per control period T, with a generous margin on each term (docs/design.md §3):

* the fastest the load can turn: the motors' no-load speed at the supply, V / (K_t · N) (the
  drives cannot push faster, back-EMF eats the supply), *plus* the speed the pendulum gains
  falling through its whole swing under gravity, sqrt(4 · m·g·l / J_L) (back-driving the motors;
  the sum covers both at once);
* the most it can gain in one period: (2 · N · K_t · I_max + m·g·l) / J_L · T (both motors at
  the current limit plus gravity on the bare load);
* the whole backlash gap 2α (the load may rattle across it), and one count of quantisation.

Over n periods since the last accepted reading the speed terms scale with n, so a reading after
a few missed cycles is judged by the time that really passed.
"""

from __future__ import annotations

import math
from typing import Final

from dad_hil.config import Config

__all__ = ["EncoderGate", "load_step_bound_counts", "load_step_bound_rad"]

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


class EncoderGate:
    """Per drive: the last accepted load position (wire value) and the periods since.

    ``bits`` is the wire width of the load position (it wraps): jumps are taken modulo it.
    """

    def __init__(self, cfg: Config, nodes: list[int], bits: int) -> None:
        counts_per_rad = cfg.rig.sensors.load_encoder_cpr / (2.0 * math.pi)
        speed, gap = _speed_and_gap(cfg)
        self._per_period = speed * cfg.control.period_s * counts_per_rad
        self._fixed = gap * counts_per_rad + 1.0
        self._modulus = 1 << bits
        self._half = self._modulus >> 1
        self._last: dict[int, int | None] = dict.fromkeys(nodes)
        self._age = dict.fromkeys(nodes, 1)
        self.last_jump = 0
        """The rejected jump of the latest :meth:`check` that failed (counts)."""
        self.last_bound = 0
        """The bound it was judged by (counts)."""

    def check(self, node: int, raw: int) -> bool:
        """True (and remembered) when ``raw`` is a possible position for ``node`` now."""
        last = self._last[node]
        if last is not None:
            jump = abs((raw - last + self._half) % self._modulus - self._half)
            bound = math.ceil(self._fixed + self._per_period * self._age[node])
            if jump > bound:
                self._age[node] += 1
                self.last_jump, self.last_bound = jump, bound
                return False
        self._last[node] = raw
        self._age[node] = 1
        return True

    def missed(self, node: int) -> None:
        """No reading from ``node`` this cycle: the next one is judged over one more period."""
        self._age[node] += 1
