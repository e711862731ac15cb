"""The emulated CiA 402 rig inside the controller's process (``profile: cia402``, ``bus: embedded``).

:class:`EmbeddedCia402Rig` is to :class:`~firmware_model.cia402.rig.Cia402Rig` what
:class:`firmware_model.embedded.EmbeddedEmulator` is to the native emulator: it opens its own
python-can virtual bus on ``channel``, builds the rig on it (two CiA 402 slaves and the physics;
canopen's notifier thread answers the master) and records the plant truth at every SYNC latch
(:class:`~firmware_model.truth.TruthRecorder`, keyed by the session's SYNC count = the
controller's cycle index), for ``run_rig`` to merge after the run.

Lockstep: the physics advances one control period per SYNC, and the controller's link calls
:meth:`EmbeddedCia402Rig.service` while it waits for frames (a
:class:`~dad_hil.transport.link.ServicedLink`): it returns once canopen's thread has handled
every frame the controller sent, so a TPDO that did not come by then is lost (an injected
fault) -- the cycle need not wait out a timeout, and the rig's wall-clock watchdog never sees a
master that is only waiting. Real time (``lockstep=False``): the
physics follows the wall clock and a daemon thread polls the rig every control period
(:meth:`Cia402Rig.run`: the drives' SYNC / RPDO / heartbeat deadlines and their heartbeats on
the wall clock, the physics caught up between SYNCs).
"""

from __future__ import annotations

import queue
import threading
from typing import Any, Final

import can
import numpy as np
from can.interfaces.virtual import VirtualBus

from dad_hil.config import Config
from firmware_model.cia402.rig import Cia402Rig
from firmware_model.truth import TruthRecorder

__all__ = ["EmbeddedCia402Rig"]

JOIN_TIMEOUT_S: Final = 5.0
SERVICE_TIMEOUT_S: Final = 1.0
"""The longest :meth:`EmbeddedCia402Rig.service` waits for canopen's thread (a stuck rig: the
controller's own timeout then rules)."""


class _Handled(can.Listener):
    """The notifier's last listener: marks each received frame handled on the bus's queue."""

    def __init__(self, received: queue.Queue[can.Message]) -> None:
        self.received = received

    def on_message_received(self, msg: can.Message) -> None:
        """Every listener before this one (canopen's dispatch) has handled ``msg``."""
        self.received.task_done()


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
        assert isinstance(bus, VirtualBus)
        self._received: queue.Queue[can.Message] = bus.queue  # the frames the rig is sent, in order
        assert rig.network.notifier is not None
        rig.network.notifier.add_listener(_Handled(self._received))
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

    def service(self) -> None:
        """Return once every frame sent to the rig so far has been handled (at most
        :data:`SERVICE_TIMEOUT_S`): its answers are on the controller's bus by then."""
        q = self._received
        with q.all_tasks_done:
            q.all_tasks_done.wait_for(lambda: q.unfinished_tasks == 0, SERVICE_TIMEOUT_S)

    def record_truth(self) -> None:
        """Always on here (the recorder exists from the start)."""

    def truth(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """(SYNC index per row, ``true_*`` arrays) of the run."""
        self._truth.close()
        return self._truth.arrays()
