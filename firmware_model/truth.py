"""The plant truth the emulator records at every SYNC latch (for run outputs, never the bus).

For ``dad-hil run`` against the embedded emulator, the emulator records the true plant at every
SYNC latch, keyed by the session's unwrapped SYNC counter (= the controller's cycle index):
``true_theta``, ``true_omega``, ``true_i1``, ``true_i2``, ``true_mesh_tau1``, ``true_mesh_tau2``
are the state *at* the latch (the same sample instant as that cycle's encoder counts),
``true_gap_open_fraction``, ``true_saturated_fraction`` and ``true_peak_mesh_tau`` cover the
interval from that latch to the next SYNC (one period, or Δ periods after a stall), like
:mod:`dad_hil.sim.offline`'s series (the signals: :data:`firmware_model.physics.TRUTH_SIGNALS`).
The arrays are preallocated and grow by doubling, so the per-SYNC cost is a few stores.
"""

from __future__ import annotations

from typing import Final

import numpy as np

from firmware_model import physics
from firmware_model.physics import TRUTH_SIGNALS, mesh_torques

__all__ = ["TRUTH_INITIAL_CAPACITY", "TruthRecorder"]

_TH, _OM, _I1, _I2, _MT1, _MT2, _GAP, _SAT, _PEAK = range(len(TRUTH_SIGNALS))
TRUTH_INITIAL_CAPACITY: Final = 1 << 16
"""SYNCs the truth arrays hold before their first doubling (~65 s at 1 kHz)."""


class TruthRecorder:
    """Per-SYNC plant truth of one session, in preallocated arrays that grow by doubling.

    :meth:`latch` opens the row of a SYNC with the state at its latch; :meth:`add` accumulates
    every physics ``advance`` after it (gap-open and saturated substeps, peak mesh torque) until
    the next latch (or :meth:`close`) turns them into that row's fractions over the interval.
    """

    def __init__(self, capacity: int = TRUTH_INITIAL_CAPACITY) -> None:
        self._k = np.zeros(capacity, dtype=np.int64)
        self._v = np.full((len(TRUTH_SIGNALS), capacity), np.nan)
        self._n = 0
        self._gap = 0.0
        self._sat = 0.0
        self._peak = 0.0
        self._sub = 0
        self._sealed = False

    def __len__(self) -> int:
        return self._n

    def reset(self) -> None:
        """Forget every row (a new session)."""
        self._n = 0
        self._v[:] = np.nan
        self._gap = self._sat = self._peak = 0.0
        self._sub = 0

    def add(self, diag: np.ndarray, n_sub: int) -> None:
        """Account for one ``advance`` of ``n_sub`` substeps whose diagnostics are ``diag``."""
        if n_sub <= 0 or self._sealed:
            return
        self._gap += diag[physics.D_GAP_OPEN_SUBSTEPS]
        self._sat += diag[physics.D_SAT_SUBSTEPS]
        if diag[physics.D_PEAK_MESH] > self._peak:
            self._peak = diag[physics.D_PEAK_MESH]
        self._sub += n_sub

    def close(self) -> None:
        """Turn what :meth:`add` accumulated into the latest row's interval figures."""
        if self._n and self._sub:
            i = self._n - 1
            self._v[_GAP, i] = self._gap / self._sub
            self._v[_SAT, i] = self._sat / self._sub
            self._v[_PEAK, i] = self._peak
        self._gap = self._sat = self._peak = 0.0
        self._sub = 0

    def seal(self) -> None:
        """The controller let go (a drive left ENABLED): close the latest row and take nothing
        more into it, so its interval ends there and not with the rig coasting after the run."""
        self.close()
        self._sealed = True

    def latch(self, k: int, x: np.ndarray, p: np.ndarray) -> None:
        """SYNC ``k`` latches the plant in state ``x`` (physics parameters ``p``)."""
        self.close()
        self._sealed = False
        n = self._n
        if n == len(self._k):
            self._k = np.concatenate([self._k, np.zeros(n, dtype=np.int64)])
            self._v = np.concatenate([self._v, np.full((len(TRUTH_SIGNALS), n), np.nan)], axis=1)
        self._k[n] = k
        col = self._v[:, n]
        col[_TH] = x[physics.X_TL]
        col[_OM] = x[physics.X_WL]
        col[_I1] = x[physics.X_I1]
        col[_I2] = x[physics.X_I2]
        col[_MT1], col[_MT2] = mesh_torques(x, p)
        self._n = n + 1

    def arrays(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """(SYNC index per row, signal name → values), copies of the rows recorded so far."""
        n = self._n
        return self._k[:n].copy(), {name: self._v[i, :n].copy() for i, name in enumerate(TRUTH_SIGNALS)}
