"""An emulated CiA 406 absolute rotary encoder on the load shaft (``load_encoder.profile: cia406``),
hosted by the ODrive rig (:mod:`firmware_model.odrive.rig`), the CiA 402 rig
(:mod:`firmware_model.cia402.rig`) and the native emulator (:mod:`firmware_model.emulator`).

:class:`Cia406Encoder` is a ``canopen`` LocalNode built from its EDS (``config/cia406_encoder.eds``
by default): the master configures it by SDO -- canopen's own SDO server answers from the object
dictionary -- and the encoder acts on what was written:

* NMT (0x000): start -> OPERATIONAL, enter pre-operational / stop / resets as CiA 301 says;
  boot-up (0x700 + node, data 00) when it is built;
* SYNC (0x080): in OPERATIONAL, with TPDO1 valid (0x1800:1 bit 31 clear), synchronous (0x1800:2
  in 1..240, every SYNC here) and mapping 0x6004 (0x1A00:1 = 0x60040020), it latches the load
  angle as whole counts of 0x6001 per revolution into 0x6004 and sends TPDO1 (4 bytes); a SYNC
  with a counter byte (native) only with 0x1019 > 0, else EMCY 0x8240 (CiA 301's "unexpected
  SYNC data length") and no TPDO;
* heartbeat: every 0x1017 ms (0 = none) on the clock the rig gives it.

The ODrive rig feeds it in the rig's own thread (:meth:`Cia406Encoder.handle`; canopen's
``Network.notify`` dispatches a frame to the SDO server synchronously; no notifier thread), so a
lockstep run stays deterministic. The CiA 402 rig gives it its own ``canopen.Network`` instead,
whose notifier thread serves the SDO and calls the rig's NMT and SYNC handlers, which pass them
on (:meth:`Cia406Encoder.nmt`, :meth:`Cia406Encoder.sync`).
"""

from __future__ import annotations

import contextlib
import math
import struct
from typing import Any, Final

import can
import canopen

from dad_hil.config import Config

__all__ = ["Cia406Encoder"]

POSITION_VALUE: Final = 0x6004
UNITS_PER_REV: Final = 0x6001
PRODUCER_HEARTBEAT: Final = 0x1017
TPDO1_COMM: Final = 0x1800
TPDO1_MAP: Final = 0x1A00
SYNC_OVERFLOW: Final = 0x1019
_MAPPED_POSITION: Final = 0x60040020
_NMT_STATES: Final = {"OPERATIONAL": 0x05, "PRE-OPERATIONAL": 0x7F, "STOPPED": 0x04}
_U32 = struct.Struct("<I")


def _no_thread(*_args: object) -> None:
    """Stands in for canopen's heartbeat producer thread (the rig's clock beats instead)."""


