"""The emulated rig as standard CANopen: two CiA 402 servo drives (cyclic synchronous torque).

Each drive is a CANopen slave (a ``canopen.LocalNode`` with ``config/cia402_drive.eds``, device
type 0x00020192: CiA 402, servo drive) so any CANopen master can drive the emulated rig, not only
dad-hil's own DBC protocol. :class:`Cia402Rig` puts the two drives and the rig physics on one
python-can bus in lockstep with the master's SYNC (one control period per SYNC).

What a master must do
---------------------
1. Wait for the boot-up message (0x700 + id, data 00); the drive is then NMT PRE-OPERATIONAL and
   sends its heartbeat every 0x1017 ms (default 100).
2. Optionally configure by SDO (0x600 + id / 0x580 + id): the PDO mappings with the CiA 301
   procedure (COB-ID bit 31 set, mapping sub 0 = 0, entries, sub 0 = n, COB-ID valid -- what
   ``canopen``'s ``PdoMap.save()`` does), RPDO deadlines (0x14xx sub 5, ms), the communication
   cycle period 0x1006 (µs; SYNC loss after 1.5 x), the heartbeats to consume (0x1016), the
   communication loss reaction 0x6007 (0 none, 1 fault (default), 2 disable voltage, 3 quick stop).
3. Write 0x6060 = 10 (cyclic synchronous torque; anything but 10 and 0 is refused with SDO abort
   0x06090030, or ignored when it comes by RPDO, and 0x6061 keeps its value).
4. NMT start (OPERATIONAL): PDOs only flow in OPERATIONAL.
5. Walk the CiA 402 state machine with the controlword 0x6040 (SDO or RPDO): 0x06 shutdown ->
   READY TO SWITCH ON, 0x07 switch on -> SWITCHED ON, 0x0F enable operation -> OPERATION ENABLED.
   canopen's ``BaseNode402.state = 'OPERATION ENABLED'`` does exactly this.
6. Every cycle: RPDO (target torque 0x6071 in per mille of 0x6076, and the controlword), then
   SYNC (0x080). At each SYNC the drive applies the RPDOs received since the previous one and
   answers with its TPDOs (statusword, sensors latched at that SYNC).
7. On FAULT (statusword & 0x4F == 0x08; EMCY 0x80 + id gives the cause, also in 0x603F): clear
   the cause, then fault reset = controlword bit 7 from 0 to 1 (e.g. 0x00 then 0x80) -> SWITCH ON
   DISABLED and EMCY "error reset"; walk up again from step 5.

Objects offered
---------------
* 0x1000 device type, 0x1001 error register, 0x1018 identity, 0x1005 COB-ID SYNC (0x80, ro),
  0x1006 communication cycle period, 0x1016 consumer heartbeat (2 entries), 0x1017 producer
  heartbeat.
* 4 RPDOs (0x1400-3 / 0x1600-3) and 4 TPDOs (0x1800-3 / 0x1A00-3), 8 entries each. Defaults:
  RPDO1 (0x200 + id, type 1) = controlword + target torque; RPDO2 (0x300 + id, disabled) = modes
  of operation; TPDO1 (0x180 + id, type 1) = statusword + torque actual + modes display; TPDO2
  (0x280 + id, type 1) = position actual + additional position actual 1.
* 0x6007 abort connection option code, 0x603F error code, 0x6040 controlword, 0x6041 statusword,
  0x605A quick stop option code (6: torque off, stay in QUICK STOP ACTIVE), 0x6060 / 0x6061 modes
  of operation (display), 0x6064 position actual value (own motor encoder, counts), 0x6071 target
  torque and 0x6077 torque actual value (INTEGER16, per mille of 0x6076), 0x6076 motor rated
  torque (mN·m: K_t x current limit, so 1000 per mille is the current limit), 0x60E4:1 additional
  position actual value (the load encoder, counts), 0x6502 supported drive modes (bit 9: CST).

EMCY codes: 0x8130 heartbeat lost, 0x8100 SYNC lost, 0x8250 RPDO timeout, 0x8210 RPDO too short,
0x0000 error reset. Statusword extras: bit 9 remote, bit 12 following the target torque (CST in
OPERATION ENABLED), bit 11 internal limit (the current limit clamps the torque).

Modules: :mod:`.statemachine` (CiA 402 states), :mod:`.drive` (the drive's application logic),
:mod:`.supervision` (deadlines), :mod:`.pdo` (the slave's PDO engine), :mod:`.slave` (the
CANopen node), :mod:`.rig` (the lockstep harness with the physics), :mod:`.objects` (numbers).
Like the rest of :mod:`firmware_model`, nothing here imports the control law.
"""

from firmware_model.cia402.drive import Cia402Drive
from firmware_model.cia402.objects import eds_path
from firmware_model.cia402.rig import Cia402Rig
from firmware_model.cia402.slave import Cia402Slave
from firmware_model.cia402.statemachine import State, StateMachine

__all__ = ["Cia402Drive", "Cia402Rig", "Cia402Slave", "State", "StateMachine", "eds_path"]
