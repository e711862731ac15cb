"""The emulated rig on a CAN bus: two drive firmwares plus the rig physics behind one bus.

:class:`Emulator` answers the controller exactly as the two amplifiers, the gearbox with
backlash and the pendulum would: it parses every received frame with the shared
:class:`~dad_hil.wire.protocol.Protocol`, runs one :class:`~firmware_model.drive.DriveFirmware` per
configured drive (``cfg.drives[0]`` drives motor 1, ``cfg.drives[1]`` motor 2) and advances
:mod:`firmware_model.physics`. It does not know the controller: it imports no control code.

The cycle (the same as :func:`dad_hil.sim.offline._run`, which is what lets "lockstep over the bus
equals the offline simulator" hold point by point). On SYNC with counter ``c``:

1. the drives latch their sensors from the current physics state: load encoder, own motor
   encoder (:func:`~firmware_model.physics.sample_counts`) and the state's motor current
   (quantised to the protocol's current LSB when the FEEDBACK frame is built);
2. each drive sends FEEDBACK (cycle = ``c`` mod 16, its state); both report the load encoder;
   with a CiA 406 load encoder (``load_encoder.profile: cia406``) the emulator also hosts
   :class:`firmware_model.cia406.Cia406Encoder` (NMT and its SDO requests go to it), which then
   sends its heartbeat when due and TPDO1, latched from the same physics state (the drives'
   FEEDBACK load field is then 0: they have no encoder on the load);
3. each drive applies its pending setpoint (:meth:`DriveFirmware.on_sync`: the setpoint
   received after the previous SYNC when ENABLED, 0 otherwise);
4. *lockstep*: the physics advances exactly one control period
   (``cfg.substeps_per_period`` substeps) under those applied currents.
   *real time*: the physics instead follows the wall clock in whole fixed substeps; it catches
   up before every frame is handled (so before the latch at SYNC) and whenever the receive
   times out (every control period), holding the currents applied at the last SYNC -- or 0
   from the moment a drive is disabled or faults.

Skipped slots (lockstep). A controller that stalls skips slots: the SYNC counter jumps from
``c_prev`` to ``c``. The lockstep plant follows the counter, not the frame count: before the latch
at ``c`` it advances the Δ − 1 periods the controller skipped (Δ = (c − c_prev) mod 256; the loop
never skips a whole number of counter wraps, so Δ = 0 can only be a repeated SYNC, taken as 1),
holding the currents applied at ``c_prev`` -- as a real drive keeps applying its last setpoint
while no SYNC comes -- with the watchdog checked at every skipped slot, and the lockstep clock
moves by Δ periods, so the watchdog and the heartbeats see the stall's duration. With no skips
this is exactly one period per SYNC (lockstep over the bus still equals ``dad-hil simulate``).
The first SYNC of a session counts as one period, as always.

Plant truth (:meth:`Emulator.record_truth`, off by default; :mod:`firmware_model.truth`): the
true plant at every SYNC latch, keyed by the session's unwrapped SYNC counter (= the
controller's cycle index), for the run's output after the run (:meth:`Emulator.truth`), never
onto the bus.

Sessions: the physics is held at the configured initial condition until the first SYNC of a
session; a new session starts when a drive is ENABLEd while all drives are DISABLED, and it
resets the plant to the initial condition. So each ``dad-hil run`` against a long-running
``dad-hil emulate`` starts from the configured state, as the offline simulator does.

Clocks: the wall clock in real time, ``SYNC count x period`` in lockstep, plus a wall-clock
watchdog in lockstep (:mod:`firmware_model.drive_pair`), checked in :meth:`Emulator.poll`
(receive timeouts, and at least every poll interval while frames keep arriving). Frames are
timed by their arrival (the receive timestamp when plausible, :func:`arrival_time`), not by when
this thread got round to reading them, so a reader delayed by the GIL or the hypervisor neither
trips the watchdog falsely nor latches the sensors late.

Split by what it does: this module is the bus side (parsing, dispatch, the receive loop, the
SYNC cycle); :mod:`firmware_model.drive_pair` the drive firmware, :mod:`firmware_model.plant`
the physics stepping, :mod:`firmware_model.truth` the truth recording, :mod:`firmware_model.faults`
the faults injected on purpose (``cfg.faults``; with none configured there is no injector and
the SYNC cycle pays one ``is None`` test).

Robustness: a malformed frame of our ids (:class:`~dad_hil.wire.protocol.ProtocolError`: wrong DLC,
out-of-range setpoint, undefined enum value, remote frame...) is counted -- in the drive's
``rx_errors`` when it is a COMMAND or SETPOINT to that drive, and in the emulator totals -- and
ignored with no state change. Foreign ids and error frames are counted. A ``send`` that raises
(e.g. ENOBUFS on SocketCAN with a short tx queue) is retried a few times, then counted as a tx
error (:data:`SEND_POLICY`, through :class:`dad_hil.transport.link.Link`); a link that goes down is
counted too, never raised: the emulator outlives it and answers again once it is back up.
Every command is answered with a STATUS (an acknowledgement, even when refused), besides the
heartbeat and the STATUS at every state change.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final

import can
import numpy as np

from dad_hil.config import Config
from dad_hil.transport.link import Link, SendPolicy
from dad_hil.wire.protocol import (
    CommandFrame,
    ErrorFrameError,
    FeedbackFrame,
    MessageKind,
    Protocol,
    ProtocolError,
    SetpointFrame,
    StatusFrame,
    SyncFrame,
)
from firmware_model.drive import DriveFirmware, DriveStats
from firmware_model.drive_pair import LOCKSTEP_WALL_WATCHDOG_MIN_S, DrivePair
from firmware_model.faults import FaultInjector, MutableLink
from firmware_model.physics import (
    TRUTH_SIGNALS,
    X_TL,
)
from firmware_model.plant import Plant

__all__ = [
    "LOCKSTEP_POLL_S",
    "LOCKSTEP_WALL_WATCHDOG_MIN_S",
    "MAX_RX_AGE_S",
    "SEND_ATTEMPTS",
    "SEND_POLICY",
    "TRUTH_SIGNALS",
    "Emulator",
    "EmulatorStats",
    "arrival_time",
]

SEND_ATTEMPTS: Final = 3
"""Tries per frame before it counts as a tx error (a full SocketCAN queue drains in ~0.1 ms)."""
SEND_RETRY_WAIT_S: Final = 100e-6
"""Pause between send tries: about one 8-byte frame time at 1 Mbit/s."""
SEND_POLICY: Final = SendPolicy(
    attempts=SEND_ATTEMPTS, pause_s=SEND_RETRY_WAIT_S, refusals=can.CanError, link_gone_raises=False
)
"""The emulator's sends: any ``CanError`` is a refusal, a frame that still fails is counted
(``tx_errors``, ``last_tx_error``), never raised -- not even for a link that is gone; python-can's
own send timeout."""
LOCKSTEP_POLL_S: Final = 0.05
"""Receive timeout / poll interval in lockstep (only the wall watchdog depends on it)."""
MAX_CONSECUTIVE_RECV_ERRORS: Final = 10
"""Receive failures in a row after which the bus is considered gone and :meth:`Emulator.run` raises."""
MAX_RX_AGE_S: Final = 0.25
"""A receive timestamp is trusted as the frame's arrival time only if it is at most this old;
otherwise (another epoch, e.g. boot-relative hardware stamps) the frame is taken as arriving now."""

_ADDRESSED_TO_DRIVE: Final = frozenset({MessageKind.COMMAND, MessageKind.SETPOINT})
"""Frame kinds a drive receives; a malformed one of these counts in that drive's rx_errors."""


