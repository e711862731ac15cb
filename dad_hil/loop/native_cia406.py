"""Native drives with a CiA 406 load encoder (``profile: native``, ``load_encoder.profile: cia406``).

:class:`EncoderDrives` is :class:`~dad_hil.loop.drives.Drives` (the DBC protocol, its start-up,
shutdown and safety rules) plus the encoder, as the ODrive loop has it (:mod:`dad_hil.loop.cia406`):

* start-up: the encoder first, by the expedited SDO exchange (no notifier thread runs in the
  native loop), with 0x1019 = 240 so that it takes the native SYNC and its counter byte; then the
  drives as always. A missing or wrong encoder is refused before any drive is enabled;
* the cycle: the encoder's TPDO1 (0x6004, UNSIGNED32) on the native SYNC is the load angle in
  place of drive 1's FEEDBACK load field: drive 1's feedback of the cycle is complete once both
  its FEEDBACK (cycle field = this SYNC's) and a TPDO1 received after this SYNC left are in, one
  :class:`~dad_hil.wire.protocol.FeedbackFrame` as the controller's collection expects. Drive
  2's load field is not read (0, as a CiA 402 drive without TPDO2); the law reads drive 1's;
* safety: the encoder's EMCY, a heartbeat out of OPERATIONAL or none for 3 periods stop the run
  naming the encoder; the stale rules are the native ones (its TPDO missing counts as drive 1's
  feedback missing);
* shutdown: the drives' (zero, DISABLE), then NMT pre-operational to the encoder.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import can

from dad_hil.config import Config
from dad_hil.errors import DadHilError
from dad_hil.loop import cia406
from dad_hil.loop.drives import Drives, FeedbackCheck
from dad_hil.transport.link import Link
from dad_hil.wire.protocol import FeedbackFrame, Protocol, Unwrapper

if TYPE_CHECKING:
    from dad_hil.loop.controller import LoopStats

__all__ = ["HEARTBEAT_TIMEOUT_PERIODS", "EncoderDrives"]

HEARTBEAT_TIMEOUT_PERIODS = 3
"""The encoder is lost after this many of its heartbeat periods without one (counted in slots)."""


class EncoderDrives(Drives):
    """The native drives and the CiA 406 load encoder over ``link`` (see the module docstring).

    Also the cycle's frame builder (``sync``, ``setpoint``, ``current_lsb_a``): the SYNC is the
    protocol's, noted here so that a TPDO1 is judged against the time it left.
    """

    def __init__(self, cfg: Config, link: Link, proto: Protocol, stats: LoopStats, *, lockstep: bool) -> None:
        super().__init__(cfg, link, proto, stats)
        enc = cfg.load_encoder
        for cob in (0x080 + enc.node_id, 0x180 + enc.node_id, 0x580 + enc.node_id, 0x700 + enc.node_id):
            if proto.kind_of(cob) is not None:
                raise DadHilError(
                    f"{cia406.who(enc.node_id)}: its id 0x{cob:03X} is one of the native protocol's;"
                    " choose another load_encoder.node_id"
                )
        # Drive 1's load is the encoder's UNSIGNED32 (32-bit wrap), drive 2's load field unread.
        self._check = FeedbackCheck(
            cfg,
            stats,
            lambda n: f"{self.names[n]} (node {n})",
            "no fresh feedback",
            lambda: (Unwrapper(32), proto.motor_unwrapper()),
            (32, proto.motor_position_bits),
        )
        self.counts = self._check.counts
        self.lockstep = lockstep
        self.encoder = enc.node_id
        beat_slots = max(1, round(cfg.firmware.heartbeat_s / cfg.control.period_s))
        timeout = cfg.realtime.startup_timeout_s
        sdo = cia406.ExpeditedSdo(link, enc.node_id, timeout, self._wait)
        self.frames = cia406.EncoderFrames(enc.node_id, HEARTBEAT_TIMEOUT_PERIODS * beat_slots, sdo)
        self._cyclic = False
        self._cyc = 0
        self._slot = -1
        self._sync_msg = proto.sync(0)  # this cycle's SYNC, time-stamped by the link when sent
        self._first: FeedbackFrame | None = None  # drive 1's FEEDBACK of this cycle, waiting for the TPDO1

    # --- the cycle's frames (the protocol's) -------------------------------------------------------

    @property
    def current_lsb_a(self) -> float:
        """The protocol's setpoint resolution."""
        return self.proto.current_lsb_a

    def sync(self, counter: int) -> can.Message:
        """The native SYNC of ``counter`` (slot mod 256); frames after it belong to its cycle."""
        self._slot = counter if self._slot < 0 else self._slot + (((counter - self._slot) & 0xFF) or 1)
        self._cyc = counter & 0xF
        self._first = None
        self.frames.new_cycle()
        msg = self.proto.sync(counter)
        self._sync_msg = msg
        return msg

    def setpoint(self, node: int, current_a: float, cycle: int) -> can.Message:
        """The protocol's SETPOINT."""
        return self.proto.setpoint(node, current_a, cycle)

    # --- received frames -----------------------------------------------------------------------------

    def classify(self, msg: can.Message) -> Any:
        """As :meth:`Drives.classify`, plus the encoder's frames; in the cycle, drive 1's
        feedback only once its FEEDBACK and the encoder's TPDO1 of this cycle are both in."""
        kind = self.frames.route(msg)
        if kind is not None:
            stamp = None if self.lockstep else self._sync_msg.timestamp
            enc = self.frames
            before = enc.malformed, enc.stale
            fresh = enc.take(kind, msg, cyclic=self._cyclic, slot=max(self._slot, 0), sync_stamp=stamp)
            self.stats.malformed_frames += enc.malformed - before[0]
            self.stats.stale_feedback += enc.stale - before[1]
            return self._complete() if fresh else None
        parsed = super().classify(msg)
        if not self._cyclic or not isinstance(parsed, FeedbackFrame) or parsed.cycle != self._cyc:
            return parsed  # a FEEDBACK of another cycle: the collection counts it stale
        if parsed.node != self.nodes[0]:
            return dataclasses.replace(parsed, load_counts=0)
        self._first = parsed
        return self._complete()

    def _complete(self) -> FeedbackFrame | None:
        """Drive 1's feedback of this cycle with the encoder's load angle, once both are in."""
        first, position = self._first, self.frames.position
        if first is None or position is None:
            return None
        self._first = None
        return dataclasses.replace(first, load_counts=position)

    def take_feedback(self, fb: dict[int, FeedbackFrame]) -> bool:
        """:meth:`Drives.take_feedback` after the encoder's heartbeat check."""
        self.frames.check(max(self._slot, 0))
        return super().take_feedback(fb)

    # --- start-up and shutdown -----------------------------------------------------------------------

    def _wait(self, timeout: float, done: Callable[[], bool]) -> bool:
        """Receive through :meth:`classify` until ``done()`` or ``timeout``; True when done."""
        clock = self.link.clock
        end = clock() + timeout
        while not done():
            left = end - clock()
            if left <= 0:
                return False
            msg = self.link.recv(left)
            if msg is not None:
                self.classify(msg)
        return True

    def startup(self, clear_faults: bool = False) -> None:
        """The encoder by SDO (:func:`dad_hil.loop.cia406.configure_encoder`), then the drives."""
        assert self.frames.sdo is not None
        cia406.configure_encoder(self.cfg, self.link, self.frames.sdo)
        super().startup(clear_faults)
        self._cyclic = True

    def shutdown(self) -> dict[str, str]:
        """The drives' shutdown, then NMT pre-operational to the encoder (no more TPDOs); never raises."""
        self._cyclic = False
        outcome = super().shutdown()
        cia406.stop_encoder(self.cfg, self.link)
        return outcome
