"""The CiA 406 load encoder's start-up, one sequence for every drive profile that has it.

``load_encoder.profile: cia406`` puts a CANopen absolute rotary encoder on the load shaft; the
law reads its position value 0x6004 (UNSIGNED32, TPDO1 on every SYNC) instead of a drive-side
object. :func:`configure_encoder` is its start-up, whoever the master is; the SDO exchange is
the caller's (:class:`SdoPort`): the ODrive loop's own expedited exchange through its link
(:mod:`dad_hil.loop.odrive_startup`: no notifier thread runs there), the CiA 402 master's
canopen client (:mod:`dad_hil.loop.cia402_master`, whose notifier runs during the start-up).
Refusals are one line naming the encoder (:func:`who`) and the object.

The masters without a notifier (odrive, native) lend it :class:`ExpeditedSdo` and watch its
cyclic frames with :class:`EncoderFrames` (TPDO1 = this cycle's load angle, EMCY and heartbeat
-> a safety stop naming the encoder). The native SYNC carries a 1-byte counter: CiA 301 lets a
consumer take a SYNC with data only when its 0x1019 (synchronous counter overflow) is > 0, so
with ``profile: native`` the start-up writes 0x1019 = :data:`SYNC_COUNTER_OVERFLOW` (TPDO1 is
transmission type 1 and has no sync start value: the counter's value is not used, only its length).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Final, Protocol

import can

from dad_hil.config import Config, DriveProfile
from dad_hil.errors import SafetyStop
from dad_hil.transport.link import Link
from dad_hil.wire.cia402 import ENCODER_POSITION_VALUE

__all__ = [
    "DEVICE_PROFILE_406",
    "POSITION_VALUE",
    "SYNC_COUNTER_OVERFLOW",
    "EncoderFrames",
    "ExpeditedSdo",
    "SdoPort",
    "configure_encoder",
    "nmt",
    "stop_encoder",
    "who",
]

DEVICE_PROFILE_406: Final = 406
POSITION_VALUE: Final = ENCODER_POSITION_VALUE
"""Position value, UNSIGNED32: read as such; the 32-bit unwrapper places the first reading at
the count congruent to it nearest 0, so a load just below the encoder's zero reads -1, -2 ..."""
UNITS_PER_REV: Final = 0x6001
SYNC_COUNTER_OVERFLOW_INDEX: Final = 0x1019
SYNC_COUNTER_OVERFLOW: Final = 240
"""0x1019 with the native SYNC (1-byte counter): the largest value CiA 301 allows (2..240)."""
_NMT_PRE_OPERATIONAL: Final = 0x80
_NMT_START: Final = 0x01


class SdoPort(Protocol):
    """The SDO client a master lends the encoder's start-up (each call refuses in one line that
    names the object as :func:`dad_hil.wire.cia402.object_label` does)."""

    def upload(self, index: int, sub: int, what: str) -> int:
        """The value of ``index:sub`` (``what`` names it in a refusal)."""
        ...

    def download(self, index: int, sub: int, value: int, size: int, what: str) -> None:
        """Write ``value`` (``size`` bytes) to ``index:sub``."""
        ...


def who(node_id: int) -> str:
    """'load encoder (CiA 406 node 16)': how every message names it."""
    return f"load encoder (CiA 406 node {node_id})"


def nmt(link: Link, command: int, node_id: int) -> bool:
    """Send NMT ``command`` to ``node_id`` through ``link``; False when the frame was refused."""
    return link.send(can.Message(arbitration_id=0x000, data=bytes((command, node_id)), is_extended_id=False))


