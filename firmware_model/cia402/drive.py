"""One emulated CiA 402 drive's application: modes, cyclic synchronous torque, errors, reactions.

Pure logic with no clock and no bus (the CANopen side is :mod:`firmware_model.cia402.slave`):

* The state machine is :class:`~firmware_model.cia402.statemachine.StateMachine`.
* Modes of operation (0x6060 -> 0x6061): only cyclic synchronous torque (10) and "no mode" (0)
  are accepted; any other mode is refused and 0x6061 keeps its value.
* Cyclic synchronous torque: the target torque 0x6071 (INTEGER16, per mille of the motor rated
  torque 0x6076) is latched at SYNC (:meth:`Cia402Drive.on_sync`) and becomes the motor current
  ``torque / K_t``, clamped to the drive's current limit (statusword bit 11 "internal limit
  active" while clamped). Outside OPERATION ENABLED with mode 10 the current is 0.
* Errors: a fault (:meth:`Cia402Drive.trip`) or a communication loss
  (:meth:`Cia402Drive.communication_lost`) sets 0x603F / 0x1001 and sends one EMCY through the
  injected ``emcy`` callback; the fault reset edge clears them and sends the EMCY "error reset".
* Communication loss reaction in OPERATION ENABLED, per 0x6007 (abort connection option code):
  0 no state change, 1 fault (the default), 2 disable voltage, 3 quick stop (0x605A = 6: torque
  off). The torque is 0 in every case: with 0 the target torque is zeroed (a lost master's
  setpoint is stale), the others leave OPERATION ENABLED.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Final

from dad_hil.config import Config
from dad_hil.wire.cia402 import amps_per_permille, emulated_rated_torque_mnm
from firmware_model.cia402 import objects as obj
from firmware_model.cia402.statemachine import State, StateMachine

__all__ = ["Cia402Drive", "EmcySink"]

EmcySink = Callable[[int, int], None]
"""Called with (EMCY error code, error register) when the drive signals an error (0 = reset)."""

SW_INTERNAL_LIMIT: Final = 0x0800
SW_FOLLOWS_COMMAND: Final = 0x1000
"""Statusword bit 12 in CST: the drive follows the target torque."""
_ABORT_OPTIONS: Final = {0: None, 1: None, 2: 0x0000, 3: 0x0002}
"""0x6007 values accepted; 2 and 3 act as the controlword commands they name."""


def _no_emcy(code: int, register: int) -> None:
    """The default EMCY sink: drop it (a drive not on a bus)."""


class Cia402Drive:
    """One drive's application logic (see the module docstring)."""

    def __init__(
        self,
        *,
        torque_constant_nm_per_a: float,
        current_limit_a: float,
        emcy: EmcySink = _no_emcy,
    ) -> None:
        for label, v in (
            ("torque_constant_nm_per_a", torque_constant_nm_per_a),
            ("current_limit_a", current_limit_a),
        ):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{label} must be > 0, got {v}")
        self.kt: float = torque_constant_nm_per_a
        self.current_limit_a: float = current_limit_a
        # 1000 per mille = the torque of the current limit, to the mN·m (0x6076 is whole mN·m).
        self.rated_torque_mnm: int = emulated_rated_torque_mnm(torque_constant_nm_per_a, current_limit_a)
        # One conversion constant shared with the master and the simulator (bit-equal lockstep).
        self.amps_per_permille: float = amps_per_permille(self.rated_torque_mnm, torque_constant_nm_per_a)
        self.emcy: EmcySink = emcy
        self.machine: StateMachine = StateMachine()
        self.abort_option: int = 1
        self.mode: int = obj.MODE_NONE
        self.target_torque: int = 0
        self.error_code: int = 0
        self.error_register: int = 0
        self._applied_torque = 0
        self._limited = False

    @classmethod
    def from_config(cls, cfg: Config, emcy: EmcySink = _no_emcy) -> Cia402Drive:
        """A drive for the configured motor (K_t) and amplifier (current limit)."""
        return cls(
            torque_constant_nm_per_a=cfg.rig.motor.torque_constant_nm_per_a,
            current_limit_a=cfg.rig.drive.current_limit_a,
            emcy=emcy,
        )

    # --- read-only view ----------------------------------------------------------------------

    @property
    def state(self) -> State:
        """The CiA 402 state."""
        return self.machine.state

    @property
    def producing_torque(self) -> bool:
        """True when the drive applies the target torque: OPERATION ENABLED in mode 10."""
        return self.machine.operation_enabled and self.mode == obj.MODE_CST

    @property
    def statusword(self) -> int:
        """0x6041: the state bits, remote, internal limit active and the CST follow bit."""
        sw = self.machine.state_bits()
        if self.producing_torque:
            sw |= SW_FOLLOWS_COMMAND
            if self._limited:
                sw |= SW_INTERNAL_LIMIT
        return sw

    @property
    def current_a(self) -> float:
        """The motor current the drive applies now (0 unless producing torque)."""
        if not self.producing_torque:
            return 0.0
        i = self._unclamped_current(self._applied_torque)
        return max(-self.current_limit_a, min(self.current_limit_a, i))

    def _unclamped_current(self, permille: int) -> float:
        """torque / K_t for a torque in per mille of 0x6076 (mN·m)."""
        return permille * self.amps_per_permille

    def torque_actual(self, current_a: float) -> int:
        """0x6077 for a measured motor current: per mille of rated torque, INTEGER16-clamped."""
        permille = round(current_a / self.amps_per_permille)
        return max(-32768, min(32767, permille))

    # --- writes from the master --------------------------------------------------------------

    def write_controlword(self, controlword: int) -> None:
        """0x6040: run the state machine; the fault reset edge also clears a latched error."""
        if self.machine.write_controlword(controlword):
            self._clear_error()

    def mode_accepted(self, mode: int) -> bool:
        """True for the modes this drive has (0x6060 writes of other modes are refused)."""
        return mode in (obj.MODE_NONE, obj.MODE_CST)

    def write_mode(self, mode: int) -> bool:
        """0x6060: switch mode (shown at once in 0x6061); False, and no change, if refused."""
        if not self.mode_accepted(mode):
            return False
        self.mode = mode
        return True

    def write_target_torque(self, permille: int) -> None:
        """0x6071: the torque the next SYNC will apply (per mille of 0x6076)."""
        self.target_torque = int(permille)

    def abort_option_accepted(self, code: int) -> bool:
        """True for the 0x6007 codes this drive implements (0-3; none manufacturer-specific)."""
        return code in _ABORT_OPTIONS

    # --- the cycle and errors ----------------------------------------------------------------

    def begin_cycle(self) -> None:
        """Start of a cycle (SYNC or a poll): complete a fault reaction begun before it."""
        self.machine.tick()

    def on_sync(self) -> float:
        """SYNC: latch the target torque (CST) and return the motor current to apply."""
        if self.producing_torque:
            self._applied_torque = self.target_torque
            self._limited = abs(self._unclamped_current(self.target_torque)) > self.current_limit_a
        else:
            self._applied_torque = 0
            self._limited = False
        return self.current_a

    def trip(self, code: int, register: int = obj.ERR_REG_GENERIC) -> None:
        """A fault: FAULT REACTION ACTIVE (torque 0 at once), 0x603F = ``code``, one EMCY."""
        self._set_error(code, register)
        self.machine.fault()
        self._applied_torque = 0

    def communication_lost(self, code: int) -> None:
        """A heartbeat / SYNC / RPDO deadline expired: EMCY, then the 0x6007 reaction."""
        if not self.machine.operation_enabled or self.abort_option == 0:
            # Not making torque, or told to carry on: report it and keep the state -- but a
            # setpoint from a master that is gone is stale, so the torque goes to 0 whatever
            # 0x6007 says (the next RPDO, if the master comes back, sets it again).
            self._set_error(code, obj.ERR_REG_GENERIC | obj.ERR_REG_COMMUNICATION)
            self.target_torque = 0
            self._applied_torque = 0
            return
        if self.abort_option == 1:
            self.trip(code, obj.ERR_REG_GENERIC | obj.ERR_REG_COMMUNICATION)
            return
        self._set_error(code, obj.ERR_REG_GENERIC | obj.ERR_REG_COMMUNICATION)
        cw = _ABORT_OPTIONS[self.abort_option]
        assert cw is not None
        # Disable voltage / quick stop as if the master had commanded it; bit 7 is kept as the
        # master left it, so the master's next fault reset is still a 0->1 edge.
        self.machine.write_controlword(cw | (self.machine.controlword & 0x0080))

    def power_up(self) -> None:
        """The drive has booted: NOT READY TO SWITCH ON -> SWITCH ON DISABLED."""
        self.machine.power_up()

    def reset(self) -> None:
        """Application reset (NMT reset node): power-on values everywhere."""
        self.machine.reset()
        self.abort_option = 1
        self.mode = obj.MODE_NONE
        self.target_torque = 0
        self.error_code = 0
        self.error_register = 0
        self._applied_torque = 0
        self._limited = False

    def _set_error(self, code: int, register: int) -> None:
        self.error_code = code
        self.error_register = register
        self.emcy(code, register)

    def _clear_error(self) -> None:
        if self.error_code or self.error_register:
            self.error_code = 0
            self.error_register = 0
            self.emcy(0, 0)