@dataclass
class EmulatorStats:
    """Counters of one emulator, plus a snapshot of each drive (``drives``)."""

    lockstep: bool
    frames_rx: int = 0
    """Every frame received, whatever it was."""
    syncs: int = 0
    commands: int = 0
    setpoints: int = 0
    foreign_frames: int = 0
    """Frames with ids that are not ours (ignored)."""
    unexpected_frames: int = 0
    """Well-formed FEEDBACK/STATUS of our node ids: another device on the bus uses our node ids."""
    malformed_frames: int = 0
    """Frames of our ids that the protocol rejected (all of them, per drive or not)."""
    error_frames: int = 0
    recv_errors: int = 0
    """Failed receive calls (the bus reported an error)."""
    tx_frames: int = 0
    tx_retries: int = 0
    tx_errors: int = 0
    """Frames dropped after :data:`SEND_ATTEMPTS` failed sends."""
    feedback_frames: int = 0
    status_frames: int = 0
    sessions: int = 0
    """Sessions started (plant reset to its initial condition)."""
    wall_watchdog_trips: int = 0
    """Lockstep only: drives cut by the wall-clock watchdog (the controller went silent)."""
    physics_substeps: int = 0
    physics_skipped_s: float = 0.0
    """Real time only: plant time skipped because the emulator stalled longer than MAX_CATCHUP_S."""
    last_rx_error: str = ""
    """Reason of the last malformed frame (one line)."""
    last_tx_error: str = ""
    faults_injected: int = 0
    """Faulty events the configured faults carried out (``faults:``; 0 without any)."""
    drives: tuple[DriveStats, ...] = ()
    load_encoder: dict[str, Any] | None = None
    """The CiA 406 load encoder's NMT state and counters (``load_encoder.profile: cia406``), else None."""


