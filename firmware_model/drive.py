"""One emulated amplifier's firmware: the enable/fault state machine, setpoint handling, the
communication watchdog, the current limit and the heartbeat schedule.

Pure logic with an injected clock: no method reads the wall clock or touches a bus; each takes
``now`` (seconds, any monotonic origin) and the caller (:mod:`firmware_model.emulator`) decides
what time means -- the wall clock in real time, ``SYNC count x period`` in lockstep -- and turns
decisions into CAN frames. That is what makes the firmware testable to the exact cycle.

State machine (``DriveState``)::

    DISABLED --ENABLE--> ENABLED --DISABLE--> DISABLED
    ENABLED  --watchdog / trip()--> FAULT --FAULT_CLEAR--> DISABLED

* ENABLE while ENABLED, DISABLE while DISABLED and FAULT_CLEAR while not in FAULT are harmless
  no-ops (a controller may repeat a command it is unsure arrived).
* In FAULT only FAULT_CLEAR leaves; ENABLE and DISABLE are *refused* and counted, so a fault
  can never be acknowledged by accident (the controller must look at it and clear it).
* Setpoints are accepted only when ENABLED (otherwise counted as ignored), clamped to the
  drive's current limit (clamps counted) and kept *pending*; :meth:`DriveFirmware.on_sync`
  applies the pending setpoint (the cycle's actuation, CiA 402 cyclic synchronous style). The
  pending value is held, so a missed setpoint repeats the last one until the watchdog trips.
* Watchdog: ENABLED with no accepted setpoint for more than ``watchdog_s`` -- measured from the
  later of the enable time and the last accepted setpoint -- trips to FAULT/WATCHDOG and the
  applied current becomes 0 at once. It is evaluated by :meth:`check_watchdog` (called by
  :meth:`on_sync`); a setpoint handed to :meth:`on_setpoint` is credited as received, because
  the emulator process may have been descheduled while the frame sat in its receive queue --
  the frame did arrive in time, only its reader was late.
* Heartbeat: a STATUS is due every ``heartbeat_s`` and immediately after any state change (or
  when :meth:`request_status` asks for one, e.g. to acknowledge a command).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Final

from dad_hil.config import Config, DriveNodeConfig
from dad_hil.wire.protocol import Command, DriveState, FaultCode

__all__ = ["TIME_EPS_S", "DriveCounters", "DriveFirmware", "DriveStats"]

TIME_EPS_S: Final = 1e-9
"""Clock comparisons tolerate this much float rounding (lockstep times are k·period products)."""


@dataclass
class DriveCounters:
    """What one drive counted since it was made."""

    rx_errors: int = 0
    """Malformed frames addressed to this drive (wrong DLC, out-of-range value, bad enum...)."""
    ignored_setpoints: int = 0
    """Well-formed setpoints that arrived while the drive was not ENABLED."""
    refused_commands: int = 0
    """Commands the state machine refused (ENABLE or DISABLE while in FAULT)."""
    clamps: int = 0
    """Accepted setpoints beyond the current limit, clamped to it."""
    watchdog_trips: int = 0
    """Times the communication watchdog tripped the drive into FAULT."""
    late_setpoints: int = 0
    """Accepted setpoints whose cycle field did not answer the latest SYNC (the caller decides)."""
    stale_setpoints: int = 0
    """Setpoints ignored because one of a newer cycle had already been taken (reordered frames)."""
    setpoints: int = 0
    """Setpoints accepted."""
    commands: int = 0
    """Well-formed commands received (carried out, no-op or refused)."""


@dataclass(frozen=True)
class DriveStats:
    """A snapshot of one drive for reports (enum names as strings so it serialises as JSON)."""

    name: str
    node_id: int
    state: str
    fault: str
    applied_current_a: float
    counters: DriveCounters


class DriveFirmware:
    """One amplifier's firmware logic (see the module docstring for the rules)."""

    def __init__(
        self,
        node_id: int,
        *,
        watchdog_s: float,
        heartbeat_s: float,
        current_limit_a: float,
        name: str = "",
    ) -> None:
        for label, v in (("watchdog_s", watchdog_s), ("heartbeat_s", heartbeat_s)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{label} must be a positive number of seconds, got {v}")
        if not (math.isfinite(current_limit_a) and current_limit_a > 0):
            raise ValueError(f"current_limit_a must be > 0, got {current_limit_a}")
        self.node_id: int = node_id
        self.name: str = name or f"node{node_id}"
        self.watchdog_s: float = watchdog_s
        self.heartbeat_s: float = heartbeat_s
        self.current_limit_a: float = current_limit_a
        self.counters: DriveCounters = DriveCounters()
        self._state = DriveState.DISABLED
        self._fault = FaultCode.NONE
        self._pending_a = 0.0
        self._applied_a = 0.0
        self._watchdog_ref = -math.inf
        self._last_status = -math.inf
        # The boot-up STATUS: a drive announces itself when it comes up (CANopen boot-up style).
        self._status_requested = True

    @classmethod
    def from_config(
        cls, cfg: Config, node: DriveNodeConfig, *, heartbeat_s: float | None = None
    ) -> DriveFirmware:
        """The drive ``node`` of a configuration (``heartbeat_s`` overrides the config's)."""
        return cls(
            node.node_id,
            watchdog_s=cfg.firmware.watchdog_s,
            heartbeat_s=cfg.firmware.heartbeat_s if heartbeat_s is None else heartbeat_s,
            current_limit_a=cfg.rig.drive.current_limit_a,
            name=node.name,
        )

    # --- read-only view ----------------------------------------------------------------------

    @property
    def state(self) -> DriveState:
        """Current state of the state machine."""
        return self._state

    @property
    def fault(self) -> FaultCode:
        """Why the drive is in FAULT; ``FaultCode.NONE`` otherwise."""
        return self._fault

    @property
    def pending_current_a(self) -> float:
        """The (clamped) setpoint the next SYNC will apply when ENABLED."""
        return self._pending_a

    @property
    def applied_current_a(self) -> float:
        """The current setpoint the drive is applying now (0 unless ENABLED)."""
        return self._applied_a

    @property
    def status_rx_errors(self) -> int:
        """STATUS.rx_errors as the DBC defines it: malformed *or ignored* frames of its ids
        (malformed frames + ignored setpoints + refused commands)."""
        c = self.counters
        return c.rx_errors + c.ignored_setpoints + c.refused_commands

    def watchdog_deadline(self) -> float:
        """Time after which the watchdog trips (``inf`` when not ENABLED)."""
        if self._state != DriveState.ENABLED:
            return math.inf
        return self._watchdog_ref + self.watchdog_s

    # --- events ------------------------------------------------------------------------------

    def on_command(self, command: Command, now: float) -> bool:
        """Handle a DRIVE_COMMAND; return False if the state machine refused it."""
        self.counters.commands += 1
        if self._state == DriveState.FAULT:
            if command == Command.FAULT_CLEAR:
                self._fault = FaultCode.NONE
                self._set_state(DriveState.DISABLED)
                return True
            # A fault must be cleared on purpose; ENABLE/DISABLE do not acknowledge it.
            self.counters.refused_commands += 1
            return False
        if command == Command.ENABLE and self._state == DriveState.DISABLED:
            self._pending_a = 0.0
            self._applied_a = 0.0
            self._watchdog_ref = now
            self._set_state(DriveState.ENABLED)
        elif command == Command.DISABLE and self._state == DriveState.ENABLED:
            self._zero()
            self._set_state(DriveState.DISABLED)
        return True

    def on_setpoint(self, current_a: float, now: float, *, late: bool = False, stale: bool = False) -> bool:
        """Handle a well-formed SETPOINT; return True if accepted (drive ENABLED, not stale).

        The accepted value is clamped to ``current_limit_a`` and applied at the next SYNC.
        ``late`` marks a setpoint that does not answer the latest SYNC (only counted); ``stale``
        one older than a setpoint already taken (ignored and counted: it neither replaces the
        newer value nor feeds the watchdog).
        """
        if stale:
            self.counters.stale_setpoints += 1
            return False
        if self._state != DriveState.ENABLED:
            self.counters.ignored_setpoints += 1
            return False
        limit = self.current_limit_a
        if current_a > limit:
            current_a = limit
            self.counters.clamps += 1
        elif current_a < -limit:
            current_a = -limit
            self.counters.clamps += 1
        self._pending_a = current_a
        self._watchdog_ref = max(self._watchdog_ref, now)
        self.counters.setpoints += 1
        if late:
            self.counters.late_setpoints += 1
        return True

    def on_sync(self, now: float) -> float:
        """SYNC: check the watchdog, then apply the pending setpoint; return the current to apply.

        That is the pending (clamped) setpoint when ENABLED, 0.0 otherwise.
        """
        self.check_watchdog(now)
        self._applied_a = self._pending_a if self._state == DriveState.ENABLED else 0.0
        return self._applied_a

    def on_rx_error(self) -> None:
        """Count a malformed frame addressed to this drive (no state change, by design)."""
        self.counters.rx_errors += 1

    def check_watchdog(self, now: float) -> bool:
        """Trip to FAULT/WATCHDOG if the watchdog has expired at ``now``; return True if it tripped."""
        if self._state == DriveState.ENABLED and now - self._watchdog_ref > self.watchdog_s + TIME_EPS_S:
            self.trip(FaultCode.WATCHDOG)
            return True
        return False

    def trip(self, code: FaultCode) -> None:
        """Go to FAULT with ``code`` now: the applied current is 0 at once."""
        if code == FaultCode.NONE:
            raise ValueError("trip() needs a fault code other than NONE")
        if code == FaultCode.WATCHDOG:
            self.counters.watchdog_trips += 1
        self._zero()
        self._fault = code
        self._set_state(DriveState.FAULT)

    def power_off(self) -> None:
        """The firmware stops (emulator shutdown): DISABLED, fault cleared, currents 0."""
        self._zero()
        self._fault = FaultCode.NONE
        self._set_state(DriveState.DISABLED)
        self._status_requested = True

    def reboot(self) -> None:
        """The firmware restarts (a brown-out, a watchdog reset of the MCU): DISABLED, no fault,
        currents 0, the boot-up STATUS due; the counters survive (they are the emulator's view)."""
        self._zero()
        self._fault = FaultCode.NONE
        self._watchdog_ref = -math.inf
        self._state = DriveState.DISABLED
        self._status_requested = True

    # --- heartbeat ---------------------------------------------------------------------------

    def request_status(self) -> None:
        """Ask for a STATUS at the next :meth:`status_due` (e.g. to acknowledge a command)."""
        self._status_requested = True

    def status_due(self, now: float) -> bool:
        """True when a STATUS should be sent: a state change or request is pending, or the
        heartbeat period has passed since the last one."""
        return self._status_requested or now - self._last_status >= self.heartbeat_s - TIME_EPS_S

    def mark_status_sent(self, now: float) -> None:
        """Record that a STATUS went out at ``now`` (the next periodic one is due a period later)."""
        self._last_status = now
        self._status_requested = False

    # --- internals ---------------------------------------------------------------------------

    def _zero(self) -> None:
        self._pending_a = 0.0
        self._applied_a = 0.0

    def _set_state(self, state: DriveState) -> None:
        if state != self._state:
            self._state = state
            self._status_requested = True

    def snapshot(self) -> DriveStats:
        """A frozen copy of state, fault, applied current and counters (for stats and JSON)."""
        return DriveStats(
            name=self.name,
            node_id=self.node_id,
            state=self._state.name,
            fault=self._fault.name,
            applied_current_a=self._applied_a,
            counters=dataclasses.replace(self.counters),
        )
