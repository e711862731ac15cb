"""The emulated rig behind CANopen: two CiA 402 slave drives and the rig physics on one bus.

:class:`Cia402Rig` holds one :class:`firmware_model.physics.Rig`, one ``canopen.Network`` on the
python-can bus it is given, and one :class:`~firmware_model.cia402.slave.Cia402Slave` per drive
(``cfg.drives[0]`` drives motor 1, ``cfg.drives[1]`` motor 2). It runs in *lockstep*: the physics
advances exactly one control period (``cfg.control.period_s``) per SYNC received, and the drives'
clock is ``SYNC count x period``, so a run is the same on every machine whatever the bus timing.

On each SYNC (COB-ID 0x080), in this order:

1. each drive's cycle (:meth:`Cia402Slave.on_sync`): a fault reaction completes, expired
   heartbeat / SYNC / RPDO deadlines act per 0x6007, the RPDOs received since the previous SYNC
   are applied (controlword, mode, target torque), and the target torque is latched and becomes
   the drive's motor current (torque / K_t, clamped to the current limit);
2. the sensors are latched from the physics state at this instant: own motor encoder -> 0x6064,
   load encoder -> 0x60E4:1 (both drives report it), motor current -> 0x6077;
3. the TPDOs due are sent (NMT OPERATIONAL only);
4. the physics advances one period under the two currents of step 1.

So a controlword sent after SYNC k shows in the statusword of the TPDO at SYNC k+1, and a target
torque sent after SYNC k acts on the plant from SYNC k+1 on -- one cycle, as in
:mod:`firmware_model.emulator`. The physics stays at its initial condition until the first SYNC.

Lockstep time stands still without SYNCs, so a SYNC loss can only be seen by a caller with a
clock of its own: :meth:`Cia402Rig.poll` checks the deadlines at a time it is given.
"""

from __future__ import annotations

import threading
from types import TracebackType

import can
import canopen
import numpy as np

from dad_hil.config import Config
from firmware_model.cia402 import objects as obj
from firmware_model.cia402.slave import Cia402Slave
from firmware_model.physics import X_I1, X_I2, Rig, advance, sample_counts

__all__ = ["NOTIFIER_CYCLE_S", "Cia402Rig"]

NOTIFIER_CYCLE_S = 0.05
"""canopen's default is 1 s, which makes every close() take a second."""


class Cia402Rig:
    """Two emulated CiA 402 drives and the rig physics, in lockstep with the master's SYNC.

    The rig takes ownership of ``bus``: :meth:`close` (or leaving a ``with`` block) shuts it down.
    """

    def __init__(self, cfg: Config, bus: can.BusABC, *, engaged: tuple[bool, bool] = (True, True)) -> None:
        try:
            self._build(cfg, bus, engaged)
        except BaseException:
            bus.shutdown()  # ours from the first line, as promised
            raise

    def _build(self, cfg: Config, bus: can.BusABC, engaged: tuple[bool, bool]) -> None:
        if len(cfg.drives) != 2:
            raise ValueError(f"the rig has two drives, the config names {len(cfg.drives)}")
        self.cfg: Config = cfg
        self.period_s: float = cfg.control.period_s
        self.rig: Rig = Rig.from_config(cfg.rig, self.period_s, engaged=engaged)
        _warm_up(self.rig)
        self.lock: threading.RLock = threading.RLock()
        self._synced = threading.Condition(self.lock)
        self._syncs = 0
        self.network: canopen.Network = canopen.Network(bus)
        # The notifier's receive timeout, which is also how long disconnect() may wait for it.
        self.network.NOTIFIER_CYCLE = NOTIFIER_CYCLE_S
        self.slaves: tuple[Cia402Slave, Cia402Slave] = (
            Cia402Slave.from_config(cfg, cfg.drives[0], clock=self.now, lock=self.lock),
            Cia402Slave.from_config(cfg, cfg.drives[1], clock=self.now, lock=self.lock),
        )
        for s in self.slaves:
            s.attach(self.network)
        self.network.subscribe(obj.SYNC_COB_ID, self._on_sync)
        self.network.connect()
        try:
            for s in self.slaves:
                s.boot()
        except BaseException:
            for s in self.slaves:
                s.close()
            if self.network.notifier is not None:
                self.network.notifier.stop()
            raise

    @property
    def syncs(self) -> int:
        """SYNCs handled so far (= control periods the physics has advanced)."""
        with self.lock:
            return self._syncs

    def now(self) -> float:
        """The drives' clock: the time of the latest SYNC, ``(SYNC count) x period``."""
        return self._syncs * self.period_s

    def wait_for_syncs(self, count: int, timeout: float = 5.0) -> bool:
        """Block until ``count`` SYNCs have been handled; False on timeout."""
        with self._synced:
            return self._synced.wait_for(lambda: self._syncs >= count, timeout)

    def poll(self, now: float) -> None:
        """Check the drives' deadlines at ``now`` between SYNCs (how a SYNC loss is seen)."""
        with self.lock:
            for s in self.slaves:
                s.check(now)

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self.lock:
            now = self.now()
            i1, i2 = (s.on_sync(now) for s in self.slaves)
            load, m1, m2 = self.rig.counts()
            x = self.rig.state
            for s, m, i in zip(self.slaves, (m1, m2), (x[X_I1], x[X_I2]), strict=True):
                s.latch(position=m, load_position=load, current_a=float(i))
        for s in self.slaves:
            s.send_tpdos()
        with self._synced:
            self.rig.step(i1, i2)
            self._syncs += 1
            self._synced.notify_all()

    def close(self) -> None:
        """Stop the heartbeats, disconnect the network and shut the bus down."""
        for s in self.slaves:
            s.close()
        self.network.disconnect()

    def __enter__(self) -> Cia402Rig:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def _warm_up(rig: Rig) -> None:
    """Compile (or load from cache) the jitted kernels now, not inside the first SYNC."""
    scratch = rig.state.copy()
    advance(scratch, rig.params, 0.0, 0.0, 0, np.zeros_like(rig.diag))
    sample_counts(scratch, rig.params)