def configure_encoder(cfg: Config, link: Link, sdo: SdoPort) -> None:
    """The CiA 406 load encoder by SDO: NMT pre-operational; 0x1000 profile 406; 0x6001 = the
    configured counts per turn; TPDO1 = 0x6004 position value, transmission type 1 (every SYNC);
    0x1017 producer heartbeat = ``firmware.heartbeat_s``; NMT operational."""
    enc = cfg.load_encoder
    n = enc.node_id
    nmt(link, _NMT_PRE_OPERATIONAL, n)
    device = sdo.upload(0x1000, 0, "device type")
    if device & 0xFFFF != DEVICE_PROFILE_406:
        raise SafetyStop(
            f"{who(n)}: device type 0x1000 = 0x{device:08X} is device profile"
            f" {device & 0xFFFF}, not CiA 406 (an encoder); start-up refused"
        )
    cpr = enc.counts_per_turn or cfg.rig.sensors.load_encoder_cpr
    units = sdo.upload(UNITS_PER_REV, 0, "measuring units per revolution")
    if units != cpr:
        raise SafetyStop(
            f"{who(n)}: measuring units per revolution 0x6001 = {units}, the config says {cpr}; start-up refused"
        )
    for index, sub, value, size, what in (
        (0x1800, 1, 0x80000180 + n, 4, "TPDO1 COB-ID"),  # invalid while it is mapped
        (0x1A00, 0, 0, 1, "TPDO1 mapping"),
        (0x1A00, 1, POSITION_VALUE << 16 | 0x20, 4, "TPDO1 mapping"),  # 0x6004 position value, 32 bits
        (0x1A00, 0, 1, 1, "TPDO1 mapping"),
        (0x1800, 2, 1, 1, "TPDO1 transmission type"),  # synchronous, every SYNC
        (0x1800, 1, 0x180 + n, 4, "TPDO1 COB-ID"),
        (0x1017, 0, round(cfg.firmware.heartbeat_s * 1000), 2, "producer heartbeat time"),
    ):
        sdo.download(index, sub, value, size, what)
    if cfg.profile is DriveProfile.NATIVE:  # its SYNC has a counter byte (module docstring)
        what = "synchronous counter overflow value"
        sdo.download(SYNC_COUNTER_OVERFLOW_INDEX, 0, SYNC_COUNTER_OVERFLOW, 1, what)
    nmt(link, _NMT_START, n)


def stop_encoder(cfg: Config, link: Link) -> None:
    """NMT pre-operational to the encoder: no more TPDOs (the shutdown's; never raises)."""
    if cfg.load_encoder.present:
        try:
            nmt(link, _NMT_PRE_OPERATIONAL, cfg.load_encoder.node_id)
        except Exception:  # never raises: the drives' shutdown matters more
            return


class ExpeditedSdo:
    """An :class:`SdoPort` of expedited transfers over ``link`` for a master with no notifier
    thread: the request goes out, ``wait(timeout, done)`` receives (the master's own receive,
    which hands the encoder's SDO answers to :meth:`answered`) until the answer is in."""

    def __init__(
        self, link: Link, node_id: int, timeout_s: float, wait: Callable[[float, Callable[[], bool]], bool]
    ) -> None:
        self.link, self.node_id, self.timeout_s, self.wait = link, node_id, timeout_s, wait
        self.answer: bytes | None = None
        """The encoder's latest SDO answer (0x580 + node)."""

    def answered(self, data: bytes) -> None:
        """An SDO answer from the encoder arrived."""
        self.answer = bytes(data)

    def _exchange(self, request: bytes, what: str) -> bytes:
        """One expedited exchange; the answer, or a one-line refusal naming the encoder."""
        from dad_hil.wire.cia402 import sdo_abort_text

        n = self.node_id
        self.answer = None
        self.link.send(can.Message(arbitration_id=0x600 + n, data=request, is_extended_id=False))
        if not self.wait(self.timeout_s, lambda: self.answer is not None):
            raise SafetyStop(f"{who(n)}: no SDO answer for {what}; is it on this bus?")
        answer = self.answer or b""
        if answer[:1] == b"\x80":
            code = int.from_bytes(answer[4:8], "little")
            raise SafetyStop(
                f"{who(n)}: {what}: SDO abort 0x{code:08X} ({sdo_abort_text(code)}); start-up refused"
            )
        return answer

    def upload(self, index: int, sub: int, what: str) -> int:
        """Initiate upload of ``index:sub``; its expedited data."""
        from dad_hil.wire.cia402 import object_label

        request = bytes((0x40, index & 0xFF, index >> 8, sub, 0, 0, 0, 0))
        return int.from_bytes(self._exchange(request, object_label(what, index, sub))[4:8], "little")

    def download(self, index: int, sub: int, value: int, size: int, what: str) -> None:
        """Expedited download of ``size`` bytes of ``value`` to ``index:sub``."""
        from dad_hil.wire.cia402 import object_label

        command = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]
        payload = value.to_bytes(size, "little") + bytes(4 - size)
        self._exchange(
            bytes((command, index & 0xFF, index >> 8, sub)) + payload, object_label(what, index, sub)
        )


