"""The per-cycle record: one schema for the offline simulator and the real-time loop.

Both write one column per control cycle into a 2-D float array shaped (signal, cycle) and hand
it on as a ``series`` dict (name → 1-D array). The rows are named here once:

- :data:`MEASURED` -- what the controller saw and sent (``dad_hil.results.metrics``'s
  ``MEASURED_SIGNALS``: the same names in metrics, figures and log analysis);
- :data:`SIM_SIGNALS` -- the offline simulator's record: measured, then the plant truth
  (:data:`firmware_model.physics.TRUTH_SIGNALS`);
- :data:`LOOP_SIGNALS` -- the real-time loop's record: measured, then the loop's timing.

The row indices are plain module-level ints (numba freezes them as constants inside a jitted
loop, and the real-time loop pays a global lookup, not a dict lookup, per stored value). The
measured rows have the same index in both records; the truth rows are indices into
:data:`SIM_SIGNALS`, the timing rows into :data:`LOOP_SIGNALS`.
"""

from __future__ import annotations

from typing import Final

import numpy as np
import numpy.typing as npt

from dad_hil.results.metrics import MEASURED_SIGNALS
from firmware_model.physics import TRUTH_SIGNALS

__all__ = [
    "LOOP_SIGNALS",
    "MEASURED",
    "SIM_SIGNALS",
    "TIMING_SIGNALS",
    "as_series",
]

MEASURED: Final = MEASURED_SIGNALS
"""What the controller sees and sends each cycle, in record order."""
TIMING_SIGNALS: Final = (
    "lateness_s",
    "compute_s",
    "feedback_ok",
    "feedback_latency_s",
    "send_s",
    "sync_s",
)
"""What the real-time loop measures of each cycle (see :mod:`dad_hil.loop.controller`)."""
SIM_SIGNALS: Final = (*MEASURED, *TRUTH_SIGNALS)
"""The offline simulator's rows."""
LOOP_SIGNALS: Final = (*MEASURED, *TIMING_SIGNALS)
"""The real-time loop's rows (a superset of the measured ones)."""


def _row(signals: tuple[str, ...], name: str) -> int:
    """The row of ``name`` in ``signals`` (a plain int: numba takes it as a constant)."""
    return signals.index(name)


# Measured rows (the same in both records).
T = _row(MEASURED, "t")
R = _row(MEASURED, "r")
THETA = _row(MEASURED, "theta")
ERROR = _row(MEASURED, "error")
OMEGA_EST = _row(MEASURED, "omega_est")
TAU_D = _row(MEASURED, "tau_d")
TAU1_CMD = _row(MEASURED, "tau1_cmd")
TAU2_CMD = _row(MEASURED, "tau2_cmd")
I1_CMD = _row(MEASURED, "i1_cmd")
I2_CMD = _row(MEASURED, "i2_cmd")
I1_MEAS = _row(MEASURED, "i1_meas")
I2_MEAS = _row(MEASURED, "i2_meas")
LOAD_COUNTS = _row(MEASURED, "load_counts")
MOTOR1_COUNTS = _row(MEASURED, "motor1_counts")
MOTOR2_COUNTS = _row(MEASURED, "motor2_counts")
CLAMPED = _row(MEASURED, "clamped")

# Plant-truth rows of the simulator's record.
TRUE_THETA = _row(SIM_SIGNALS, "true_theta")
TRUE_OMEGA = _row(SIM_SIGNALS, "true_omega")
TRUE_I1 = _row(SIM_SIGNALS, "true_i1")
TRUE_I2 = _row(SIM_SIGNALS, "true_i2")
TRUE_MESH_TAU1 = _row(SIM_SIGNALS, "true_mesh_tau1")
TRUE_MESH_TAU2 = _row(SIM_SIGNALS, "true_mesh_tau2")
TRUE_GAP_OPEN = _row(SIM_SIGNALS, "true_gap_open_fraction")
TRUE_SATURATED = _row(SIM_SIGNALS, "true_saturated_fraction")
TRUE_PEAK_MESH = _row(SIM_SIGNALS, "true_peak_mesh_tau")

# Timing rows of the loop's record.
LATENESS_S = _row(LOOP_SIGNALS, "lateness_s")
COMPUTE_S = _row(LOOP_SIGNALS, "compute_s")
FEEDBACK_OK = _row(LOOP_SIGNALS, "feedback_ok")
FEEDBACK_LATENCY_S = _row(LOOP_SIGNALS, "feedback_latency_s")
SEND_S = _row(LOOP_SIGNALS, "send_s")
SYNC_S = _row(LOOP_SIGNALS, "sync_s")


def as_series(rec: npt.NDArray[np.float64], signals: tuple[str, ...]) -> dict[str, npt.NDArray[np.float64]]:
    """The named ``series`` of a record shaped (len(signals), cycles): name → row (views, no copy)."""
    if rec.shape[0] != len(signals):
        raise ValueError(f"record has {rec.shape[0]} rows, the schema {len(signals)}")
    return {name: rec[i] for i, name in enumerate(signals)}
