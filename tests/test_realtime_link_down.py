"""The controller stops at once, with a line naming the bus, when its CAN interface goes down.

On SocketCAN, ``ip link set vcan0 down`` is reported once to each socket, by whichever of its next
``send`` or ``recv`` comes first, and every later ``send`` fails with ENETDOWN too. The recv side
always stopped the run; this pins the send side, which the kernel decides and a test on a real
vcan0 (``tests/socketcan/test_two_processes.py``) cannot choose. Here the bus's ``send`` fails the
way python-can's SocketCAN bus does (``CanOperationError`` with ``error_code`` ENETDOWN) after some
frames, in front of the real lockstep emulator on a virtual bus.
"""

from __future__ import annotations

import errno
from collections.abc import Callable
from typing import Any

import can
import pytest
from can.interfaces.virtual import VirtualBus

from dad_hil.config import Config
from dad_hil.errors import DadHilError, SafetyStop
from dad_hil.loop.controller import Controller, loop_link
from firmware_model.embedded import InlineEmulator


class _LinkGoesDown(VirtualBus):
    """A virtual bus whose sends fail like SocketCAN's on a downed link after ``up_for`` frames."""

    def __init__(self, channel: str, up_for: int) -> None:
        super().__init__(channel=channel, receive_own_messages=False)
        self.up_for = up_for
        self.refused = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.up_for <= 0:
            self.refused += 1
            # What python-can's SocketcanBus raises for sendmsg() -> ENETDOWN.
            raise can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN)
        self.up_for -= 1
        super().send(msg, timeout)


@pytest.fixture
def lockstep_cfg(cfg_with: Callable[..., Config]) -> Config:
    """100 Hz lockstep; the limits the old behaviour would have run into, stated explicitly."""
    return cfg_with(
        **{
            "control.period_s": 0.01,
            "control.velocity_filter_hz": 10.0,
            "realtime.stale_feedback_cycles": 10,
            "realtime.startup_timeout_s": 1.0,
        }
    )


def test_enetdown_on_send_stops_the_run_at_once_naming_the_bus(lockstep_cfg: Config, channel: str) -> None:
    """The first ENETDOWN from ``send`` ends the run with a DadHilError naming the bus.

    Not a SafetyStop "no fresh feedback from drive1" ``stale_feedback_cycles`` cycles later (each a
    lockstep feedback wait of its own), which is what retrying a downed link used to end in.
    """
    with InlineEmulator(lockstep_cfg, channel, lockstep=True) as emu:
        bus = _LinkGoesDown(channel, up_for=60)  # start-up and ~15 cycles, then down
        try:
            link = loop_link(bus, lockstep_cfg, name="test bus", service=emu.service)
            ctl = Controller(lockstep_cfg, link, lockstep=True)
            result = ctl.run(2.0)
        finally:
            bus.shutdown()
    error: Any = result.error
    assert isinstance(error, DadHilError) and not isinstance(error, SafetyStop), error
    assert str(error).startswith("test bus: Failed to transmit: Network is down"), error
    assert result.stop_reason == "error"
    stats = result.stats
    assert 0 < stats.cycles < 200
    # It stopped at the refused frame: no cycle went on without feedback.
    assert stats.missed_feedback == {"drive1": 0, "drive2": 0}
    # One refused frame in the loop, then the four of the shutdown (each tried once, none skipped).
    assert bus.refused == 5 and stats.tx_failures == 5
