"""The ODrive axes as the control loop sees them (``profile: odrive``, CAN Simple firmware 0.5.x).

:class:`OdriveDrives` stands where :class:`dad_hil.loop.drives.Drives` and
:class:`dad_hil.loop.cia402.Cia402Drives` stand, with the same duties and rules, and builds the
cycle's frames (docs/design.md §13 has the timing):

* start-up (:meth:`OdriveDrives.startup`), each step named in a refusal of one line naming the
  drive, its node id and the error: every axis's Heartbeat within ``realtime.startup_timeout_s``
  ("missing heartbeat"); an axis error in it is read out with Get_Motor_Error / Get_Encoder_Error
  and refused ("axis error at start"; ``--clear-faults`` sends Clear_Errors first); an axis not in
  IDLE is refused ("wrong axis state": another master, or a calibration running); then
  Set_Controller_Mode (TORQUE_CONTROL, PASSTHROUGH), Set_Axis_State CLOSED_LOOP_CONTROL, and a
  Heartbeat with CLOSED_LOOP_CONTROL and no error from each axis; while waiting, RTR frames keep
  the axes' watchdogs fed. Last, a zero Set_Input_Torque to each axis (in lockstep the first tick);
* the cycle: ODrive has no SYNC, so the controller's own schedule is the cycle and :meth:`sync`
  sends no frame (every :data:`~dad_hil.wire.odrive.IQ_POLL_CYCLES` cycles it sends the Get_Iq
  RTRs instead). Feedback is taken by arrival time: each axis's Get_Encoder_Estimates that came
  since the previous cycle took its own is this cycle's (one more in the same cycle is counted as
  a duplicate and left for the next); in real time an estimate received more than one period
  before this cycle began is stale. The position (float32 motor turns) becomes whole counts,
  ``round(turns · cpr)``; with no load encoder the load angle is motor 1's through the gear
  (:func:`~dad_hil.wire.odrive.load_counts_from_motor`, an approximation stated in the README).
  The cycle field of today's protocol becomes the controller's own cycle counter: a feedback is
  labelled with the cycle that took it, so the native collection, deadline, plausibility gate and
  stale rules apply unchanged. A position that is not finite or beyond an INTEGER32 count is
  malformed; an estimate equal byte for byte to the axis's previous one while its velocity says
  it moved is stale (a frozen sender). The receive time of drive 1's estimate each cycle took is
  kept (:attr:`OdriveDrives.estimate_stamps`): the real-time truth is aligned by it after the run;
* setpoints: Set_Input_Torque, float32 ``i · K_t`` (N·m at the motor);
* safety: a Heartbeat with an axis error or out of CLOSED_LOOP_CONTROL, or none for three
  heartbeat periods (counted in cycles), stops the run with one line naming the axis and the
  error; missing feedback for ``realtime.stale_feedback_cycles`` cycles too. After the shutdown
  the motor and encoder errors of an axis that stopped with an error are read and added;
* shutdown, on every path: Set_Input_Torque 0 to each axis, then Set_Axis_State IDLE, then a
  short wait for each axis's Heartbeat (its state is the shutdown's account; a refusal or no
  answer in the native words, :func:`~dad_hil.loop.drives.shutdown_outcome`).
"""

from __future__ import annotations

import math
import time
from array import array
from typing import TYPE_CHECKING, Final

import can

from dad_hil.config import Config
from dad_hil.errors import DadHilError, SafetyStop
from dad_hil.loop import cia406
from dad_hil.loop.cia402 import HeartbeatConsumer
from dad_hil.loop.drives import FeedbackCheck, stop_at
from dad_hil.transport.link import Link
from dad_hil.wire import odrive as w
from dad_hil.wire.odrive import AxisState
from dad_hil.wire.protocol import DriveState, FeedbackFrame, Unwrapper

if TYPE_CHECKING:
    from dad_hil.loop.controller import LoopStats

__all__ = ["HEARTBEAT_TIMEOUT_PERIODS", "OdriveDrives"]

HEARTBEAT_TIMEOUT_PERIODS: Final = 3
"""An axis is lost after this many heartbeat periods without one (counted in cycles)."""
ERROR_READ_S: Final = 0.1
"""How long the start-up and the stop wait for the answers to Get_Motor_Error / Get_Encoder_Error."""
_POLL_S: Final = 0.02


