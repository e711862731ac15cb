"""Reference trajectories r(t) with their first two derivatives, as the tracking law needs them.

Three kinds, chosen by ``control.reference.type``:

- ``step``: r = initial before ``step_time_s``, final after; ṙ = r̈ = 0 (regulation, e.g. to upright).
- ``sine``: r = offset + A·sin(2πft) -- the paper swings the pendulum between its −1 and +1 extremes.
- ``chirp``: linear sweep from f0 to f1 over ``sweep_time_s``, then holds f1:
  φ(t) = 2π(f0·t + (f1 − f0)·t²/(2T)), r = offset + A·sin φ.

The generator is a pure function of time (jitted), so the offline simulator, the real-time loop
and replay all see the same r for the same t.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from dad_hil.config import ReferenceConfig
from dad_hil.jit import njit

__all__ = ["REF_CHIRP", "REF_SINE", "REF_STEP", "make_reference_params", "reference", "step_size"]

REF_STEP, REF_SINE, REF_CHIRP = 0, 1, 2
_KIND = {"step": REF_STEP, "sine": REF_SINE, "chirp": REF_CHIRP}

# Packed parameter indices.
R_KIND, R_INITIAL, R_FINAL, R_TSTEP, R_AMP, R_FREQ, R_OFFSET, R_F0, R_F1, R_TSWEEP = range(10)


def make_reference_params(ref: ReferenceConfig) -> npt.NDArray[np.float64]:
    """Pack a reference config for :func:`reference`."""
    q = np.zeros(10)
    q[R_KIND] = _KIND[ref.type]
    q[R_INITIAL] = ref.initial_rad
    q[R_FINAL] = ref.final_rad
    q[R_TSTEP] = ref.step_time_s
    q[R_AMP] = ref.amplitude_rad
    q[R_FREQ] = ref.frequency_hz
    q[R_OFFSET] = ref.offset_rad
    q[R_F0] = ref.start_frequency_hz
    q[R_F1] = ref.end_frequency_hz
    q[R_TSWEEP] = ref.sweep_time_s
    return q


def step_size(ref: ReferenceConfig) -> float:
    """The 'size' of a reference that settling bands are relative to (step height or amplitude)."""
    if ref.type == "step":
        return abs(ref.final_rad - ref.initial_rad)
    return ref.amplitude_rad


@njit(cache=True)
def reference(q: npt.NDArray[np.float64], t: float) -> tuple[float, float, float]:
    """(r, ṙ, r̈) at time ``t``."""
    kind = int(q[R_KIND])
    if kind == REF_STEP:
        return (q[R_FINAL] if t >= q[R_TSTEP] else q[R_INITIAL]), 0.0, 0.0
    a = q[R_AMP]
    if kind == REF_SINE:
        w = 2.0 * math.pi * q[R_FREQ]
        s = math.sin(w * t)
        return q[R_OFFSET] + a * s, a * w * math.cos(w * t), -a * w * w * s
    # chirp
    f0, f1, tsw = q[R_F0], q[R_F1], q[R_TSWEEP]
    if t <= tsw:
        phase = 2.0 * math.pi * (f0 * t + 0.5 * (f1 - f0) * t * t / tsw)
        dphase = 2.0 * math.pi * (f0 + (f1 - f0) * t / tsw)
        ddphase = 2.0 * math.pi * (f1 - f0) / tsw
    else:
        phase = 2.0 * math.pi * (f0 * tsw + 0.5 * (f1 - f0) * tsw + f1 * (t - tsw))
        dphase = 2.0 * math.pi * f1
        ddphase = 0.0
    s = math.sin(phase)
    c = math.cos(phase)
    return q[R_OFFSET] + a * s, a * c * dphase, a * (-s * dphase * dphase + c * ddphase)
