"""The emulator's rig physics: one plant state, stepped per SYNC (lockstep) or by the wall clock.

:class:`Plant` owns the physics state (:mod:`firmware_model.physics` layout) of one emulator
session and everything that steps it: whole control periods under the currents the drives
apply (lockstep, and the slots a stalled controller skipped), the real-time catch-up to a
frame's arrival in whole fixed substeps (at most :data:`MAX_CATCHUP_S` at once; a longer stall
of the emulator is skipped and counted, not replayed in one burst), the sensor latch at SYNC,
and the optional plant-truth recording beside it (:class:`~firmware_model.truth.TruthRecorder`).
It knows no bus and no drive firmware: the emulator tells it the applied currents.
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np

from dad_hil.config import Config
from firmware_model import physics
from firmware_model.physics import advance, initial_state, make_params, sample_counts
from firmware_model.truth import TruthRecorder

__all__ = ["MAX_CATCHUP_S", "SUBSTEP_EPS", "Plant"]

MAX_CATCHUP_S: Final = 1.0
"""Real time: the most plant time integrated at once; a longer stall of the emulator process is
skipped (counted in ``physics_skipped_s``) rather than replayed in one burst."""
SUBSTEP_EPS: Final = 1e-6
"""Fraction of a substep forgiven when counting elapsed substeps (float rounding of t/dt)."""


class Plant:
    """The physics of one emulated rig (see the module docstring).

    A single-drive rig (``control.allocation`` not D-AD) is the same physics with motor 2
    disengaged, as in :mod:`dad_hil.sim.offline`. The plant is held at the configured initial
    condition until :meth:`start` (the session's first SYNC).
    """

    def __init__(self, cfg: Config) -> None:
        self.rig = cfg.rig
        self.params = make_params(cfg.rig, engaged=(True, cfg.control.allocation.is_dad))
        self.x = initial_state(cfg.rig)
        """The true state (``physics`` layout)."""
        self.n_sub = cfg.substeps_per_period
        """Substeps per control period."""
        self.running = False
        """Started in this session (its first SYNC was seen)."""
        self.substeps = 0
        """Substeps integrated, all sessions."""
        self.skipped_s = 0.0
        """Real time: plant time skipped because the emulator stalled longer than MAX_CATCHUP_S."""
        self._dt = cfg.rig.substep_s
        self._diag = np.zeros(physics.N_DIAG)
        self._t0 = 0.0  # real time: wall time of the session's first SYNC
        self._done = 0  # real time: substeps integrated (or skipped) since then
        self._truth: TruthRecorder | None = None
        # Load (or compile) the jitted kernels now, not at the first SYNC, where the delay
        # would look like a dead drive to the controller.
        # The truth recorder's mesh torques too: compiled at the first latch, they tripped the
        # drives' 100 ms watchdog on every first run of a fresh install (cold kernel cache).
        physics.warm_up(self.x, self.params)

    def reset(self) -> None:
        """A new session: back to the initial condition, held there until :meth:`start`."""
        self.x[:] = initial_state(self.rig)
        self._diag[:] = 0.0
        self.running = False
        if self._truth is not None:
            self._truth.reset()

    def start(self, now: float) -> None:
        """The session's first SYNC, at wall time ``now``: the plant leaves its initial condition."""
        self.running = True
        self._t0 = now
        self._done = 0

    def advance(self, i1: float, i2: float, n: int) -> None:
        """``n`` substeps under the applied currents ``i1``, ``i2`` (and the truth's bookkeeping)."""
        advance(self.x, self.params, i1, i2, n, self._diag)
        self.substeps += n
        if self._truth is not None:
            self._truth.add(self._diag, n)

    def catch_up(self, now: float, i1: float, i2: float) -> None:
        """Real time: integrate whole substeps up to wall time ``now`` under ``i1``, ``i2``."""
        if not self.running:
            return
        n = math.floor((now - self._t0) / self._dt + SUBSTEP_EPS) - self._done
        if n <= 0:
            return
        limit = max(1, round(MAX_CATCHUP_S / self._dt))
        if n > limit:
            skipped = n - limit
            self.skipped_s += skipped * self._dt
            self._done += skipped
            n = limit
        self.advance(i1, i2, n)
        self._done += n

    def latch(self, k: int) -> tuple[int, int, int, float, float]:
        """The sensors at SYNC ``k`` (session cycle index): load, motor 1, motor 2 counts and the
        two motor currents; the truth row of ``k`` is recorded at the same instant."""
        x = self.x
        load, motor1, motor2 = sample_counts(x, self.params)
        if self._truth is not None:
            self._truth.latch(k, x, self.params)
        return load, motor1, motor2, float(x[physics.X_I1]), float(x[physics.X_I2])

    # --- plant truth ---------------------------------------------------------------------------

    def record_truth(self) -> None:
        """Record the plant truth at every latch from now on (:mod:`firmware_model.truth`)."""
        if self._truth is None:
            self._truth = TruthRecorder()

    def seal_truth(self) -> None:
        """The controller let go: the latest truth row's interval ends here."""
        if self._truth is not None:
            self._truth.seal()

    def truth(self) -> tuple[np.ndarray, dict[str, np.ndarray]] | None:
        """The session's truth (cycle index per SYNC, ``true_*`` arrays), None if not recorded."""
        if self._truth is None:
            return None
        self._truth.close()
        return self._truth.arrays()