class Emulator:
    """Two emulated drives and the rig physics on ``bus`` (see the module docstring).

    ``lockstep=True`` advances the physics one period per step of the SYNC counter (one per
    SYNC unless the controller skipped slots; deterministic, as fast as the controller goes);
    ``False`` follows the wall clock. ``protocol`` defaults to
    ``Protocol.from_config(cfg)``. Not thread-safe: one thread calls :meth:`handle` /
    :meth:`poll` (normally :meth:`run`); :attr:`stats` may be read from any thread.
    """

    def __init__(
        self, cfg: Config, bus: can.BusABC, *, lockstep: bool, protocol: Protocol | None = None
    ) -> None:
        if len(cfg.drives) != 2:
            raise ValueError(
                f"the rig has two motors; the emulator needs exactly two drives, got {len(cfg.drives)}"
            )
        self.cfg: Config = cfg
        self._link = (MutableLink if cfg.faults else Link)(bus, name="emulator bus", policy=SEND_POLICY)
        self.lockstep: bool = lockstep
        self.protocol: Protocol = protocol if protocol is not None else Protocol.from_config(cfg)
        missing = [d.node_id for d in cfg.drives if d.node_id not in self.protocol.node_ids]
        if missing:
            raise ValueError(f"protocol has no frames for drive node ids {missing}")
        self._stats = EmulatorStats(lockstep=lockstep)
        # The field widths come from the DBC (FEEDBACK's cycle: 4 bits, the SYNC counter mod 16).
        self._cycle_modulus = _modulus(self.protocol, MessageKind.FEEDBACK, "cycle", cfg.drives[0].node_id)
        self._drives = DrivePair(cfg, self.protocol, self._link, self._stats, lockstep, self._cycle_modulus)
        self.drives: tuple[DriveFirmware, ...] = self._drives.drives
        self._sync_modulus = _modulus(self.protocol, MessageKind.SYNC, "counter")
        self._plant = Plant(cfg)
        self._faults = FaultInjector.build(
            cfg, self.protocol, self.drives, self._plant.params, self._link, self._stats
        )
        self._encoder: Any = None
        if cfg.load_encoder.present:  # a CANopen node next to the drives (canopen only then)
            from firmware_model.cia406 import Cia406Encoder

            self._encoder = Cia406Encoder(cfg, bus)
        self._last_counter: int | None = None  # SYNC counter of this session's latest SYNC
        self._session_k = 0  # this session's latest SYNC counter, unwrapped (the cycle index)
        self._last_poll = -math.inf
        self.poll_interval_s: float = LOCKSTEP_POLL_S if lockstep else cfg.control.period_s
        """Receive timeout of :meth:`run` and the longest time between two :meth:`poll` calls."""

    # --- public view -------------------------------------------------------------------------

    @property
    def bus(self) -> can.BusABC:
        """The bus the emulator talks on (settable: tests put a failing bus in its place)."""
        return self._link.bus

    @bus.setter
    def bus(self, bus: can.BusABC) -> None:
        self._link.bus = bus

    @property
    def stats(self) -> EmulatorStats:
        """A copy of the counters (the transmit ones from the link) with a snapshot of each drive."""
        link = self._link
        return dataclasses.replace(
            self._stats,
            physics_substeps=self._plant.substeps,
            physics_skipped_s=self._plant.skipped_s,
            tx_frames=link.sent,
            tx_retries=link.retries,
            tx_errors=link.failures,
            last_tx_error=link.last_error,
            drives=tuple(d.snapshot() for d in self.drives),
            load_encoder=None if self._encoder is None else self._encoder.report(),
        )

    @property
    def plant_state(self) -> np.ndarray:
        """A copy of the true physics state (``physics`` layout); for tests and diagnostics only."""
        return self._plant.x.copy()

    @property
    def physics_running(self) -> bool:
        """True once the current session's first SYNC has started the physics."""
        return self._plant.running

    def record_truth(self) -> None:
        """Record the plant truth at every SYNC from now on (:mod:`firmware_model.truth`)."""
        self._plant.record_truth()

    def truth(self) -> tuple[np.ndarray, dict[str, np.ndarray]] | None:
        """The recorded truth of the current session: (cycle index per SYNC, ``true_*`` arrays).

        None unless :meth:`record_truth` was called. The last row's interval figures cover the
        plant's motion since its SYNC up to now. For diagnostics and run outputs only: nothing
        here ever goes onto the bus.
        """
        return self._plant.truth()

    def firmware_time(self, now: float) -> float:
        """The drives' clock at wall time ``now``: ``now`` in real time, SYNC count x period in lockstep."""
        return self._drives.time(now)

    # --- events ------------------------------------------------------------------------------

    def handle(self, msg: can.Message, now: float) -> None:
        """Process one received frame that arrived at wall time ``now`` (monotonic seconds, e.g.
        perf_counter; :meth:`run` passes :func:`arrival_time`). Never raises for bad traffic:
        malformed, foreign and error frames are counted and ignored."""
        st = self._stats
        st.frames_rx += 1
        self._catch_up(now)  # real time: up to the frame's arrival, under the currents in force
        enc = self._encoder
        if enc is not None and msg.arbitration_id in enc.own_ids and not msg.is_extended_id:
            enc.handle(msg, 0.0, self._drives.time(now))  # NMT or SDO: no angle needed
            return
        try:
            frame = self.protocol.parse(msg)
        except ErrorFrameError:
            st.error_frames += 1
            return
        except ProtocolError as exc:
            _malformed(self, msg, exc)
            return
        if frame is None:
            st.foreign_frames += 1
            return
        if isinstance(frame, SyncFrame):
            self._on_sync(frame, now)
        elif isinstance(frame, SetpointFrame):  # injected faults may lose, hold or repeat it
            for f in [frame] if self._faults is None else self._faults.setpoints(self._session_k, frame):
                self._drives.on_setpoint(f, now, self._last_counter)
        elif self._faults is not None and self._faults.loses(self._session_k, frame):
            return  # a command lost on its way to the drive (an injected bus-off)
        elif isinstance(frame, CommandFrame):
            self._on_command(frame, now)
        elif isinstance(frame, FeedbackFrame | StatusFrame):
            st.unexpected_frames += 1
        self._drives.send_due_status(self._drives.time(now))

    def poll(self, now: float) -> None:
        """Housekeeping at wall time ``now``: physics catch-up (real time), watchdogs, heartbeats.

        :meth:`run` calls it on every receive timeout and at least every :attr:`poll_interval_s`.
        """
        self._last_poll = now
        self._catch_up(now)
        self._drives.housekeeping(now)
        if self._encoder is not None:
            self._encoder.poll(self._drives.time(now))

    def shutdown(self, now: float) -> None:
        """The emulated drives power off: DISABLED, zero current, a last STATUS each (best effort)."""
        self._catch_up(now)
        self._drives.power_off(now)

    def run(
        self,
        stop_event: threading.Event,
        duration_s: float | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        """Receive loop: handle frames until ``stop_event`` is set or ``duration_s`` wall seconds pass.

        Sends the boot-up STATUS first and powers the drives off at the end (:meth:`shutdown`),
        also when it ends by an exception. Raises ``can.CanOperationError`` only if receiving
        fails :data:`MAX_CONSECUTIVE_RECV_ERRORS` times in a row (the bus is gone).

        Times handed to :meth:`handle` and :meth:`poll` are "how far the traffic has been seen":
        a frame's arrival time (:func:`arrival_time`), and after a receive timeout the moment the
        queue was known empty (call time + timeout), not the later moment this thread got to run
        again. So a reader delayed by scheduling (GIL, steal time) never trips a watchdog that
        the frames themselves would have fed in time.
        """
        _receive_loop(self, stop_event, duration_s, clock)

    # --- frame handlers ----------------------------------------------------------------------

    def _on_sync(self, frame: SyncFrame, now: float) -> None:
        self._stats.syncs += 1
        if not self._plant.running or self._last_counter is None:
            # First SYNC of the session: the plant leaves its initial condition from here.
            self._plant.start(now)
            steps = 1
            self._session_k = frame.counter
        else:
            # Periods since the previous SYNC, from the counter (a stalled controller skips slots).
            steps = (frame.counter - self._last_counter) % self._sync_modulus or 1
            self._session_k += steps
        if self.lockstep and steps > 1:
            # The skipped slots: no SYNC, so the drives keep applying the currents of the last
            # one (the watchdog still runs, once per slot); the plant moves on under them.
            for _ in range(steps - 1):
                self._drives.tick(now)
                self._plant.advance(*self._drives.applied, self._plant.n_sub)
        # An expired watchdog is seen before the sample, so FEEDBACK reports the true state.
        t = self._drives.tick(now)
        # 1. Latch the sensors.
        load, motor1, motor2, *measured = self._plant.latch(self._session_k)
        # 2. FEEDBACK, one per drive, both from the same latched sample.
        cycle = frame.counter % self._cycle_modulus
        if self._encoder is not None:  # the load has its own encoder: the drives have none on it
            load = 0
        if self._faults is not None:  # faults configured: the injector makes and sends the frames
            self._faults.cycle(self._session_k, load, (motor1, motor2), measured, cycle)
        else:
            for d, motor, current in zip(self.drives, (motor1, motor2), measured, strict=True):
                if self._link.send(self.protocol.feedback(d.node_id, load, motor, current, cycle, d.state)):
                    self._stats.feedback_frames += 1
        # 2b. The CiA 406 load encoder, latched at the same instant (its heartbeat first when due).
        if self._encoder is not None:
            self._encoder.poll(t)
            self._encoder.sync(float(self._plant.x[X_TL]), counter=True)  # the native SYNC has one
        # 3. Apply the setpoints received in the previous cycle.
        i1, i2 = (d.on_sync(t) for d in self.drives)
        self._last_counter = frame.counter
        # 4. Lockstep: one control period under those currents (real time: the wall clock moves it).
        if self.lockstep:
            self._plant.advance(i1, i2, self._plant.n_sub)

    def _on_command(self, frame: CommandFrame, now: float) -> None:
        left_enabled, new_session = self._drives.on_command(frame, now)
        if left_enabled:
            self._plant.seal_truth()
        if new_session:
            self._plant.reset()
            if self._faults is not None:
                self._faults.reset()
            self._last_counter = None
            self._session_k = 0
            self._stats.sessions += 1

    # --- physics ----------------------------------------------------------------------------------

    def _catch_up(self, now: float) -> None:
        """Real time: the plant up to ``now`` under the drives' applied currents (lockstep: the
        SYNCs move it, nothing to do)."""
        if not self.lockstep:
            self._plant.catch_up(now, *self._drives.applied)


def _receive_loop(
    emu: Emulator, stop_event: threading.Event, duration_s: float | None, clock: Callable[[], float]
) -> None:
    """The body of :meth:`Emulator.run` (see there)."""
    start = clock()
    end = math.inf if duration_s is None else start + duration_s
    failures = 0
    try:
        emu.poll(start)
        while not stop_event.is_set():
            now = clock()
            if now >= end:
                break
            timeout = min(emu.poll_interval_s, end - now)
            try:
                msg = emu._link.recv(timeout)
            except can.CanOperationError as exc:
                failures += 1
                emu._stats.recv_errors += 1
                emu._stats.last_rx_error = f"receive failed: {exc}"
                if failures >= MAX_CONSECUTIVE_RECV_ERRORS:
                    raise
                stop_event.wait(emu.poll_interval_s)
                continue
            failures = 0
            later = clock()
            if msg is None:
                emu.poll(min(later, now + timeout))
                continue
            seen = arrival_time(msg, later, time.time() - later)
            emu.handle(msg, seen)
            if seen - emu._last_poll >= emu.poll_interval_s:
                # Frames keep arriving (no timeout): still run the watchdogs and heartbeats.
                emu.poll(seen)
    finally:
        emu.shutdown(clock())


def _malformed(emulator: Emulator, msg: can.Message, exc: ProtocolError) -> None:
    """Count a malformed frame of our ids (in the drive's rx_errors when addressed to one)."""
    st = emulator._stats
    st.malformed_frames += 1
    st.last_rx_error = str(exc)
    owner = emulator.protocol.kind_of(msg.arbitration_id)
    if owner is not None and owner[0] in _ADDRESSED_TO_DRIVE:
        emulator._drives.on_rx_error(owner[1])


def _modulus(protocol: Protocol, kind: MessageKind, signal: str, node: int | None = None) -> int:
    """2 ** (bit width of ``signal`` in the frame of ``kind`` (and ``node``)), from the DBC."""
    frame_id = protocol.frame_id(kind) if node is None else protocol.frame_id(kind, node)
    return 1 << protocol.database.get_message_by_frame_id(frame_id).get_signal_by_name(signal).length


def arrival_time(msg: can.Message, now: float, epoch_offset: float) -> float:
    """When ``msg`` arrived, on the run clock: its receive timestamp when plausible, else ``now``.

    python-can stamps received frames in ``time.time()`` seconds (SocketCAN: the kernel's
    receive time; virtual: the send time). ``epoch_offset`` is ``time.time() - now`` read
    together with ``now``. Using the arrival time matters when the emulator thread was late to
    read its queue (a busy controller thread holding the GIL, a VM's steal time): the frames did
    arrive in time, so the watchdog, the sensor latch and the physics catch-up must not see the
    reader's delay. The result is never later than ``now`` and never older than MAX_RX_AGE_S.
    """
    stamped = msg.timestamp - epoch_offset
    if now - MAX_RX_AGE_S <= stamped <= now:
        return stamped
    # A stamp slightly in the future is software-timestamp jitter; anything else is another epoch.
    return now
