"""The emulated CiA 402 rig inside the controller's process (``profile: cia402``, ``bus: embedded``).

:class:`EmbeddedCia402Rig` is to :class:`~firmware_model.cia402.rig.Cia402Rig` what
:class:`firmware_model.embedded.EmbeddedEmulator` is to the native emulator: it opens its own
python-can virtual bus on ``channel``, builds the rig on it (two CiA 402 slaves and the physics;
canopen's notifier thread answers the master) and records the plant truth at every SYNC latch
(:class:`~firmware_model.truth.TruthRecorder`, keyed by the session's SYNC count = the
controller's cycle index), for ``run_rig`` to merge after the run.

Lockstep: the physics advances one control period per SYNC. Real time (``lockstep=False``): the
physics follows the wall clock and a daemon thread polls the rig every control period
(:meth:`Cia402Rig.run`: the drives' SYNC / RPDO / heartbeat deadlines and their heartbeats on
the wall clock, the physics caught up between SYNCs).
"""

from __future__ import annotations

import threading
from typing import Any, Final

import can
import numpy as np

from dad_hil.config import Config
from firmware_model.cia402.rig import Cia402Rig
from firmware_model.truth import TruthRecorder

__all__ = ["EmbeddedCia402Rig"]

JOIN_TIMEOUT_S: Final = 5.0


class EmbeddedCia402Rig:
    """Context manager: the emulated CiA 402 rig on virtual bus ``channel``."""

    def __init__(self, cfg: Config, channel: str, *, lockstep: bool) -> None:
        self.cfg, self.channel, self.lockstep = cfg, channel, lockstep
        self.rig: Cia402Rig | None = None
        self._truth = TruthRecorder()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> EmbeddedCia402Rig:
        bus = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        rig = Cia402Rig(self.cfg, bus, lockstep=self.lockstep)
        rig.truth = self._truth
        self.rig = rig
        if not self.lockstep:
            self._thread = threading.Thread(
                target=rig.run, args=(self._stop,), name="cia402-rig-poll", daemon=True
            )
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(JOIN_TIMEOUT_S)
        if self.rig is not None:
            self.rig.close()

    @property
    def emulator(self) -> EmbeddedCia402Rig:
        """Itself (``run_rig`` asks ``emu.emulator`` for :meth:`truth` and :meth:`record_truth`)."""
        return self

    @property
    def stats(self) -> dict[str, Any]:
        """The rig's counters (SYNCs, sessions, each slave's states and counts)."""
        assert self.rig is not None
        return self.rig.stats()

    def record_truth(self) -> None:
        """Always on here (the recorder exists from the start)."""

    def truth(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """(SYNC index per row, ``true_*`` arrays) of the run."""
        self._truth.close()
        return self._truth.arrays()
