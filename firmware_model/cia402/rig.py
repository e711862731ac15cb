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
4. with a CiA 406 load encoder (``load_encoder.profile: cia406``, :mod:`firmware_model.cia406`
   on the rig's network), its heartbeat when due and its TPDO1 (0x6004, latched at the same
   instant as the drives' sensors), after the drives' TPDOs;
5. the physics advances one period under the two currents of step 1.

So a controlword sent after SYNC k shows in the statusword of the TPDO at SYNC k+1, and a target
torque sent after SYNC k acts on the plant from SYNC k+1 on -- one cycle, as in
:mod:`firmware_model.emulator`. The physics stays at its initial condition until the first SYNC.

Lockstep time stands still without SYNCs, so a SYNC loss can only be seen by a caller with a
clock of its own: :meth:`Cia402Rig.poll` checks the deadlines at a time it is given (by default
:meth:`Cia402Rig.wall_time`: the lockstep clock, run on by the wall once no SYNC came for
``firmware.watchdog_s``, so a master that died is noticed).

Real time (``lockstep=False``): the drives' clock is the wall clock, the physics is integrated
in whole substeps up to each SYNC and each poll under the currents the drives apply (as
:mod:`firmware_model.plant` does for the native emulator), and :meth:`Cia402Rig.run` polls.

Heartbeats: each drive's 0x1017 producer beats on the rig's clock (at every SYNC and poll when
due; the SYNC count in lockstep), never from a timer thread. Sessions: an NMT start while no
drive was OPERATIONAL is a new master -- the plant goes back to its initial condition, as the
native emulator's sessions do.
"""

from __future__ import annotations

import functools
import math
import threading
import time
from collections.abc import Callable
from types import TracebackType
from typing import Any, Final

import can
import canopen
import numpy as np

from dad_hil.config import Config
from firmware_model.cia402 import objects as obj
from firmware_model.cia402.faults import Cia402Faults
from firmware_model.cia402.slave import Cia402Slave
from firmware_model.cia406 import Cia406Encoder
from firmware_model.drive_pair import LOCKSTEP_WALL_WATCHDOG_MIN_S
from firmware_model.physics import (
    X_I1,
    X_I2,
    X_TL,
    Rig,
    advance,
    initial_state,
    mesh_torques,
    sample_counts,
)
from firmware_model.plant import MAX_CATCHUP_S, SUBSTEP_EPS
from firmware_model.truth import TruthRecorder

__all__ = ["LOCKSTEP_POLL_S", "NOTIFIER_CYCLE_S", "Cia402Rig"]

NOTIFIER_CYCLE_S: Final = 0.05
"""canopen's default is 1 s, which makes every close() take a second."""
LOCKSTEP_POLL_S: Final = 0.05
"""How often :meth:`Cia402Rig.run` polls in lockstep."""
REALTIME_POLL_S: Final = 0.01
"""How often it polls in real time. SYNCs do the work while they come (deadlines, heartbeats,
the physics up to the SYNC); the poll is for when they stop, and a faster one would take the
GIL from the SYNC handler whose TPDOs the master awaits within 0.8 of a period."""
_NMT_START: Final = 0x01
Currents = tuple[float, float]


class Cia402Rig:
    """Two emulated CiA 402 drives and the rig physics behind the master's SYNC.

    ``lockstep=True`` (the default): one control period per SYNC, the drives' clock is the SYNC
    count. ``lockstep=False``: the physics follows ``clock`` (wall seconds), as the native
    real-time emulator's does, and the drives' deadlines and heartbeats run on it too (someone
    must call :meth:`poll` between SYNCs: :meth:`run` does). ``engaged`` (default: motor 2 only
    with a D-AD allocation, as :class:`firmware_model.plant.Plant` and the simulator) says which
    meshes are engaged. The rig takes ownership of ``bus``:
    :meth:`close` (or leaving a ``with`` block) shuts it down.
    """

    def __init__(
        self,
        cfg: Config,
        bus: can.BusABC,
        *,
        engaged: tuple[bool, bool] | None = None,
        lockstep: bool = True,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        try:  # by default, as the native plant and the simulator: "single" disengages motor 2
            self._build(cfg, bus, engaged or (True, cfg.control.allocation.is_dad), lockstep, clock)
        except BaseException:
            bus.shutdown()  # ours from the first line, as promised
            raise

    def _build(
        self,
        cfg: Config,
        bus: can.BusABC,
        engaged: tuple[bool, bool],
        lockstep: bool,
        clock: Callable[[], float],
    ) -> None:
        if len(cfg.drives) != 2:
            raise ValueError(f"the rig has two drives, the config names {len(cfg.drives)}")
        self.cfg: Config = cfg
        self.lockstep: bool = lockstep
        self.clock: Callable[[], float] = clock
        self.period_s: float = cfg.control.period_s
        self.rig: Rig = Rig.from_config(cfg.rig, self.period_s, engaged=engaged)
        _warm_up(self.rig)
        self.truth: TruthRecorder | None = None
        """Set it (before the first SYNC) to record the plant truth at every latch."""
        self.sessions: int = 0
        """Controller sessions: NMT start of a drive while none was OPERATIONAL (plant reset)."""
        self.lock: threading.RLock = threading.RLock()
        self._synced = threading.Condition(self.lock)
        self._syncs = 0
        self._session_syncs = 0
        self._epoch = clock()
        self._last_sync_wall = self._epoch
        self._ran_on = 0.0  # lockstep: the time the clock ran on by the wall while no SYNC came
        self._started: float | None = None  # real time: rig time of the session's first SYNC
        self._done = 0  # real time: substeps integrated (or skipped) since then
        self._operational = False
        self.network: _Network = _Network(bus)
        # The notifier's receive timeout, which is also how long disconnect() may wait for it.
        self.network.NOTIFIER_CYCLE = NOTIFIER_CYCLE_S
        # Real time: a shared VM stalls a Python process for 30-70 ms at times, so the SYNC
        # deadline is at least the native drive's watchdog (lockstep: exactly 1.5 x 0x1006).
        floor = 0.0 if lockstep else cfg.firmware.watchdog_s
        self.slaves: tuple[Cia402Slave, Cia402Slave] = tuple(  # type: ignore[assignment]
            Cia402Slave.from_config(cfg, d, clock=self.now, lock=self.lock, sync_timeout_floor_s=floor)
            for d in cfg.drives
        )
        for s in self.slaves:
            s.attach(self.network)
        self.faults: Cia402Faults | None = _faults(self, cfg)
        enc = Cia406Encoder(cfg, bus, self.network) if cfg.load_encoder.present else None
        self.encoder: Cia406Encoder | None = enc
        """The CiA 406 load encoder, when the config has one (its SDO server on the rig's network)."""
        self.network.subscribe(obj.NMT_COB_ID, self._on_nmt)  # after the slaves' own handlers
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
        """SYNCs handled so far (lockstep: = control periods the physics has advanced)."""
        with self.lock:
            return self._syncs

    def now(self) -> float:
        """The drives' clock: lockstep, the latest SYNC's time ``(SYNC count) x period``; real
        time, ``clock()`` seconds since the rig was made."""
        if self.lockstep:
            return self._syncs * self.period_s + self._ran_on
        return self.clock() - self._epoch

    def wait_for_syncs(self, count: int, timeout: float = 5.0) -> bool:
        """Block until ``count`` SYNCs have been handled; False on timeout."""
        with self._synced:
            return self._synced.wait_for(lambda: self._syncs >= count, timeout)

    def poll(self, now: float | None = None) -> None:
        """Between SYNCs: the drives' deadlines and heartbeats at ``now`` (default: :meth:`wall_time`),
        and in real time the physics up to it. This is how a SYNC loss is seen."""
        with self.lock:
            t = self.wall_time() if now is None else now
            self._catch_up(t)
            for s in self.slaves:
                s.check(t)
        for s in self.slaves:
            s.counters.heartbeats += s.node.produce_heartbeat(t)
        if self.encoder is not None:
            self.encoder.poll(t)

    def wall_time(self) -> float:
        """The drives' clock as the wall sees it. Real time: :meth:`now`. Lockstep: the SYNC
        count's time, run on by the wall clock once no SYNC came for ``firmware.watchdog_s``
        (at least ``LOCKSTEP_WALL_WATCHDOG_MIN_S``, as the native lockstep drives' wall-clock
        watchdog: a lockstep master may be slow, never silent), so deadlines and heartbeats
        still act when the master is gone (killed, unplugged)."""
        if not self.lockstep:
            return self.now()
        grace = max(self.cfg.firmware.watchdog_s, LOCKSTEP_WALL_WATCHDOG_MIN_S)
        with self.lock:
            silent = self.clock() - self._last_sync_wall
            return self.now() + max(0.0, silent - grace)

    def run(self, stop: threading.Event, duration_s: float | None = None) -> None:
        """Poll until ``stop`` is set or ``duration_s`` wall seconds pass (canopen's notifier
        thread answers the frames meanwhile): every 50 ms in lockstep, 10 ms in real time."""
        interval = LOCKSTEP_POLL_S if self.lockstep else REALTIME_POLL_S
        end = math.inf if duration_s is None else self.clock() + duration_s
        while not stop.is_set() and self.clock() < end:
            self.poll()
            stop.wait(min(interval, max(0.0, end - self.clock())))

    def stats(self) -> dict[str, Any]:
        """SYNCs, sessions, faults injected; each slave's counters, states, error code and current."""
        with self.lock:
            out: dict[str, Any] = {"lockstep": self.lockstep, "syncs": self._syncs, "sessions": self.sessions}
            for s in self.slaves:
                out[s.name] = {
                    "node_id": s.node_id,
                    "nmt_state": s.nmt_state,
                    "state": s.drive.state.value,
                    "error_code": s.drive.error_code,
                    "applied_current_a": s.drive.current_a,
                    **vars(s.counters),
                }
            out["faults_injected"] = 0 if self.faults is None else self.faults.injected
            if self.encoder is not None:
                out["load_encoder"] = self.encoder.report()
            return out

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self.lock:
            if self.encoder is not None:
                self.encoder.nmt(data, self.now())
            before, self._operational = (
                self._operational,
                any(s.nmt_state == "OPERATIONAL" for s in self.slaves),
            )
            self.network.muted &= self._operational  # a stall ends with its session: SDO answers again
            if len(data) >= 1 and data[0] == _NMT_START and not before and self._operational:
                self._new_session()

    def _new_session(self) -> None:
        """A master takes the rig: the plant back to its initial condition until the next SYNC."""
        self.sessions += 1
        self.rig.state[:] = initial_state(self.cfg.rig)
        self.rig.diag[:] = 0.0
        self._session_syncs = 0
        self._started = None
        for part in (self.truth, self.faults):
            if part is not None:
                part.reset()

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self.lock:
            if self.lockstep:
                # Keep the drives' clock monotonic: a silence longer than the grace (the start-up
                # wait for a master in another process, a master that came back) ran the clock on
                # by the wall (:meth:`wall_time`), and the heartbeats were scheduled on it.
                silent = self.clock() - self._last_sync_wall
                self._ran_on += max(
                    0.0, silent - max(self.cfg.firmware.watchdog_s, LOCKSTEP_WALL_WATCHDOG_MIN_S)
                )
            now = self.now()
            self._last_sync_wall = self.clock()
            k = self._session_syncs
            self._catch_up(now)
            if self._started is None:
                self._started, self._done = now, 0
            if (faults := self.faults) is not None:  # reboots, sags, stalls, babble first
                self.network.muted = faults.begin(k)
            i1, i2 = (s.on_sync(now) for s in self.slaves)
            if self.truth is not None:
                self.truth.latch(k, self.rig.state, self.rig.params)
            i1, i2, load_rad = _latch(self.rig, self.slaves, faults, k, (i1, i2))
        for i, s in enumerate(self.slaves):
            # The beat first: a master collecting this SYNC's TPDOs has read it by the last one
            # (so in lockstep it sees the beat in this very cycle, deterministically).
            s.counters.heartbeats += s.node.produce_heartbeat(now)
            s.send_tpdos(None if faults is None else functools.partial(faults.tpdos, k, i))
        if self.encoder is not None:  # last: its TPDO completes drive 1's feedback
            self.encoder.poll(now)
            self.encoder.sync(load_rad)
        with self._synced:
            if self.lockstep:
                self._advance(i1, i2, self.rig.substeps)
            self._syncs += 1
            self._session_syncs += 1
            self._synced.notify_all()

    def _advance(self, i1: float, i2: float, n: int) -> None:
        advance(self.rig.state, self.rig.params, i1, i2, n, self.rig.diag)
        if self.truth is not None:
            self.truth.add(self.rig.diag, n)

    def _catch_up(self, now: float) -> None:
        """Real time: whole substeps up to ``now`` under the currents the drives apply now."""
        if self.lockstep or self._started is None:
            return
        dt = self.cfg.rig.substep_s
        n = math.floor((now - self._started) / dt + SUBSTEP_EPS) - self._done
        if n <= 0:
            return
        limit = max(1, round(MAX_CATCHUP_S / dt))
        if n > limit:  # the emulator itself stalled: skip, do not replay it in one burst
            self._done += n - limit
            n = limit
        self._advance(self.slaves[0].drive.current_a, self.slaves[1].drive.current_a, n)
        self._done += n

    def close(self) -> None:
        """Stop the drives, disconnect the network and shut the bus down."""
        for s in self.slaves:
            s.close()
        self.network.disconnect()

    def __enter__(self) -> Cia402Rig:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class _Network(canopen.Network):
    """The rig's CANopen network with the faults' two hooks on the wire: ``muted`` (a stall:
    the rig sends nothing) and ``deliveries`` (how often a received frame reaches its handlers:
    a lost or duplicated RPDO)."""

    muted: bool = False
    deliveries: Callable[[int], int] | None = None

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        """canopen's send, unless muted."""
        if not self.muted:
            super().send_message(can_id, data, remote)

    def notify(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """canopen's dispatch, ``deliveries(can_id)`` times (once without faults)."""
        for _ in range(1 if self.deliveries is None else self.deliveries(can_id)):
            super().notify(can_id, data, timestamp)


def _faults(rig: Cia402Rig, cfg: Config) -> Cia402Faults | None:
    """The injected faults of ``cfg.faults`` (:mod:`firmware_model.cia402.faults`), hooked on the
    rig's network (None without faults: nothing is hooked)."""
    if not cfg.faults:
        return None
    faults = Cia402Faults(cfg, rig.slaves, rig.rig.params)
    # The RPDOs arriving now belong to the last SYNC handled (the session's count, the faults' index).
    rig.network.deliveries = lambda can_id: faults.rpdo_deliveries(rig._session_syncs - 1, can_id)
    return faults


def _latch(
    rig: Rig, slaves: tuple[Cia402Slave, Cia402Slave], faults: Cia402Faults | None, k: int, applied: Currents
) -> tuple[float, float, float]:
    """SYNC ``k``'s sensors latched into the drives (through ``faults``, with them): the currents
    the drives apply now (``applied`` unless a protection tripped on this latch) and the load
    angle a CiA 406 encoder latches."""
    load, m1, m2 = rig.counts()
    x = rig.state
    load_rad = float(x[X_TL])
    if faults is None:
        for s, m, cur in zip(slaves, (m1, m2), (x[X_I1], x[X_I2]), strict=True):
            s.latch(position=m, load_position=load, current_a=float(cur))
        return applied[0], applied[1], load_rad
    i1, i2 = faults.latch(k, (load, m1, m2), (float(x[X_I1]), float(x[X_I2])))
    return i1, i2, load_rad + faults.load_rad(k)


def _warm_up(rig: Rig) -> None:
    """Compile (or load from cache) the jitted kernels now, not inside the first SYNC."""
    scratch = rig.state.copy()
    advance(scratch, rig.params, 0.0, 0.0, 0, np.zeros_like(rig.diag))
    sample_counts(scratch, rig.params)
    mesh_torques(scratch, rig.params)  # the truth recorder's, at the first latch otherwise