class OdriveDrives:
    """The configured ODrive axes over ``link`` (see the module docstring)."""

    def __init__(self, cfg: Config, link: Link, stats: LoopStats, *, lockstep: bool = False) -> None:
        self.cfg, self.link, self.stats, self.lockstep = cfg, link, stats, lockstep
        self.nodes = [d.node_id for d in cfg.drives]
        self.names = {d.node_id: d.name for d in cfg.drives}
        self._check = FeedbackCheck(
            cfg, stats, self._who, "no fresh Get_Encoder_Estimates", lambda: (Unwrapper(32), Unwrapper(32))
        )
        self.counts = self._check.counts
        self.stale_limit = self._check.stale_limit
        self.current_lsb_a = 0.0
        """The law's setpoint quantisation: 0.0, a float32 torque (:func:`~dad_hil.wire.odrive.wire_current`)."""
        self.kt = cfg.rig.motor.torque_constant_nm_per_a
        self.cpr = cfg.rig.sensors.motor_encoder_cpr
        self.period = cfg.control.period_s
        self.heartbeats: dict[int, w.Heartbeat] = {}
        self._iq = dict.fromkeys(self.nodes, 0.0)
        self._est: dict[int, tuple[float, float] | None] = dict.fromkeys(self.nodes)
        self._last_est: dict[int, bytes] = dict.fromkeys(self.nodes, b"")
        self._est_at = dict.fromkeys(self.nodes, 0.0)
        self.estimate_stamps = array("d")
        """Per slot, the receive time of drive 1's estimate the cycle took (else when it began;
        NaN: a skipped slot): what the run's plant truth is aligned by in real time
        (:func:`dad_hil.loop.run.run_rig`). 8 bytes a cycle, as one row of the run's record."""
        self._iq_due: set[int] = set()
        self._errors: dict[int, tuple[int | None, int | None]] = {}
        self._failed: int | None = None  # the axis whose axis error stopped the run
        self.failed_errors: str | None = None
        """Its motor and encoder errors, read by the shutdown (so the recording has the frames)."""
        self._cyclic = False
        self._cyc = 0
        self._slot = -1
        self._t_cycle = 0.0
        beat_cycles = max(1, round(cfg.firmware.heartbeat_s / self.period))
        self.beats = HeartbeatConsumer(self.nodes, HEARTBEAT_TIMEOUT_PERIODS * beat_cycles)
        """The heartbeat consumer, counted in cycles."""
        self._by_id = {w.frame_id(n, c): (n, c) for n in self.nodes for c in range(32)}
        enc = cfg.load_encoder
        self.encoder: int | None = enc.node_id if enc.present else None
        """The CiA 406 load encoder's node id (None: the load angle is motor 1's through the gear)."""
        self.encoder_frames: cia406.EncoderFrames | None = None
        """The encoder's TPDO1, EMCY, heartbeat and SDO answers (:mod:`dad_hil.loop.cia406`)."""
        if enc.present:
            from dad_hil.loop.odrive_startup import encoder_sdo

            self.encoder_frames = cia406.EncoderFrames(enc.node_id, self.beats.limit, encoder_sdo(self))
        self._sync_msg = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)

    # --- start-up and shutdown (dad_hil.loop.odrive_startup) ---------------------------------------

    def startup(self, clear_faults: bool = False) -> None:
        """Every axis to CLOSED_LOOP_CONTROL in torque control, or a one-line refusal."""
        from dad_hil.loop.odrive_startup import startup

        startup(self, clear_faults)
        self._est = dict.fromkeys(self.nodes)  # what came during the start-up is no cycle's
        self._cyclic = True

    def shutdown(self) -> dict[str, str]:
        """Torque 0, then IDLE, to every axis; each axis's state as its heartbeat then says."""
        from dad_hil.loop.odrive_startup import shutdown

        return shutdown(self)

    def final_error(self, error: DadHilError | None, cycle: int = -1) -> DadHilError | None:
        """The run's error; a stop because of an axis gets its motor and encoder errors read
        and named, and a safety stop during the cycles its cycle (``stats.stop_cycle``)."""
        n = self._failed
        if isinstance(error, SafetyStop) and n is not None and self.failed_errors is not None:
            error = SafetyStop(f"{error} ({self._who(n)}: {self.failed_errors})")
        return stop_at(error, cycle, self.stats)

    # --- frames ------------------------------------------------------------------------------------

    def _msg(self, node: int, cmd: int, data: bytes = b"", rtr: bool = False) -> can.Message:
        return can.Message(
            arbitration_id=w.frame_id(node, cmd),
            data=data,
            is_extended_id=False,
            is_remote_frame=rtr,
            dlc=w.DLC if rtr else len(data),
            check=False,
        )

    def sync(self, counter: int) -> can.Message | None:
        """The start of cycle ``counter`` (the slot mod 256): no frame (ODrive has no SYNC) unless a
        CiA 406 load encoder is configured, which answers a SYNC (0x080) with its TPDO; the Get_Iq
        RTRs of a polling cycle are sent here. None: the controller sends nothing."""
        self._slot = counter if self._slot < 0 else self._slot + (((counter - self._slot) & 0xFF) or 1)
        self._cyc = counter & 0xF
        self._t_cycle = time.time()  # received frames carry time.time() stamps
        stamps = self.estimate_stamps
        if len(stamps) <= self._slot:  # the next slot, or after skipped ones (NaN: no cycle)
            stamps.extend([math.nan] * (self._slot + 1 - len(stamps)))
        stamps[self._slot] = self._t_cycle
        self._iq_due.clear()
        if self.encoder_frames is not None:
            self.encoder_frames.new_cycle()
        if self._slot % w.IQ_POLL_CYCLES == 0:
            for n in self.nodes:
                self._iq_due.add(n)
                self.link.send(self._msg(n, w.GET_IQ, rtr=True))
        if self.encoder is None:
            return None
        self._sync_msg = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)
        return self._sync_msg  # the CiA 406 encoder's TPDO answers it

    def setpoint(self, node: int, current_a: float, cycle: int) -> can.Message:
        """Set_Input_Torque of axis ``node``: the float32 torque ``current_a · K_t`` at the motor."""
        return self._msg(node, w.SET_INPUT_TORQUE, w.pack_torque(current_a * self.kt))

    # --- received frames -------------------------------------------------------------------------

    def classify(self, msg: can.Message) -> FeedbackFrame | None:
        """An axis's complete feedback of this cycle, or None; raises SafetyStop on a heartbeat
        with an error or out of CLOSED_LOOP_CONTROL. Unusable frames are counted."""
        if msg.is_error_frame:
            self.stats.error_frames += 1
            return None
        enc = self.encoder_frames
        kind = None if enc is None else enc.route(msg)
        if kind is not None and enc is not None:
            return self._encoder_frame(enc, kind, msg)
        route = None if msg.is_extended_id or msg.is_remote_frame else self._by_id.get(msg.arbitration_id)
        if route is None:
            self.stats.foreign_frames += 1
            return None
        n, cmd = route
        data = msg.data
        if len(data) < w.DLC and cmd in (w.HEARTBEAT, w.ENCODER_ESTIMATES, w.GET_IQ, w.GET_MOTOR_ERROR):
            self.stats.malformed_frames += 1
            return None
        if cmd == w.HEARTBEAT:
            self._heartbeat(n, w.Heartbeat.unpack(data))
        elif cmd == w.ENCODER_ESTIMATES and self._cyclic:
            return self._estimate(n, msg)
        elif cmd == w.GET_IQ:
            self._iq[n] = w.unpack_f32_pair(data)[1]
            self._iq_due.discard(n)
            return self._complete(n) if self._cyclic else None
        elif cmd == w.GET_MOTOR_ERROR:
            self._errors[n] = (w.unpack_u64(data), self._errors.get(n, (None, None))[1])
        elif cmd == w.GET_ENCODER_ERROR and len(data) >= 4:
            self._errors[n] = (self._errors.get(n, (None, None))[0], w.unpack_u32(data))
        return None

    def _estimate(self, n: int, msg: can.Message) -> FeedbackFrame | None:
        """Axis ``n``'s Get_Encoder_Estimates: this cycle's, unless stale or unusable.

        A position that is not finite or beyond an INTEGER32 count is malformed (never decoded
        into counts). An estimate equal byte for byte to the axis's previous one although its
        velocity says the axis moved at least one count in a period cannot be fresh (a frozen
        sender): stale. A standing axis's frozen estimate looks like a fresh one (the limit of a
        frame without a cycle counter)."""
        if not self.lockstep and msg.timestamp < self._t_cycle - self.period:
            self.stats.stale_feedback += 1
            return None
        data = bytes(msg.data[: w.DLC])
        pos, vel = w.unpack_f32_pair(data)
        if not (math.isfinite(pos) and math.isfinite(vel)) or abs(pos * self.cpr) >= 2.0**31:
            self.stats.malformed_frames += 1
            return None
        if data == self._last_est[n] and abs(vel) * self.period * self.cpr >= 0.5:
            self.stats.stale_feedback += 1
            return None
        self._last_est[n] = data
        if self._est[n] is not None:
            self.stats.duplicate_feedback += 1
        self._est[n], self._est_at[n] = (pos, vel), msg.timestamp
        return self._complete(n)

    def _complete(self, n: int) -> FeedbackFrame | None:
        """Axis ``n``'s feedback once its estimate (and, in a polling cycle, its Iq) is in."""
        est = self._est[n]
        if est is None or n in self._iq_due:
            return None
        motor = round(est[0] * self.cpr)
        rig = self.cfg.rig
        enc = self.encoder_frames
        if enc is not None and n == self.nodes[0]:  # the law reads drive 1's load angle
            if enc.position is None:
                return None  # the encoder's TPDO of this cycle first (the estimate waits)
            load = enc.position
        else:  # motor 1 (or, for the plausibility gate only, the axis's own motor) through the gear
            load = w.load_counts_from_motor(motor, rig.sensors.load_encoder_cpr, self.cpr, rig.gear.ratio)
        self._est[n] = None
        if n == self.nodes[0]:
            self.estimate_stamps[self._slot] = self._est_at[n]
        hb = self.heartbeats.get(n)
        ok = hb is not None and hb.axis_error == 0 and hb.axis_state == AxisState.CLOSED_LOOP_CONTROL
        return FeedbackFrame(
            n, load, motor, self._iq[n], self._cyc, DriveState.ENABLED if ok else DriveState.FAULT
        )

    def _encoder_frame(self, enc: cia406.EncoderFrames, kind: str, msg: can.Message) -> FeedbackFrame | None:
        """The CiA 406 encoder's frame; drive 1's feedback when its TPDO completes it."""
        stamp = None if self.lockstep else self._sync_msg.timestamp
        before = enc.malformed, enc.stale
        fresh = enc.take(kind, msg, cyclic=self._cyclic, slot=max(self._slot, 0), sync_stamp=stamp)
        self.stats.malformed_frames += enc.malformed - before[0]
        self.stats.stale_feedback += enc.stale - before[1]
        return self._complete(self.nodes[0]) if fresh else None

    def _heartbeat(self, n: int, hb: w.Heartbeat) -> None:
        self.heartbeats[n] = hb
        if not self._cyclic:
            return
        self.beats.heard(n, max(self._slot, 0))
        if hb.axis_error or hb.axis_state != AxisState.CLOSED_LOOP_CONTROL:
            self._failed = n if hb.axis_error else None
            raise SafetyStop(f"{self._axis_problem(n, hb)}; stopped the rig")

    def _axis_problem(self, n: int, hb: w.Heartbeat) -> str:
        what = f"axis error {w.error_names(hb.axis_error, w.AXIS_ERRORS)} (0x{hb.axis_error:X})"
        if not hb.axis_error:
            what = "no axis error"
        return f"{self._who(n)} left CLOSED_LOOP_CONTROL (heartbeat: {hb.state_name}, {what})"

    def take_feedback(self, fb: dict[int, FeedbackFrame]) -> bool:
        """Check and unwrap one cycle's feedback (node → frame); True when every axis's came.

        SafetyStop for feedback missing ``stale_limit`` cycles in a row and for an axis whose
        heartbeat was not heard for :attr:`beats` ``.limit`` cycles.
        """
        silent = self.beats.silent(max(self._slot, 0))
        if self.encoder_frames is not None:
            self.encoder_frames.check(max(self._slot, 0))
        if silent is not None:
            n, cycles = silent
            raise SafetyStop(
                f"{self._who(n)} sent no heartbeat for {cycles} cycles (limit {self.beats.limit},"
                f" {HEARTBEAT_TIMEOUT_PERIODS} periods of {self.cfg.firmware.heartbeat_s:g} s); stopped the rig"
            )
        return self._check.take(fb, self._not_enabled)

    def _not_enabled(self, n: int, f: FeedbackFrame) -> str:
        hb = self.heartbeats[n]
        self._failed = n if hb.axis_error else None
        return f"{self._axis_problem(n, hb)}; stopped the rig"

    def _who(self, n: int) -> str:
        return f"{self.names[n]} (ODrive node {n})"
