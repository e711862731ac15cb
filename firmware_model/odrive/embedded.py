"""The emulated ODrive rig inside the controller's process (``profile: odrive``, ``bus: embedded``).

:class:`EmbeddedOdriveRig` is to :class:`~firmware_model.odrive.rig.OdriveRig` what
:class:`firmware_model.embedded.InlineEmulator` is to the native emulator: it opens its own
python-can virtual bus on ``channel`` and is *serviced* by the controller's link
(:class:`dad_hil.transport.link.ServicedLink`) whenever the controller waits for frames, so it
answers in the controller's thread without a thread of its own competing for the GIL. The
plant truth is recorded at every latch (:meth:`OdriveRig` keys it by the session's latch count),
with the true motor angles (``true_motor1_rad``, ``true_motor2_rad``) beside it. In lockstep
the latch count is the controller's cycle index; in real time :meth:`EmbeddedOdriveRig.truth_at`
keys each row by the cycle that took the latch's estimate (:class:`~firmware_model.odrive.latches.LatchLog`).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import can
import numpy as np

from dad_hil.config import Config
from firmware_model.odrive.rig import OdriveRig

__all__ = ["EmbeddedOdriveRig"]


class EmbeddedOdriveRig:
    """Context manager: the emulated ODrive rig on virtual bus ``channel``, serviced inline."""

    def __init__(self, cfg: Config, channel: str, *, lockstep: bool) -> None:
        self.cfg, self.channel, self.lockstep = cfg, channel, lockstep
        self.rig: OdriveRig | None = None
        self._next_poll = 0.0
        self._closed = False

    def __enter__(self) -> EmbeddedOdriveRig:
        bus = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        try:
            self.rig = OdriveRig(self.cfg, bus, lockstep=self.lockstep)
        except BaseException:
            bus.shutdown()
            raise
        self.rig.poll(time.perf_counter())  # the first heartbeats
        return self

    def __exit__(self, *exc: object) -> None:
        if self.rig is not None and not self._closed:
            self.service()
            self._closed = True  # the rig stays readable (stats, truth) after its bus is closed
            self.rig.bus.shutdown()

    @property
    def emulator(self) -> EmbeddedOdriveRig:
        """Itself (``run_rig`` asks ``emu.emulator`` for :meth:`truth` and :meth:`record_truth`)."""
        return self

    @property
    def stats(self) -> dict[str, Any]:
        """The rig's counters (sessions, ticks, each axis's state, errors and counts)."""
        assert self.rig is not None
        return self.rig.stats()

    def service(self) -> None:
        """Handle every frame waiting on the rig's bus, then its housekeeping when due."""
        rig = self.rig
        if rig is None or self._closed:
            return
        while True:
            msg = rig.bus.recv(0.0)
            if msg is None:
                break
            rig.handle(msg, time.perf_counter())
        now = time.perf_counter()
        if now >= self._next_poll:
            rig.poll(now)
            self._next_poll = now + rig.poll_interval_s

    def record_truth(self) -> None:
        """Record the plant truth at every latch from now on."""
        assert self.rig is not None
        self.rig.plant.record_truth()

    def truth(self) -> tuple[np.ndarray, dict[str, np.ndarray]] | None:
        """(latch index per row, ``true_*`` arrays, the true motor angles too) of the run, or None."""
        truth = self.rig.plant.truth() if self.rig is not None else None
        if truth is None or self.rig is None:
            return None
        ticks, values = truth
        ks, _, motors = self.rig.latches.arrays()
        row = np.minimum(np.searchsorted(ks, ticks), max(len(ks) - 1, 0))
        found = (ks[row] == ticks) if len(ks) else np.zeros(len(ticks), dtype=bool)
        for j in range(2):
            angle = np.full(len(ticks), np.nan)
            angle[found] = motors[row[found], j]
            values[f"true_motor{j + 1}_rad"] = angle
        return ticks, values

    def truth_at(self, stamps: Sequence[float]) -> tuple[np.ndarray, dict[str, np.ndarray]] | None:
        """:meth:`truth` keyed by the controller's cycles: cycle k's row is the plant at the latch
        whose estimate cycle k took, from ``stamps`` (per cycle, that estimate's receive timestamp,
        the controller's own record; it never reads the truth). Real time: the rig's latch count
        and the cycle index differ by the phase between the two clocks, and by every skipped or
        doubled latch."""
        truth = self.truth()
        if truth is None or self.rig is None:
            return None
        ticks, values = truth
        index = {int(t): i for i, t in enumerate(ticks)}
        pairs = [(c, index[k]) for c, k in self.rig.latches.latch_of(stamps).items() if k in index]
        cycles = np.array([c for c, _ in pairs], dtype=np.int64)
        rows = np.array([r for _, r in pairs], dtype=np.int64)
        return cycles, {name: v[rows] for name, v in values.items()}
