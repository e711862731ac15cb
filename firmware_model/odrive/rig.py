"""The emulated rig behind ODrive CAN Simple: two axes (:mod:`firmware_model.odrive.axis`) and
the rig physics (:class:`firmware_model.plant.Plant`, the native emulator's) on one bus.

``cfg.drives[0]`` is motor 1's axis, ``cfg.drives[1]`` motor 2's. What each axis sends:

* **Heartbeat** (axis error, axis state, error flags) every ``firmware.heartbeat_s``;
* **Get_Encoder_Estimates** (float32 motor turns = whole encoder counts / cpr, float32 turns/s
  from the counts' difference) once per control period -- the axis's ``encoder_rate_ms`` set
  to the period;
* the answer to an RTR frame of Get_Encoder_Estimates, Get_Iq (float32 setpoint and measured
  current), Get_Motor_Error and Get_Encoder_Error.

ODrive has no SYNC, so the two clocks differ from the native emulator's:

* **real time** (``lockstep=False``): the axes apply a Set_Input_Torque when it arrives, the
  physics follows the wall clock (caught up before every frame and every poll), the estimates
  go out every period on the wall clock, each latching the sensors at that instant;
* **lockstep**: the controller's cycle is the clock. A *tick* happens when every axis has
  received a Set_Input_Torque since the previous one: the physics advances one period under
  the currents applied since the previous tick, the sensors are latched, both estimates go
  out, and the torques just received become the applied currents. The first tick of a session
  (the controller's zero torques after CLOSED_LOOP_CONTROL) only latches. So a torque computed
  from the estimates of tick k acts on the plant from tick k+1 on, one cycle of delay exactly
  as in :mod:`dad_hil.sim.offline`, and a lockstep run equals ``simulate``. The heartbeats run
  on the tick clock (ticks × period) from a session's first tick, on the wall clock before; the
  watchdog on the wall clock (at least :data:`~firmware_model.drive_pair.LOCKSTEP_WALL_WATCHDOG_MIN_S`).

Sessions: an axis entering CLOSED_LOOP_CONTROL while none was in it starts a new session and
resets the plant to the initial condition. The plant truth is recorded per latch, keyed by the
session's latch count (lockstep: the controller's cycle index; real time: the estimates' count,
which is the cycle index only up to the phase between the two clocks).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any, Final

import can
import numpy as np

from dad_hil.config import Config
from dad_hil.transport.link import Link
from dad_hil.wire import odrive as w
from firmware_model.cia406 import Cia406Encoder
from firmware_model.drive_pair import LOCKSTEP_WALL_WATCHDOG_MIN_S
from firmware_model.emulator import SEND_POLICY
from firmware_model.faults import MutableLink
from firmware_model.odrive.axis import OdriveAxis
from firmware_model.odrive.faults import OdriveFaults
from firmware_model.odrive.latches import LatchLog
from firmware_model.physics import X_I1, X_I2, X_TL
from firmware_model.plant import Plant

__all__ = ["POLL_S", "OdriveRig"]

POLL_S: Final = 0.0005
"""How often the housekeeping (estimates, heartbeats, watchdogs) runs when frames keep coming."""
_X_I: Final = (X_I1, X_I2)
_RTR_ANSWERS: Final = frozenset({w.ENCODER_ESTIMATES, w.GET_IQ, w.GET_MOTOR_ERROR, w.GET_ENCODER_ERROR})


class OdriveRig:
    """Two emulated ODrive axes and the physics (see the module docstring); :meth:`handle` each
    received frame and :meth:`poll` between them (or let :meth:`run` do both)."""

    def __init__(self, cfg: Config, bus: can.BusABC, *, lockstep: bool) -> None:
        self.cfg, self.bus, self.lockstep = cfg, bus, lockstep
        self.link = (MutableLink if cfg.faults else Link)(bus, name="odrive-emulator", policy=SEND_POLICY)
        self.plant = Plant(cfg)
        self.axes = [OdriveAxis.from_config(cfg, d.node_id, d.name) for d in cfg.drives]
        self._index = {a.node: j for j, a in enumerate(self.axes)}
        self.period = cfg.control.period_s
        self.cpr = cfg.rig.sensors.motor_encoder_cpr
        self.heartbeat_s = cfg.firmware.heartbeat_s
        self.poll_interval_s = POLL_S
        self.wall_watchdog_s = max(cfg.firmware.watchdog_s, LOCKSTEP_WALL_WATCHDOG_MIN_S)
        self.watchdog_ticks = round(cfg.firmware.watchdog_s / self.period)  # lockstep: in latches
        self.faults = OdriveFaults(cfg, self.axes, self.plant, self.link) if cfg.faults else None
        self.latches = LatchLog()  # when each latch went out: the truth of a real-time cycle
        self.sessions = 0
        self.ticks = 0
        self._k = -1  # the session's latch index
        self._session = False
        self._fresh = [False] * len(self.axes)
        self._applied = [0.0] * len(self.axes)
        self._latched_i = [0.0] * len(self.axes)
        self._prev_counts: list[int | None] = [None] * len(self.axes)
        self._next_beat = 0.0
        self._next_est = 0.0
        self.lock = threading.RLock()
        self.encoder: Cia406Encoder | None = None
        """The CiA 406 load encoder, when the config has one (``load_encoder.profile: cia406``)."""
        if cfg.load_encoder.present:
            self.encoder = Cia406Encoder(cfg, bus)

    # --- frames --------------------------------------------------------------------------------

    def handle(self, msg: can.Message, now: float) -> None:
        """One received frame at ``now`` (foreign ids and frames of other nodes are ignored)."""
        if msg.is_error_frame or msg.is_extended_id:
            return
        if self.encoder is not None and self._encoder_frame(msg, now):
            return
        node, cmd = w.split_id(msg.arbitration_id)
        j = self._index.get(node)
        if j is None:
            return
        with self.lock:
            self._catch_up(now)
            times = 1 if self.faults is None else self.faults.deliveries(self._k, j, msg)
            if times == 0:  # lost on its way: the axis hears nothing (the lockstep tick is the bus's)
                if cmd == w.SET_INPUT_TORQUE:
                    self._arrived(j, now)
                return
            self.axes[j].fed(now, self._k)
            if msg.is_remote_frame:
                if cmd in _RTR_ANSWERS:
                    self._answer(j, cmd)
                return
            for i in range(times):  # a duplicate's second arrival is no tick
                self._command(j, cmd, bytes(msg.data), now, tick=i == 0)
            if not self.lockstep:
                self._applied[j] = self.axes[j].current_a()
        self.poll(now)

    def _encoder_frame(self, msg: can.Message, now: float) -> bool:
        """NMT, SYNC and SDO for the encoder (the SYNC latches the load angle at ``now``)."""
        assert self.encoder is not None
        with self.lock:
            self._catch_up(now)
            glitch = 0.0 if self.faults is None else self.faults.load_rad(self._k, msg)
            return self.encoder.handle(msg, float(self.plant.x[X_TL]) + glitch, self._clock(now))

    def _clock(self, now: float) -> float:
        """The rig's clock: ticks × period in a lockstep session after its first tick, else ``now``."""
        return self._k * self.period if self.lockstep and self._session and self._k >= 0 else now

    def _command(self, j: int, cmd: int, data: bytes, now: float, *, tick: bool = True) -> None:
        axis = self.axes[j]
        try:
            if cmd == w.SET_INPUT_TORQUE:
                axis.set_torque(w.unpack_torque(data))
                if tick:
                    self._arrived(j, now)
            elif cmd == w.SET_AXIS_STATE:
                was_running = any(a.closed_loop for a in self.axes)
                axis.request_state(w.unpack_u32(data), now)
                self._session_edge(was_running, now)
            elif cmd == w.SET_CONTROLLER_MODE:
                axis.set_controller_mode(*w.unpack_controller_mode(data))
            elif cmd == w.CLEAR_ERRORS:
                axis.clear_errors()
        except Exception:  # a short payload (struct.error): ignored, as the firmware does
            return

    def _arrived(self, j: int, now: float) -> None:
        """Lockstep: axis ``j``'s Set_Input_Torque of this cycle came; a tick once every axis's did."""
        if self.lockstep and self._session:
            self._fresh[j] = True
            if all(self._fresh):
                self._tick(now)

    def _answer(self, j: int, cmd: int) -> None:
        axis = self.axes[j]
        axis.counters.rtr_answers += 1
        if cmd == w.ENCODER_ESTIMATES:
            self._send_estimate(j, self._prev_counts[j] or 0, 0)
            return
        if cmd == w.GET_IQ:
            i_meas = self._latched_i[j] if self.lockstep else float(self.plant.x[_X_I[j]])
            i_meas += 0.0 if self.faults is None or self.lockstep else self.faults.offset_a[j]
            data = w.pack_f32_pair(self._applied[j], i_meas)
        elif cmd == w.GET_MOTOR_ERROR:
            data = w.pack_u64(axis.motor_error)
        else:
            data = w.pack_u32(axis.encoder_error)
        self._send(axis.node, cmd, data)

    def _send(self, node: int, cmd: int, data: bytes) -> None:
        msg = can.Message(arbitration_id=w.frame_id(node, cmd), data=data, is_extended_id=False)
        if self.faults is None:
            self.link.send(msg)
        else:  # as the faults of this latch leave it
            self.faults.send(self._k, msg)

    # --- sessions, ticks, latches ----------------------------------------------------------------

    def _session_edge(self, was_running: bool, now: float) -> None:
        running = any(a.closed_loop for a in self.axes)
        if running and not was_running:  # a new master: the plant starts from the initial condition
            self.sessions += 1
            self.plant.reset()
            self._session, self._k = True, -1
            self._fresh = [False] * len(self.axes)
            self._applied = [0.0] * len(self.axes)
            self._prev_counts = [None] * len(self.axes)
            if self.faults is not None:
                self.faults.reset()
            if not self.lockstep:
                self.plant.start(now)
                self._next_est = now
        elif was_running and not running:
            self._end_session(now)

    def _end_session(self, now: float) -> None:
        self._session = False
        self.plant.seal_truth()
        self._applied = [0.0] * len(self.axes)
        self._next_beat = now  # back on the wall clock
        if self.encoder is not None:
            self.encoder.restart_clock(now)

    def _tick(self, now: float) -> None:
        """Lockstep: one period under the applied currents, latch, estimates, new currents."""
        self._fresh = [False] * len(self.axes)
        if self._k < 0:
            self.plant.start(now)
            self._next_beat = 0.0  # from now on the heartbeats keep to the tick clock
            if self.encoder is not None:
                self.encoder.restart_clock(0.0)
        else:
            self.plant.advance(self._applied[0], self._applied[1], self.plant.n_sub)
        self.ticks += 1
        self._latch()
        for axis in self.axes:
            axis.check_watchdog_ticks(self._k, self.watchdog_ticks)
        self._applied = [a.current_a() for a in self.axes]
        self._beats(self._k * self.period)

    def _latch(self) -> None:
        self._k += 1
        _load, m1, m2, i1, i2 = self.plant.latch(self._k)
        if self.faults is not None:
            i1, i2, m1, m2 = self.faults.latch(self._k, i1, i2, m1, m2)
        self.latches.record(self._k, self.plant.x)
        self._latched_i = [float(np.float32(i1)), float(np.float32(i2))]
        for j, counts in enumerate((m1, m2)):
            prev = self._prev_counts[j]
            self._send_estimate(j, counts, 0 if prev is None else counts - prev)
            self._prev_counts[j] = counts

    def _send_estimate(self, j: int, counts: int, delta: int) -> None:
        axis = self.axes[j]
        axis.counters.estimates += 1
        vel = delta / self.cpr / self.period
        self._send(axis.node, w.ENCODER_ESTIMATES, w.pack_f32_pair(counts / self.cpr, vel))

    # --- the clock ---------------------------------------------------------------------------------

    def _catch_up(self, now: float) -> None:
        if not self.lockstep:
            self.plant.catch_up(now, self._applied[0], self._applied[1])

    def poll(self, now: float) -> None:
        """Watchdogs, the real-time estimates and the heartbeats due at ``now``."""
        with self.lock:
            self._catch_up(now)
            was_running = any(a.closed_loop for a in self.axes)
            for j, axis in enumerate(self.axes):
                if self.lockstep:
                    axis.watchdog_s = self.wall_watchdog_s
                if axis.check_watchdog(now):
                    self._applied[j] = 0.0
            if was_running and not any(a.closed_loop for a in self.axes):
                self._end_session(now)
            if not self.lockstep and self._session:
                if now - self._next_est > 10 * self.period:  # the emulator stalled: no burst
                    self._next_est = now
                while now >= self._next_est:
                    self._latch()
                    self._next_est += self.period
            if not (self.lockstep and self._session and self._k >= 0):
                self._beats(now)

    def _beats(self, t: float) -> None:
        if self.encoder is not None:
            self.encoder.poll(t)
        if t + 1e-9 < self._next_beat:
            return
        for axis in self.axes:
            axis.counters.heartbeats += 1
            self._send(axis.node, w.HEARTBEAT, axis.heartbeat().pack())
        self._next_beat = max(self._next_beat + self.heartbeat_s, t + 0.5 * self.heartbeat_s)

    def run(
        self,
        stop: threading.Event,
        *,
        duration: float | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        """Receive and poll until ``stop`` is set or ``duration`` seconds passed (``emulate``'s loop)."""
        end = None if duration is None else clock() + duration
        self.poll(clock())
        while not stop.is_set() and (end is None or clock() < end):
            msg = self.bus.recv(self.poll_interval_s)
            now = clock()
            if msg is not None:
                self.handle(msg, now)
            else:
                self.poll(now)

    def stats(self) -> dict[str, Any]:
        """Sessions, ticks and each axis's report, by drive name."""
        injected = 0 if self.faults is None else self.faults.injected
        out: dict[str, Any] = {"sessions": self.sessions, "ticks": self.ticks, "faults_injected": injected}
        for a, applied in zip(self.axes, self._applied, strict=True):
            out[a.name] = {**a.report(), "applied_current_a": applied}
        if self.encoder is not None:
            out["load_encoder"] = self.encoder.report()
        return out
