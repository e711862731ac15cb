"""The CiA 402 power state machine: controlword commands in, state and statusword out.

Pure logic, no clock and no bus: :class:`StateMachine` is driven by controlword writes
(:meth:`StateMachine.write_controlword`), by faults (:meth:`StateMachine.fault`) and by the
drive's cycle (:meth:`StateMachine.tick`, which completes FAULT REACTION ACTIVE -> FAULT).

Transitions (CiA 402-2 numbering)::

    NOT READY TO SWITCH ON --1 (power_up)--> SWITCH ON DISABLED
    SWITCH ON DISABLED --2 shutdown--> READY TO SWITCH ON
    READY TO SWITCH ON --3 switch on--> SWITCHED ON  (--3+4 on "switch on + enable operation")
    SWITCHED ON --4 enable operation--> OPERATION ENABLED
    OPERATION ENABLED --5 disable operation--> SWITCHED ON
    SWITCHED ON / OPERATION ENABLED --6 / 8 shutdown--> READY TO SWITCH ON
    READY TO SWITCH ON / SWITCHED ON --7 / 10 disable voltage or quick stop--> SWITCH ON DISABLED
    OPERATION ENABLED --9 disable voltage--> SWITCH ON DISABLED
    OPERATION ENABLED --11 quick stop--> QUICK STOP ACTIVE
    QUICK STOP ACTIVE --12 disable voltage--> SWITCH ON DISABLED
    QUICK STOP ACTIVE --16 enable operation--> OPERATION ENABLED   (quick stop option code 6)
    any --13 fault--> FAULT REACTION ACTIVE --14 (next tick)--> FAULT
    FAULT --15 fault reset (0->1 edge of controlword bit 7)--> SWITCH ON DISABLED

Commands that have no transition from the present state leave it unchanged (CiA 402: they are
ignored), so a master repeating a command is harmless.
"""

from __future__ import annotations

import enum
from typing import Final

__all__ = ["Command", "State", "StateMachine", "decode_command"]

CW_FAULT_RESET: Final = 0x0080

SW_VOLTAGE_ENABLED: Final = 0x0010
SW_REMOTE: Final = 0x0200
"""Statusword bit 9: the controlword is processed (this drive has no local control)."""


class State(enum.Enum):
    """The eight states, named as canopen's ``BaseNode402.state`` names them."""

    NOT_READY_TO_SWITCH_ON = "NOT READY TO SWITCH ON"
    SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
    READY_TO_SWITCH_ON = "READY TO SWITCH ON"
    SWITCHED_ON = "SWITCHED ON"
    OPERATION_ENABLED = "OPERATION ENABLED"
    QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
    FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
    FAULT = "FAULT"


# Statusword bits 0-6 of each state (ready to switch on, switched on, operation enabled, fault,
# voltage enabled, quick stop, switch on disabled). Bit 5 "quick stop" is active low.
_STATE_BITS: Final = {
    State.NOT_READY_TO_SWITCH_ON: 0x00,
    State.SWITCH_ON_DISABLED: 0x40,
    State.READY_TO_SWITCH_ON: 0x21 | SW_VOLTAGE_ENABLED,
    State.SWITCHED_ON: 0x23 | SW_VOLTAGE_ENABLED,
    State.OPERATION_ENABLED: 0x27 | SW_VOLTAGE_ENABLED,
    State.QUICK_STOP_ACTIVE: 0x07 | SW_VOLTAGE_ENABLED,
    State.FAULT_REACTION_ACTIVE: 0x0F | SW_VOLTAGE_ENABLED,
    State.FAULT: 0x08,
}


class Command(enum.Enum):
    """The device control commands coded in controlword bits 0-3."""

    DISABLE_VOLTAGE = "disable voltage"
    QUICK_STOP = "quick stop"
    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch on"  # also "disable operation" (the same bit pattern, 0111)
    ENABLE_OPERATION = "enable operation"


def decode_command(controlword: int) -> Command:
    """The command of controlword bits 0-3 (bit 7, fault reset, is an edge, handled apart)."""
    if not controlword & 0x02:
        return Command.DISABLE_VOLTAGE  # xx0x
    if not controlword & 0x04:
        return Command.QUICK_STOP  # x01x
    if not controlword & 0x01:
        return Command.SHUTDOWN  # x110
    if not controlword & 0x08:
        return Command.SWITCH_ON  # 0111
    return Command.ENABLE_OPERATION  # 1111


