"""Object indices, codes and the EDS location of the emulated CiA 402 drive, in one place.

The numbers are the CiA 301 / CiA 402 ones (EMCY codes, SDO abort codes, statusword bits) so the
other modules read as the standards do; the EDS itself is ``config/cia402_drive.eds``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Final

from dad_hil.config import shipped_file

__all__ = [
    "ABORT_GENERAL_PARAMETER",
    "ABORT_MAP_LENGTH",
    "ABORT_NOT_MAPPABLE",
    "ABORT_UNSUPPORTED_ACCESS",
    "ABORT_VALUE_RANGE",
    "EMCY_HEARTBEAT",
    "EMCY_RPDO_LENGTH",
    "EMCY_RPDO_TIMEOUT",
    "EMCY_SYNC_TIMEOUT",
    "ERR_REG_COMMUNICATION",
    "ERR_REG_GENERIC",
    "MODE_CST",
    "MODE_NONE",
    "SUPPORTED_DRIVE_MODES",
    "eds_path",
]

# --- CiA 301 communication objects ------------------------------------------------------------
DEVICE_TYPE: Final = 0x1000
ERROR_REGISTER: Final = 0x1001
COMM_CYCLE_PERIOD: Final = 0x1006
CONSUMER_HEARTBEAT: Final = 0x1016
PRODUCER_HEARTBEAT: Final = 0x1017
RPDO_COMM: Final = 0x1400
RPDO_MAP: Final = 0x1600
TPDO_COMM: Final = 0x1800
TPDO_MAP: Final = 0x1A00
N_PDO: Final = 4
"""RPDOs and TPDOs the EDS offers (each mapping holds up to 8 objects, 64 bits)."""
MAX_MAPPED: Final = 8

SYNC_COB_ID: Final = 0x080
NMT_COB_ID: Final = 0x000
HEARTBEAT_BASE: Final = 0x700

# --- CiA 402 objects --------------------------------------------------------------------------
ABORT_CONNECTION_OPTION: Final = 0x6007
ERROR_CODE: Final = 0x603F
CONTROLWORD: Final = 0x6040
STATUSWORD: Final = 0x6041
MODES_OF_OPERATION: Final = 0x6060
MODES_DISPLAY: Final = 0x6061
POSITION_ACTUAL: Final = 0x6064
TARGET_TORQUE: Final = 0x6071
MOTOR_RATED_TORQUE: Final = 0x6076
TORQUE_ACTUAL: Final = 0x6077
ADDITIONAL_POSITION: Final = 0x60E4
SUPPORTED_MODES: Final = 0x6502

MODE_NONE: Final = 0
MODE_CST: Final = 10
"""Cyclic synchronous torque, the only operating mode this drive has."""
SUPPORTED_DRIVE_MODES: Final = 1 << 9
"""0x6502: bit 9 = cyclic synchronous torque (bit n-1 for mode n)."""

# --- EMCY error codes (CiA 301) and error register bits ---------------------------------------
EMCY_SYNC_TIMEOUT: Final = 0x8100
"""Communication, generic: no SYNC within 1.5 x 0x1006 (the code CANopenNode uses for it)."""
EMCY_HEARTBEAT: Final = 0x8130
"""Life guard or heartbeat error: a node of 0x1016 fell silent."""
EMCY_RPDO_LENGTH: Final = 0x8210
"""PDO not processed due to length error (an RPDO shorter than its mapping)."""
EMCY_RPDO_TIMEOUT: Final = 0x8250
"""RPDO timeout: the RPDO's event timer (0x14xx sub 5, deadline monitoring) expired."""
ERR_REG_GENERIC: Final = 0x01
ERR_REG_COMMUNICATION: Final = 0x10

# --- SDO abort codes (CiA 301) ----------------------------------------------------------------
ABORT_UNSUPPORTED_ACCESS: Final = 0x06010000
ABORT_NOT_MAPPABLE: Final = 0x06040041
ABORT_MAP_LENGTH: Final = 0x06040042
ABORT_GENERAL_PARAMETER: Final = 0x06040043
ABORT_VALUE_RANGE: Final = 0x06090030


def eds_path() -> Path:
    """Path of ``cia402_drive.eds`` (:func:`dad_hil.config.shipped_file`)."""
    return shipped_file("cia402_drive.eds")
