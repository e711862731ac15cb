"""The CiA 406 load encoder's start-up, one sequence for every drive profile that has it.

``load_encoder.profile: cia406`` puts a CANopen absolute rotary encoder on the load shaft; the
law reads its position value 0x6004 (UNSIGNED32, TPDO1 on every SYNC) instead of a drive-side
object. :func:`configure_encoder` is its start-up, whoever the master is; the SDO exchange is
the caller's (:class:`SdoPort`): the ODrive loop's own expedited exchange through its link
(:mod:`dad_hil.loop.odrive_startup`: no notifier thread runs there), the CiA 402 master's
canopen client (:mod:`dad_hil.loop.cia402_master`, whose notifier runs during the start-up).
Refusals are one line naming the encoder (:func:`who`) and the object.
"""

from __future__ import annotations

from typing import Final, Protocol

import can

from dad_hil.config import Config
from dad_hil.errors import SafetyStop
from dad_hil.transport.link import Link
from dad_hil.wire.cia402 import ENCODER_POSITION_VALUE

__all__ = [
    "DEVICE_PROFILE_406",
    "POSITION_VALUE",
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
    nmt(link, _NMT_START, n)


def stop_encoder(cfg: Config, link: Link) -> None:
    """NMT pre-operational to the encoder: no more TPDOs (the shutdown's; never raises)."""
    if cfg.load_encoder.present:
        try:
            nmt(link, _NMT_PRE_OPERATIONAL, cfg.load_encoder.node_id)
        except Exception:  # never raises: the drives' shutdown matters more
            return