_S = State
_C = Command
_TRANSITIONS: Final[dict[tuple[State, Command], State]] = {
    (_S.SWITCH_ON_DISABLED, _C.SHUTDOWN): _S.READY_TO_SWITCH_ON,  # 2
    (_S.READY_TO_SWITCH_ON, _C.SWITCH_ON): _S.SWITCHED_ON,  # 3
    (_S.READY_TO_SWITCH_ON, _C.ENABLE_OPERATION): _S.OPERATION_ENABLED,  # 3 + 4
    (_S.READY_TO_SWITCH_ON, _C.DISABLE_VOLTAGE): _S.SWITCH_ON_DISABLED,  # 7
    (_S.READY_TO_SWITCH_ON, _C.QUICK_STOP): _S.SWITCH_ON_DISABLED,  # 7
    (_S.SWITCHED_ON, _C.ENABLE_OPERATION): _S.OPERATION_ENABLED,  # 4
    (_S.SWITCHED_ON, _C.SHUTDOWN): _S.READY_TO_SWITCH_ON,  # 6
    (_S.SWITCHED_ON, _C.DISABLE_VOLTAGE): _S.SWITCH_ON_DISABLED,  # 10
    (_S.SWITCHED_ON, _C.QUICK_STOP): _S.SWITCH_ON_DISABLED,  # 10
    (_S.OPERATION_ENABLED, _C.SWITCH_ON): _S.SWITCHED_ON,  # 5
    (_S.OPERATION_ENABLED, _C.SHUTDOWN): _S.READY_TO_SWITCH_ON,  # 8
    (_S.OPERATION_ENABLED, _C.DISABLE_VOLTAGE): _S.SWITCH_ON_DISABLED,  # 9
    (_S.OPERATION_ENABLED, _C.QUICK_STOP): _S.QUICK_STOP_ACTIVE,  # 11
    (_S.QUICK_STOP_ACTIVE, _C.DISABLE_VOLTAGE): _S.SWITCH_ON_DISABLED,  # 12
    (_S.QUICK_STOP_ACTIVE, _C.ENABLE_OPERATION): _S.OPERATION_ENABLED,  # 16
}


class StateMachine:
    """One drive's CiA 402 state machine (see the module docstring for the transitions)."""

    def __init__(self) -> None:
        self._state = State.NOT_READY_TO_SWITCH_ON
        self._controlword = 0

    @property
    def state(self) -> State:
        """The present state."""
        return self._state

    @property
    def controlword(self) -> int:
        """The last controlword written."""
        return self._controlword

    @property
    def operation_enabled(self) -> bool:
        """True in OPERATION ENABLED, the only state in which the drive makes torque."""
        return self._state is State.OPERATION_ENABLED

    def state_bits(self) -> int:
        """Statusword bits 0-6 and 9 of the present state (the caller adds the mode bits)."""
        return _STATE_BITS[self._state] | SW_REMOTE

    def power_up(self) -> None:
        """Transition 1: the self-test is over (the drive comes up in SWITCH ON DISABLED)."""
        if self._state is State.NOT_READY_TO_SWITCH_ON:
            self._state = State.SWITCH_ON_DISABLED

    def write_controlword(self, controlword: int) -> bool:
        """Apply a controlword; return True if it carried a fault reset (a 0->1 edge of bit 7).

        The edge is reported in every state (the caller clears a latched error with it); it
        leaves FAULT only from FAULT. Other commands follow the transition table.
        """
        edge = bool(controlword & CW_FAULT_RESET) and not self._controlword & CW_FAULT_RESET
        self._controlword = controlword & 0xFFFF
        if self._state is State.FAULT:
            if edge:
                self._state = State.SWITCH_ON_DISABLED  # 15
            return edge
        if self._state in (State.NOT_READY_TO_SWITCH_ON, State.FAULT_REACTION_ACTIVE):
            return edge  # no commanded transitions leave these states
        self._state = _TRANSITIONS.get((self._state, decode_command(controlword)), self._state)
        return edge

    def fault(self) -> bool:
        """Transition 13: go to FAULT REACTION ACTIVE; False if already in a fault state."""
        if self._state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            return False
        self._state = State.FAULT_REACTION_ACTIVE
        return True

    def tick(self) -> None:
        """The start of a drive cycle: a fault reaction begun before it is complete (14).

        The reaction itself (torque off) is immediate; the state stays FAULT REACTION ACTIVE
        until the next cycle starts, so a fault found at a SYNC shows in that SYNC's statusword.
        """
        if self._state is State.FAULT_REACTION_ACTIVE:
            self._state = State.FAULT

    def reset(self) -> None:
        """Application reset (NMT reset node): back to NOT READY TO SWITCH ON."""
        self._state = State.NOT_READY_TO_SWITCH_ON
        self._controlword = 0
