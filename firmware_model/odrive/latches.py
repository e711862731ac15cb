"""When each latch of the emulated ODrive rig went out, and the true motor angles it latched.

ODrive has no SYNC: in real time the rig latches its sensors and sends the estimates on its own
clock, so its latch count is the controller's cycle index only up to the phase between the two
clocks (docs/design.md §13). :class:`LatchLog` records, per latch of a session, the wall time
(``time.time()``, the clock python-can's virtual bus stamps frames with) just before the latch's
estimates were sent, and the true motor angles at that instant. After the run the controller
hands over the receive timestamp of the estimate each of its cycles took (it never reads the
truth), and :meth:`LatchLog.latch_of` names the latch it came from: the latest latch sent at or
before that timestamp, as a frame is stamped when it is sent, after its latch was recorded and
before the next one is.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from firmware_model.physics import X_TM1, X_TM2

__all__ = ["LatchLog"]


class LatchLog:
    """Per latch of the session: its index, send time and true motor angles (rad, at the motors)."""

    def __init__(self) -> None:
        self._k: list[int] = []
        self._stamp: list[float] = []
        self._motors: list[tuple[float, float]] = []

    def record(self, k: int, x: np.ndarray) -> None:
        """Latch ``k`` of plant state ``x``, about to be sent now (latch 0: a new session)."""
        if k == 0:
            self._k.clear()
            self._stamp.clear()
            self._motors.clear()
        self._k.append(k)
        self._stamp.append(time.time())
        self._motors.append((float(x[X_TM1]), float(x[X_TM2])))

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(latch index, send time, true motor angles (n, 2)) per latch recorded."""
        motors = np.array(self._motors, dtype=np.float64).reshape(-1, 2)
        return np.array(self._k, dtype=np.int64), np.array(self._stamp), motors

    def latch_of(self, stamps: Sequence[float]) -> dict[int, int]:
        """Controller cycle → the latch whose estimate it took, from each cycle's receive timestamp
        of that estimate (``stamps[cycle]``; NaN: no such cycle); a cycle stamped before the first
        latch is left out."""
        ks, sent, _ = self.arrays()
        at = np.asarray(stamps, dtype=np.float64)
        cycles = np.flatnonzero(~np.isnan(at))
        row = np.searchsorted(sent, at[cycles], side="right") - 1
        return {int(c): int(ks[r]) for c, r in zip(cycles, row, strict=True) if r >= 0}
