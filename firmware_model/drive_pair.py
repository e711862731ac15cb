"""The emulator's two drive firmwares: their clock, commands, setpoints, watchdogs and STATUS.

:class:`DrivePair` runs one :class:`~firmware_model.drive.DriveFirmware` per configured drive
(``cfg.drives[0]`` drives motor 1, ``cfg.drives[1]`` motor 2) and does what firmware does
besides the SYNC cycle: it takes commands and setpoints, keeps the drives' clock, runs the
watchdogs and sends the STATUS frames that are due (every command's acknowledgement, the
heartbeat, each state change).

Clocks. The firmware's time is the wall clock in real time and ``SYNC count x period`` in
lockstep (deterministic: the watchdog and heartbeat fire at the same SYNC on every run; the
heartbeat every ``round(heartbeat_s / period)`` SYNCs). Lockstep time stops when SYNCs stop, so
lockstep also runs a wall-clock watchdog of ``max(watchdog_s, 0.5 s)`` since the last accepted
setpoint or enable: a controller killed mid-run still gets its drives cut to zero current with
FAULT/WATCHDOG (checked in :meth:`DrivePair.housekeeping`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Final

from dad_hil.config import Config
from dad_hil.transport.link import Link
from dad_hil.wire.protocol import Command, CommandFrame, DriveState, FaultCode, Protocol, SetpointFrame
from firmware_model.drive import DriveFirmware

if TYPE_CHECKING:
    from firmware_model.emulator import EmulatorStats

__all__ = ["LOCKSTEP_WALL_WATCHDOG_MIN_S", "DrivePair"]

LOCKSTEP_WALL_WATCHDOG_MIN_S: Final = 0.5
"""Floor of the lockstep wall-clock watchdog (a lockstep controller may be slow, never silent)."""


class DrivePair:
    """The two emulated drive firmwares behind ``link`` (see the module docstring).

    Counts commands, setpoints, STATUS frames and wall-watchdog trips into ``stats``.
    """

    def __init__(
        self,
        cfg: Config,
        protocol: Protocol,
        link: Link,
        stats: EmulatorStats,
        lockstep: bool,
        cycle_modulus: int,
    ) -> None:
        self.protocol, self.lockstep, self._link, self._stats = protocol, lockstep, link, stats
        self._modulus = cycle_modulus
        """Of the SETPOINT's cycle field (the SYNC counter modulo it)."""
        self._period = cfg.control.period_s
        heartbeat = cfg.firmware.heartbeat_s
        if lockstep:
            # Lockstep time advances in whole periods: make the heartbeat a whole number of SYNCs.
            heartbeat = max(1, round(heartbeat / self._period)) * self._period
        self.drives: tuple[DriveFirmware, ...] = tuple(
            DriveFirmware.from_config(cfg, node, heartbeat_s=heartbeat) for node in cfg.drives
        )
        self.by_node = {d.node_id: d for d in self.drives}
        self.ticks = 0
        """Periods of SYNC time (Δcounter per SYNC): the lockstep clock."""
        self._wall_watchdog_s = max(cfg.firmware.watchdog_s, LOCKSTEP_WALL_WATCHDOG_MIN_S)
        self._wall_ref = {d.node_id: -math.inf for d in self.drives}
        self._newest: dict[int, tuple[int, int]] = {d.node_id: (0, -1) for d in self.drives}
        """Per drive: (cycle field, :attr:`ticks`) of the newest setpoint it took."""

    def time(self, now: float) -> float:
        """The drives' clock at wall time ``now``: ``now`` in real time, SYNC count x period in lockstep."""
        return self.ticks * self._period if self.lockstep else now

    @property
    def applied(self) -> tuple[float, float]:
        """The currents the two drives apply now (A)."""
        d1, d2 = self.drives
        return d1.applied_current_a, d2.applied_current_a

    def tick(self, now: float) -> float:
        """One period of SYNC time passes; check the watchdogs at it. The drives' time then."""
        self.ticks += 1
        t = self.time(now)
        for d in self.drives:
            d.check_watchdog(t)
        return t

    def on_setpoint(self, frame: SetpointFrame, now: float, last_sync: int | None) -> None:
        """A SETPOINT arrived at wall time ``now``, after the SYNC of counter ``last_sync``.

        It is *late* when it does not answer that SYNC (counted, applied: a slow controller's
        setpoint is still its newest), and *stale* when the drive already took a setpoint of a
        newer cycle since that SYNC (reordered frames: ignored, counted, never applied over the
        newer one). Only since the SYNC: the cycle field wraps, so after a stalled controller's
        gap an older-looking cycle may be the newer one.
        """
        self._stats.setpoints += 1
        drive, mod = self.by_node[frame.node], self._modulus
        cycle, ticks = self._newest[frame.node]
        stale = ticks == self.ticks and 0 < (cycle - frame.cycle) % mod < mod // 2
        late = last_sync is not None and frame.cycle != last_sync % mod
        if drive.on_setpoint(frame.current_a, self.time(now), late=late, stale=stale):
            self._wall_ref[drive.node_id] = now
            self._newest[frame.node] = (frame.cycle, self.ticks)

    def on_command(self, frame: CommandFrame, now: float) -> tuple[bool, bool]:
        """A COMMAND arrived at wall time ``now``: (the drive left ENABLED, a new session began).

        A session begins when a drive is ENABLEd while all drives are DISABLED. Every command is
        acknowledged with a STATUS, so a controller can confirm even a no-op.
        """
        self._stats.commands += 1
        drive = self.by_node[frame.node]
        new_session = frame.command == Command.ENABLE and all(
            d.state == DriveState.DISABLED for d in self.drives
        )
        before = drive.state
        drive.on_command(frame.command, self.time(now))
        enabled = drive.state == DriveState.ENABLED
        if enabled and before != DriveState.ENABLED:
            self._wall_ref[drive.node_id] = now
        drive.request_status()
        return before == DriveState.ENABLED and not enabled, new_session and enabled

    def on_rx_error(self, node: int) -> None:
        """A malformed frame addressed to ``node`` (counted in that drive's rx_errors)."""
        drive = self.by_node.get(node)
        if drive is not None:
            drive.on_rx_error()

    def housekeeping(self, now: float) -> None:
        """Watchdogs (lockstep: the wall-clock one) and the STATUS frames due at wall time ``now``."""
        t = self.time(now)
        if self.lockstep:
            for d in self.drives:
                if d.state == DriveState.ENABLED and now - self._wall_ref[d.node_id] > self._wall_watchdog_s:
                    d.trip(FaultCode.WATCHDOG)
                    self._stats.wall_watchdog_trips += 1
        else:
            for d in self.drives:
                d.check_watchdog(t)
        self.send_due_status(t)

    def power_off(self, now: float) -> None:
        """DISABLED, zero current, a last STATUS each (best effort)."""
        for d in self.drives:
            d.power_off()
        self.send_due_status(self.time(now))

    def send_due_status(self, t: float) -> None:
        """The STATUS frames due at drive time ``t``."""
        for d in self.drives:
            if d.status_due(t):
                msg = self.protocol.status(d.node_id, d.state, d.fault, d.status_rx_errors)
                if self._link.send(msg):
                    self._stats.status_frames += 1
                # Marked sent even if the bus refused it: the next heartbeat retries, no tight loop.
                d.mark_status_sent(t)
