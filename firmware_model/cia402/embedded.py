"""The emulated CiA 402 rig inside the controller's process (``profile: cia402``, ``bus: embedded``).

:class:`EmbeddedCia402Rig` is to :class:`~firmware_model.cia402.rig.Cia402Rig` what
:class:`firmware_model.embedded.EmbeddedEmulator` is to the native emulator: it opens its own
python-can virtual bus on ``channel``, builds the rig on it (two CiA 402 slaves and the physics;
canopen's notifier thread answers the master) and records the plant truth at every SYNC latch
(:class:`~firmware_model.truth.TruthRecorder`, keyed by the SYNC count = the controller's
cycle index), for ``run_rig`` to merge after the run.

Lockstep only: the rig's physics advances one control period per SYNC, whatever the wall clock
says, so a real-time run against it would not be a real-time plant (a late SYNC would not cost
the plant any time). What real time would need: a wall-clock physics stepper like
:mod:`firmware_model.plant`'s behind the slaves, and the drives' deadlines polled on the clock.
"""

from __future__ import annotations

from typing import Any

import can
import numpy as np

from dad_hil.config import Config
from firmware_model.cia402.rig import Cia402Rig
from firmware_model.physics import Rig
from firmware_model.truth import TruthRecorder

__all__ = ["EmbeddedCia402Rig"]


class _TruthRig:
    """The rig's physics, recording the truth at each latch (``counts``) and each ``step``."""

    def __init__(self, rig: Rig, owner: Cia402Rig, truth: TruthRecorder) -> None:
        self._rig, self._owner, self._truth = rig, owner, truth

    def __getattr__(self, name: str) -> Any:
        return getattr(self._rig, name)

    def counts(self) -> tuple[int, int, int]:
        """The encoder counts of this SYNC's latch; the truth row of SYNC k opens here."""
        self._truth.latch(self._owner.syncs, self._rig.state, self._rig.params)
        return self._rig.counts()

    def step(self, i1: float, i2: float) -> None:
        """One period under the two currents; its diagnostics go into the latest truth row."""
        self._rig.step(i1, i2)
        self._truth.add(self._rig.diag, self._rig.substeps)


class _Stats:
    """What the harness reports as the emulator's counters."""

    def __init__(self, rig: Cia402Rig) -> None:
        self._rig = rig

    def as_dict(self) -> dict[str, Any]:
        """SYNCs handled and each slave's counters."""
        out: dict[str, Any] = {"syncs": self._rig.syncs}
        for s in self._rig.slaves:
            out[s.name] = vars(s.counters).copy()
        return out


class EmbeddedCia402Rig:
    """Context manager: the emulated CiA 402 rig on virtual bus ``channel`` (lockstep only)."""

    def __init__(self, cfg: Config, channel: str, *, lockstep: bool) -> None:
        if not lockstep:
            raise ValueError("the emulated CiA 402 rig runs in lockstep only")
        self.cfg, self.channel = cfg, channel
        self.rig: Cia402Rig | None = None
        self._truth = TruthRecorder()

    def __enter__(self) -> EmbeddedCia402Rig:
        rig = Cia402Rig(
            self.cfg, can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        )
        rig.rig = _TruthRig(rig.rig, rig, self._truth)  # type: ignore[assignment]
        self.rig = rig
        return self

    def __exit__(self, *exc: object) -> None:
        if self.rig is not None:
            self.rig.close()

    @property
    def emulator(self) -> EmbeddedCia402Rig:
        """Itself (``run_rig`` asks ``emu.emulator`` for :meth:`truth` and :meth:`record_truth`)."""
        return self

    @property
    def stats(self) -> dict[str, Any]:
        """The rig's counters (SYNCs, each slave's RPDO / TPDO counts)."""
        assert self.rig is not None
        return _Stats(self.rig).as_dict()

    def record_truth(self) -> None:
        """Always on here (the recorder exists from the start)."""

    def truth(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """(SYNC index per row, ``true_*`` arrays) of the run."""
        self._truth.close()
        return self._truth.arrays()
