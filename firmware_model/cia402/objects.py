"""Object indices, codes and the EDS location of the emulated CiA 402 drive, in one place.

The numbers are the CiA 301 / CiA 402 ones (EMCY codes, SDO abort codes, statusword bits) so the
other modules read as the standards do; the EDS itself is ``config/cia402_drive.eds``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Final

from dad_hil.config import shipped_file
from dad_hil.wire.cia402 import (  # one set of numbers for both sides of the bus
    ABORT_CONNECTION_OPTION as ABORT_CONNECTION_OPTION,
)
from dad_hil.wire.cia402 import ADDITIONAL_POSITION as ADDITIONAL_POSITION
from dad_hil.wire.cia402 import COMM_CYCLE_PERIOD as COMM_CYCLE_PERIOD
from dad_hil.wire.cia402 import CONTROLWORD as CONTROLWORD
from dad_hil.wire.cia402 import CST_SUPPORTED_BIT
from dad_hil.wire.cia402 import DEVICE_TYPE as DEVICE_TYPE
from dad_hil.wire.cia402 import EMCY_HEARTBEAT as EMCY_HEARTBEAT
from dad_hil.wire.cia402 import EMCY_RPDO_LENGTH as EMCY_RPDO_LENGTH
from dad_hil.wire.cia402 import EMCY_RPDO_TIMEOUT as EMCY_RPDO_TIMEOUT
from dad_hil.wire.cia402 import EMCY_SYNC_TIMEOUT as EMCY_SYNC_TIMEOUT
from dad_hil.wire.cia402 import ERROR_CODE as ERROR_CODE
from dad_hil.wire.cia402 import HEARTBEAT_BASE as HEARTBEAT_BASE
from dad_hil.wire.cia402 import MODE_CST as MODE_CST
from dad_hil.wire.cia402 import MODES_DISPLAY as MODES_DISPLAY
from dad_hil.wire.cia402 import MODES_OF_OPERATION as MODES_OF_OPERATION
from dad_hil.wire.cia402 import MOTOR_RATED_TORQUE as MOTOR_RATED_TORQUE
from dad_hil.wire.cia402 import POSITION_ACTUAL as POSITION_ACTUAL
from dad_hil.wire.cia402 import STATUSWORD as STATUSWORD
from dad_hil.wire.cia402 import SUPPORTED_MODES as SUPPORTED_MODES
from dad_hil.wire.cia402 import SYNC_COB_ID as SYNC_COB_ID
from dad_hil.wire.cia402 import TARGET_TORQUE as TARGET_TORQUE
from dad_hil.wire.cia402 import TORQUE_ACTUAL as TORQUE_ACTUAL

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
ERROR_REGISTER: Final = 0x1001
CONSUMER_HEARTBEAT: Final = 0x1016
PRODUCER_HEARTBEAT: Final = 0x1017
RPDO_COMM: Final = 0x1400
RPDO_MAP: Final = 0x1600
TPDO_COMM: Final = 0x1800
TPDO_MAP: Final = 0x1A00
N_PDO: Final = 4
"""RPDOs and TPDOs the EDS offers (each mapping holds up to 8 objects, 64 bits)."""
MAX_MAPPED: Final = 8

NMT_COB_ID: Final = 0x000

# --- CiA 402 objects: the master's numbers (dad_hil.wire.cia402), re-exported here --------------

MODE_NONE: Final = 0
SUPPORTED_DRIVE_MODES: Final = CST_SUPPORTED_BIT
"""0x6502's value: cyclic synchronous torque only (bit n-1 for mode n)."""

# --- EMCY error codes (CiA 301): dad_hil.wire.cia402's, whose table also gives their meanings --
# --- and the error register bits ------------------------------------------------------------------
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
