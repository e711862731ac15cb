r"""The two scenarios ``dad-hil compare`` runs: regulation to a set-point and tracking a sine.

- **regulation** (:func:`regulation_scenario`): the config as given -- on the default rig the
  inverted pendulum regulated to upright from 0.1 rad (the paper's Fig. 4 step).
- **tracking** (:func:`tracking_scenario`): a sine reference r = A·sin(2πft), A = 0.3 rad,
  f = 0.5 Hz, offset 0, with the plant started *on* the trajectory (θ(0) = r(0) = 0,
  ω(0) = ṙ(0) = A·2πf) so that no start-up transient dominates the run.

Why these numbers. The point of the tracking scenario is a demand well above twice the preload,
where the fading preload (``dad-fading``) stops opposing the motors and lets both push the same
way. For the inverted pendulum, J·θ̈ = τ_d + m·g·l·sin θ, so on the sine the feed-forward demand
is τ_d ≈ −(J·(2πf)² + m·g·l)·A·sin(2πft) (small angle). On the default rig J = J_load + 2·J_m·N²
= 0.027 + 2·1.1e-6·66² ≈ 0.0366 kg·m² and m·g·l ≈ 0.883 N·m, so the peak demand is
(0.0366·π² + 0.883)·0.3 ≈ 0.37 N·m: 3.7× the default preload τ_g = 0.1 N·m, and |τ_d| > 2τ_g for
about 64 % of each period (|sin| > 0.54) -- ``dad-fading`` spends most of the run in its
shared-direction regime, ``dad-constant`` burns current pushing the anti-drive against the drive.
The law adds the friction feed-forward (two motors' Coulomb friction at the load, 2·0.3 mN·m·66
≈ 0.04 N·m, and viscous ≈ 0.01 N·m), so the smooth demand peaks near 0.42 N·m; the recorded peak
of |τ_d| is higher (≈ 0.53 N·m on the default rig) because every load-encoder count flip kicks the
velocity estimate and with it τ_d.
0.5 Hz (π rad/s) is well inside the bandwidth of the error dynamics (poles at 5 rad/s with the
default gains), so tracking is good for all allocations and the comparison is about the cost,
not about a loop at its limit; 0.3 rad stays far from the current limit (3 A·K_t·N ≈ 4.6 N·m per
motor) and within the range where sin θ ≈ θ. ``compare`` prints the run's actual peak |τ_d|, so
the claim is checked on whatever rig is configured.

The error, settling and steady-window definitions of :mod:`dad_hil.results.metrics` apply unchanged
(error = θ − r; the settling band is relative to the amplitude).
"""

from __future__ import annotations

import math
from collections.abc import Callable

from dad_hil.config import Config

__all__ = [
    "SCENARIOS",
    "TRACKING_AMPLITUDE_RAD",
    "TRACKING_FREQUENCY_HZ",
    "regulation_scenario",
    "tracking_scenario",
]

TRACKING_AMPLITUDE_RAD = 0.3
TRACKING_FREQUENCY_HZ = 0.5


def regulation_scenario(cfg: Config) -> Config:
    """Regulation: the configured reference and initial condition, unchanged."""
    return cfg


def tracking_scenario(cfg: Config) -> Config:
    """Tracking: the sine reference of the module docstring, the plant started on it."""
    a, f = TRACKING_AMPLITUDE_RAD, TRACKING_FREQUENCY_HZ
    return cfg.with_changes(
        **{
            "control.reference": {"type": "sine", "amplitude_rad": a, "frequency_hz": f, "offset_rad": 0.0},
            "rig.pendulum.initial_angle_rad": 0.0,
            "rig.pendulum.initial_velocity_rad_s": a * 2.0 * math.pi * f,
        }
    )


SCENARIOS: dict[str, Callable[[Config], Config]] = {
    "regulation": regulation_scenario,
    "tracking": tracking_scenario,
}
"""Scenario name → config transform, in the order ``compare`` runs them."""