class EncoderFrames:
    """The encoder's frames in the cycle of a master without canopen (odrive, native).

    :meth:`route` tells its frames (TPDO1, EMCY, heartbeat, SDO answer); :meth:`take` acts on
    one: a TPDO1 received after this cycle's SYNC left is the cycle's :attr:`position`, an EMCY
    with a code or a heartbeat out of OPERATIONAL stops the run, an SDO answer goes to ``sdo``.
    :meth:`check` stops the run when its heartbeat was not heard for ``beat_limit`` slots.
    """

    def __init__(self, node_id: int, beat_limit: int, sdo: ExpeditedSdo | None = None) -> None:
        from dad_hil.loop.cia402 import HeartbeatConsumer

        self.node_id, self.sdo = node_id, sdo
        self.beats = HeartbeatConsumer([node_id], beat_limit)
        self.routes = {0x180 + node_id: "tpdo", 0x080 + node_id: "emcy", 0x700 + node_id: "heartbeat"}
        self.routes[0x580 + node_id] = "sdo"
        self.position: int | None = None
        """This cycle's 0x6004 (UNSIGNED32), None until its TPDO1 came (:meth:`new_cycle`)."""
        self.malformed = 0
        self.stale = 0

    def route(self, msg: can.Message) -> str | None:
        """The kind of the encoder's frame ``msg``, or None (not the encoder's)."""
        if msg.is_remote_frame or msg.is_extended_id:
            return None
        return self.routes.get(msg.arbitration_id)

    def new_cycle(self) -> None:
        """A SYNC left: the next TPDO1 is the new cycle's."""
        self.position = None

    def take(self, kind: str, msg: can.Message, *, cyclic: bool, slot: int, sync_stamp: float | None) -> bool:
        """Act on the encoder's frame ``msg`` of ``kind`` (class docstring) in ``slot``; True when
        it was this cycle's position value. ``sync_stamp``: when this cycle's SYNC left (None: no
        check by time, lockstep). Unusable TPDOs are counted in :attr:`malformed` / :attr:`stale`."""
        data, n = bytes(msg.data), self.node_id
        if kind == "sdo":
            if self.sdo is not None:
                self.sdo.answered(data)
        elif kind == "tpdo" and cyclic:
            if len(data) < 4:
                self.malformed += 1
            elif sync_stamp is not None and msg.timestamp < sync_stamp:
                self.stale += 1  # received before this cycle's SYNC left
            else:
                # 0x6004 is UNSIGNED32 (CiA 406); the 32-bit unwrapper places the first reading at the
                # count congruent to it nearest 0, so a load below its zero (2^32 - 1 ...) reads as -1 ...
                self.position = int.from_bytes(data[:4], "little")
                return True
        elif kind == "emcy" and len(data) >= 3 and data[0] | data[1] << 8:
            raise SafetyStop(
                f"{who(n)} sent EMCY 0x{data[0] | data[1] << 8:04X}, error register 0x{data[2]:02X}; stopped the rig"
            )
        elif kind == "heartbeat" and cyclic and data:
            self.beats.heard(n, slot)
            if data[0] != 0x05:
                raise SafetyStop(
                    f"{who(n)} left NMT OPERATIONAL (heartbeat 0x{data[0]:02X}); stopped the rig"
                )
        return False

    def check(self, slot: int) -> None:
        """SafetyStop when the encoder's heartbeat was not heard for more than the limit."""
        quiet = self.beats.silent(slot)
        if quiet is not None:
            raise SafetyStop(
                f"{who(self.node_id)} sent no heartbeat for {quiet[1]} cycles (limit {self.beats.limit}); stopped the rig"
            )