class Cia406Encoder:
    """The encoder as a LocalNode on ``bus`` (see the module docstring)."""

    def __init__(self, cfg: Config, bus: can.BusABC, network: canopen.Network | None = None) -> None:
        enc = cfg.load_encoder
        self.node_id = enc.node_id
        # Without ``network``, one of its own that sends through ``bus``, fed by handle().
        self.network = canopen.Network(bus) if network is None else network
        self.node = canopen.LocalNode(enc.node_id, str(enc.eds_path))
        self.network.add_node(self.node)
        # canopen's NMT slave would start its own heartbeat thread (wall clock, its own state byte)
        # when the master writes 0x1017; the encoder beats on the rig's clock instead (poll()).
        for name in ("start_heartbeat", "stop_heartbeat", "update_heartbeat"):
            setattr(self.node.nmt, name, _no_thread)
        cpr = enc.counts_per_turn or cfg.rig.sensors.load_encoder_cpr
        self.node.set_data(UNITS_PER_REV, 0, cpr.to_bytes(4, "little"))
        self.own_ids = frozenset((0x000, 0x600 + enc.node_id))
        """The ids it receives besides SYNC: NMT and its SDO requests."""
        self.state = "PRE-OPERATIONAL"
        self.tpdos = 0
        self.emcys = 0
        self.heartbeats = 0
        self._next_beat: float | None = None
        self._length_error = False  # EMCY 0x8240 sent since the last NMT start
        self._send(0x700 + enc.node_id, b"\x00")  # boot-up

    def _send(self, cob: int, data: bytes) -> None:
        with contextlib.suppress(can.CanError):  # a refused frame is lost, as on a bus; the master will tell
            self.network.send_message(cob, data)

    def _u(self, index: int, sub: int = 0) -> int:
        """An unsigned object's value from the object dictionary's data (as the master wrote it)."""
        return int.from_bytes(self.node.get_data(index, sub), "little")

    def handle(self, msg: can.Message, load_rad: float, now: float) -> bool:
        """One frame at ``now`` (the load angle then is ``load_rad``); True when it was the encoder's."""
        cob = msg.arbitration_id
        if cob == 0x000:
            return self.nmt(msg.data, now)
        if cob == 0x080:
            self.sync(load_rad)
            return False  # a SYNC is everyone's
        if cob == 0x600 + self.node_id:
            self.network.notify(cob, bytearray(msg.data), msg.timestamp)
            return True
        return False

    def nmt(self, data: bytes | bytearray, now: float) -> bool:
        """An NMT frame at ``now``; True when it was addressed to the encoder (or to all)."""
        if len(data) < 2 or data[1] not in (0, self.node_id):
            return False
        command = data[0]
        if command == 0x01:
            self.state = "OPERATIONAL"
            self._length_error = False
        elif command == 0x02:
            self.state = "STOPPED"
        elif command in (0x80, 0x81, 0x82):
            self.state = "PRE-OPERATIONAL"
        self._next_beat = now  # the producer starts (or restarts) at once
        return True

    def sync(self, load_rad: float, *, counter: bool = False) -> None:
        """A SYNC with the load at ``load_rad``: latch 0x6004 and send TPDO1 (module docstring).

        ``counter``: the SYNC carries a counter byte (the native one). CiA 301 takes that only
        with 0x1019 (synchronous counter overflow) > 0; otherwise the length is unexpected: EMCY
        0x8240 (once per NMT start) and no TPDO."""
        if self.state != "OPERATIONAL":
            return
        if counter and self._u(SYNC_OVERFLOW) == 0:
            if not self._length_error:
                self._length_error = True
                self.emcys += 1
                self._send(0x080 + self.node_id, bytes((0x40, 0x82, 0x11, 0, 0, 0, 0, 0)))
            return
        cob_id, trans = self._u(TPDO1_COMM, 1), self._u(TPDO1_COMM, 2)
        if cob_id & 0x80000000 or not 1 <= trans <= 240:
            return
        if self._u(TPDO1_MAP, 0) != 1 or self._u(TPDO1_MAP, 1) != _MAPPED_POSITION:
            return
        cpr = self._u(UNITS_PER_REV)
        counts = math.floor(load_rad * cpr / (2.0 * math.pi)) & 0xFFFFFFFF  # UNSIGNED32, wraps
        self.node.set_data(POSITION_VALUE, 0, _U32.pack(counts))
        self.tpdos += 1
        self._send(cob_id & 0x7FF, _U32.pack(counts))

    def restart_clock(self, t: float) -> None:
        """The rig's clock changed (a lockstep session's first tick): the next beat is at ``t``."""
        if self._next_beat is not None:
            self._next_beat = t

    def poll(self, now: float) -> None:
        """The heartbeat when due (0x1017 ms; 0 = none)."""
        period_ms = self._u(PRODUCER_HEARTBEAT)
        if period_ms <= 0 or self._next_beat is None or now < self._next_beat:
            if period_ms > 0 and self._next_beat is None:
                self._next_beat = now
            return
        self.heartbeats += 1
        self._send(0x700 + self.node_id, bytes((_NMT_STATES[self.state],)))
        self._next_beat = max(self._next_beat + period_ms / 1000.0, now)

    def report(self) -> dict[str, Any]:
        """State and counters."""
        return {
            "node_id": self.node_id,
            "nmt_state": self.state,
            "tpdos": self.tpdos,
            "heartbeats": self.heartbeats,
            "emcys": self.emcys,
        }
