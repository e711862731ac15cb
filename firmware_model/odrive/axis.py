"""One emulated ODrive axis (firmware 0.5.x behaviour that matters for safety), without a bus.

:class:`OdriveAxis` is the axis's state: its state machine (IDLE and CLOSED_LOOP_CONTROL; a
request for another state, e.g. a calibration, is refused with INVALID_STATE as a calibrated
axis in our emulator has nothing to do there), its controller mode, its input torque, its
errors (axis, motor, encoder; readable with the Get_*_Error messages, cleared by
Clear_Errors), the current limit and the axis watchdog:

* **watchdog**: every frame addressed to the axis feeds it (as CAN Simple 0.5.x does); when
  none came for ``watchdog_s`` while in CLOSED_LOOP_CONTROL the axis sets
  WATCHDOG_TIMER_EXPIRED and drops to IDLE (torque 0);
* **errors**: an axis with an error refuses CLOSED_LOOP_CONTROL (it stays IDLE, INVALID_STATE
  added) until Clear_Errors;
* **current**: in CLOSED_LOOP_CONTROL with TORQUE_CONTROL, the float32 input torque is limited
  to ``±float32(I_lim · K_t)`` and divided by ``K_t`` -- so a setpoint the law already clamped to
  I_lim is applied unchanged (:func:`dad_hil.wire.odrive.wire_current`); 0 otherwise.

Entering CLOSED_LOOP_CONTROL zeroes the input torque (a new master starts from rest).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dad_hil.config import Config
from dad_hil.wire import odrive as w
from dad_hil.wire.odrive import AxisState, ControlMode

__all__ = ["AxisCounters", "OdriveAxis"]

WATCHDOG_TIMER_EXPIRED = 0x800
INVALID_STATE = 0x1


@dataclass
class AxisCounters:
    """What an axis received and did (the emulator's report)."""

    torques: int = 0
    state_requests: int = 0
    watchdog_trips: int = 0
    heartbeats: int = 0
    estimates: int = 0
    rtr_answers: int = 0


class OdriveAxis:
    """One axis: node id, state, mode, torque, errors, watchdog (see the module docstring)."""

    def __init__(self, node: int, name: str, kt: float, current_limit_a: float, watchdog_s: float) -> None:
        self.node, self.name, self.kt, self.watchdog_s = node, name, kt, watchdog_s
        self.torque_limit_nm = float(np.float32(current_limit_a * kt))
        self.state = AxisState.IDLE
        self.control_mode = int(ControlMode.POSITION_CONTROL)  # ODrive's default
        self.input_mode = int(w.InputMode.PASSTHROUGH)
        self.input_torque = 0.0
        self.axis_error = 0
        self.motor_error = 0
        self.encoder_error = 0
        self.last_rx = 0.0
        self.last_rx_tick = -1
        """Lockstep: the rig's latch index when the latest frame to the axis came."""
        self.counters = AxisCounters()

    @classmethod
    def from_config(cls, cfg: Config, node: int, name: str) -> OdriveAxis:
        """Axis ``node`` of the rig of ``cfg`` (its motor's K_t, the drive's current limit, the
        firmware's watchdog)."""
        limit = cfg.rig.drive.current_limit_a
        return cls(node, name, cfg.rig.motor.torque_constant_nm_per_a, limit, cfg.firmware.watchdog_s)

    @property
    def closed_loop(self) -> bool:
        """In CLOSED_LOOP_CONTROL."""
        return self.state is AxisState.CLOSED_LOOP_CONTROL

    def heartbeat(self) -> w.Heartbeat:
        """The Heartbeat it sends now."""
        return w.Heartbeat(
            self.axis_error,
            int(self.state),
            motor_error_flag=self.motor_error != 0,
            encoder_error_flag=self.encoder_error != 0,
        )

    def fed(self, now: float, tick: int = -1) -> None:
        """A frame addressed to this axis arrived at ``now`` (lockstep: at latch ``tick``): the
        watchdog is fed."""
        self.last_rx = now
        self.last_rx_tick = tick

    def request_state(self, requested: int, now: float) -> None:
        """Set_Axis_State: IDLE always; CLOSED_LOOP_CONTROL only without an error."""
        self.counters.state_requests += 1
        if requested == AxisState.IDLE:
            self.state = AxisState.IDLE
            self.input_torque = 0.0
        elif requested == AxisState.CLOSED_LOOP_CONTROL and not self.errored:
            if not self.closed_loop:
                self.input_torque = 0.0
                self.last_rx = now
            self.state = AxisState.CLOSED_LOOP_CONTROL
        else:  # an error pending, or a state the emulated (calibrated) axis does not run
            self.axis_error |= INVALID_STATE
            self.fail()

    def set_controller_mode(self, control_mode: int, input_mode: int) -> None:
        """Set_Controller_Mode."""
        self.control_mode, self.input_mode = control_mode, input_mode

    def set_torque(self, torque_nm: float) -> None:
        """Set_Input_Torque (a float32 already)."""
        self.counters.torques += 1
        self.input_torque = torque_nm

    def clear_errors(self) -> None:
        """Clear_Errors."""
        self.axis_error = self.motor_error = self.encoder_error = 0

    @property
    def errored(self) -> bool:
        """Any error set."""
        return bool(self.axis_error or self.motor_error or self.encoder_error)

    def fail(self) -> None:
        """An error stops the axis: IDLE, torque 0."""
        self.state = AxisState.IDLE
        self.input_torque = 0.0

    def check_watchdog(self, now: float) -> bool:
        """Trip the watchdog when no frame came for ``watchdog_s`` in closed loop; True if it did."""
        return self.closed_loop and now - self.last_rx > self.watchdog_s and self._expire()

    def check_watchdog_ticks(self, tick: int, limit: int) -> bool:
        """Lockstep: trip the watchdog when no frame came for more than ``limit`` latches (the
        rig's clock, ``watchdog_s`` / period) in closed loop; True if it did."""
        if self.last_rx_tick > tick:  # fed in an earlier session (its latch index): count from now
            self.last_rx_tick = tick
        return self.closed_loop and tick - self.last_rx_tick > limit and self._expire()

    def _expire(self) -> bool:
        self.axis_error |= WATCHDOG_TIMER_EXPIRED
        self.counters.watchdog_trips += 1
        self.fail()
        return True

    def reboot(self) -> None:
        """The board restarts: IDLE, no errors, the controller mode back to ODrive's default."""
        self.clear_errors()
        self.fail()
        self.control_mode = int(ControlMode.POSITION_CONTROL)
        self.input_mode = int(w.InputMode.PASSTHROUGH)

    def current_a(self) -> float:
        """The motor current it applies now (see the module docstring)."""
        if not self.closed_loop or self.control_mode != ControlMode.TORQUE_CONTROL:
            return 0.0
        lim = self.torque_limit_nm
        tau = min(lim, max(-lim, self.input_torque))
        return tau / self.kt

    def report(self) -> dict[str, object]:
        """State, errors and counters, as plain data."""
        return {
            "node_id": self.node,
            "state": self.state.name,
            "axis_error": w.error_names(self.axis_error, w.AXIS_ERRORS),
            "motor_error": w.error_names(self.motor_error, w.MOTOR_ERRORS),
            "encoder_error": w.error_names(self.encoder_error, w.ENCODER_ERRORS),
            **vars(self.counters),
        }
