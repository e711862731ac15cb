"""The controller check of a recorded run (``dad-hil replay LOG --controller``): the log through the law.

:func:`check_controller` turns a recorded run into a regression test of the controller: it
rebuilds the cycles the run saw (:func:`dad_hil.logs.analysis.reconstruct`, through
:mod:`dad_hil.logs.decode`), feeds the recorded feedback to a fresh controller state through the
same jitted :func:`~dad_hil.control.law.control_step`, and compares every SETPOINT frame of the
log with what the law computes now. The first difference and the first beyond the tolerance
(one LSB by default) are reported with cycle, time, drive, recorded and computed current. No bus
is involved; re-sending a log on one is :mod:`dad_hil.logs.replay`.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from dad_hil.config import Config
from dad_hil.control.allocations import Allocation, resolve_allocation
from dad_hil.control.law import (
    N_OUT,
    O_I1,
    O_I2,
    control_step,
    make_controller_params,
    new_controller_state,
)
from dad_hil.control.reference import make_reference_params
from dad_hil.errors import LogError
from dad_hil.jit import njit
from dad_hil.logs.analysis import reconstruct
from dad_hil.logs.cycles import BOTH_DRIVES
from dad_hil.wire.layout import SignalLayout

__all__ = ["DEFAULT_TOLERANCE_LSB", "ControllerCheck", "Divergence", "check_controller"]

DEFAULT_TOLERANCE_LSB: Final = 1


@dataclass(frozen=True)
class Divergence:
    """One SETPOINT frame where the law now computes something else than the log holds."""

    cycle: int
    """The run's cycle index k (from the SYNC counter)."""
    time_s: float
    """t = k·period, the time the law saw."""
    drive: str
    expected_a: float
    """The recorded setpoint."""
    got_a: float
    """What the control law computes from the recorded feedback."""
    diff_lsb: int


@dataclass
class ControllerCheck:
    """Result of :func:`check_controller` (JSON-able through :meth:`as_dict`)."""

    path: str
    cycles: int
    setpoints_compared: int
    equal: int
    within_tolerance: int
    tolerance_lsb: int
    max_abs_diff_lsb: int
    first_difference: Divergence | None
    first_divergence: Divergence | None
    """First setpoint more than ``tolerance_lsb`` away (the one that fails the check)."""
    error: str | None = None
    """The log's damage, when it was cut short (the cycles before it were checked)."""

    @property
    def passed(self) -> bool:
        """No setpoint beyond the tolerance and the whole log was read."""
        return self.first_divergence is None and self.error is None

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["passed"] = self.passed
        return d


@njit(cache=True)
def _rerun(
    c: NDArray[np.float64],
    s: NDArray[np.float64],
    q: NDArray[np.float64],
    period: float,
    k: NDArray[np.int64],
    fb_mask: NDArray[np.int8],
    load_counts: NDArray[np.int64],
    motor_counts: NDArray[np.int64],
    got: NDArray[np.float64],
) -> None:
    """The real-time loop's law calls: only on cycles with feedback from both drives; else hold."""
    out = np.zeros(N_OUT)
    u0 = 0.0
    u1 = 0.0
    for i in range(len(k)):
        if fb_mask[i] == BOTH_DRIVES:
            control_step(
                c,
                s,
                q,
                float(k[i]),
                float(load_counts[i]),
                float(motor_counts[i, 0]),
                float(motor_counts[i, 1]),
                out,
            )
            u0 = out[O_I1]
            u1 = out[O_I2]
        got[i, 0] = u0
        got[i, 1] = u1


def check_controller(
    path: str | os.PathLike[str],
    cfg: Config,
    *,
    allocation: Allocation | str | None = None,
    tolerance_lsb: int = DEFAULT_TOLERANCE_LSB,
    progress: Callable[[float], None] | None = None,
) -> ControllerCheck:
    """Re-run the control law on a log's recorded feedback and compare with its recorded setpoints.

    ``cfg`` must be the config of the recorded run (gains, reference, rig model, period, node ids).
    Raises :class:`~dad_hil.errors.LogError` when the log cannot be used at all.
    """
    p = os.fspath(path)
    rec = reconstruct(p, cfg, progress=progress)
    rows, builder = rec.rows, rec.builder
    if len(rows) == 0:
        why = f" before the damage ({rec.error})" if rec.error is not None else ""
        raise LogError(f"{p}: no complete control cycle (SYNC answered by a SETPOINT) to check{why}")
    proto = rec.decoder.proto
    alloc = resolve_allocation(allocation, cfg.control.allocation)
    c = make_controller_params(cfg, proto.current_lsb_a, allocation=alloc)
    q = make_reference_params(cfg.control.reference)
    period = cfg.control.period_s
    got = np.zeros((len(rows), 2))
    _rerun(c, new_controller_state(), q, period, rows.k, rows.fb_mask, rows.load0, rows.motor, got)
    sigs = builder.setpoint_signals  # per drive (a CiA 402 drive's per mille is its own)
    got_raw = np.stack([_raw(sigs[j], got[:, j]) for j in range(2)], axis=1)
    present = np.stack([(rows.sp_mask & 1) != 0, (rows.sp_mask & 2) != 0], axis=1)
    diff = np.where(present, got_raw - rows.setpoint_raw, 0)
    names = [d.name for d in cfg.drives]

    def divergence(flat: int) -> Divergence:
        i, j = divmod(flat, 2)
        return Divergence(
            cycle=int(rows.k[i]),
            time_s=float(rows.k[i] * period),
            drive=names[j],
            expected_a=float(sigs[j].physical(rows.setpoint_raw[i : i + 1, j])[0]),
            got_a=float(sigs[j].physical(got_raw[i : i + 1, j])[0]),
            diff_lsb=int(diff[i, j]),
        )

    flat_diff = np.abs(diff).reshape(-1)
    differs = np.flatnonzero(flat_diff)
    beyond = np.flatnonzero(flat_diff > tolerance_lsb)
    compared = int(np.count_nonzero(present))
    return ControllerCheck(
        path=p,
        cycles=len(rows),
        setpoints_compared=compared,
        equal=compared - len(differs),
        within_tolerance=compared - len(beyond),
        tolerance_lsb=tolerance_lsb,
        max_abs_diff_lsb=int(flat_diff.max()) if len(flat_diff) else 0,
        first_difference=divergence(int(differs[0])) if len(differs) else None,
        first_divergence=divergence(int(beyond[0])) if len(beyond) else None,
        error=str(rec.error) if rec.error is not None else None,
    )


def _raw(sig: SignalLayout, current_a: NDArray[np.float64]) -> NDArray[np.int64]:
    """The raw setpoint the controller would send for ``current_a``: the signal's own rule when it
    has one (an ODrive float32 torque: its bit pattern, so a difference counts float32 steps)."""
    raw_of = getattr(sig, "raw_of", None)
    if raw_of is not None:
        return np.asarray(raw_of(current_a), np.int64)
    return np.rint((current_a - sig.offset) / sig.scale).astype(np.int64)
