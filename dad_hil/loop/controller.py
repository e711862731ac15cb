"""The real-time control loop over CAN: SYNC → feedback (with a deadline) → law → setpoints.

One cycle, every ``control.period_s`` on an absolute schedule (deadline_k = start + k·T, never
"sleep one period")::

    wait for deadline_k (sleep until ~spin_s before it, then spin)
    send SYNC(counter = k mod 256)
    collect FEEDBACK(cycle = k mod 16) from every drive until deadline_k + f·T
    run the tracking law on the load encoder (same jitted code as the offline simulator)
    send one SETPOINT per drive (applied by the drives at SYNC k+1)

In **lockstep** mode (with a lockstep emulator) there are no deadlines: each cycle waits for the
feedback, so a run over the bus is deterministic and equals ``dad-hil simulate`` point by point.

Timing. When the process is not scheduled in time (a slot starts more than one period late) the
loop skips the slots that have passed rather than firing them back to back; the SYNC counter then
jumps, and the law takes the interval from it ((k − k_prev)·T). Each cycle records the time its
SYNC actually left (``sync_s``, loop clock, seconds since the schedule's start) and its lateness
against the absolute grid start + k·T of the slot it used (measured at the send, after any skip).
:meth:`Controller.run` reports scheduled vs executed cycles, skipped slots, the longest interval
between consecutive SYNCs actually sent, and whether the timing broke the control
(:mod:`dad_hil.loop.timing`). A :class:`~dad_hil.loop.timing.StallPattern` injects deliberate
stalls (tests and the timing benchmark only).

Safety: anything that can hurt the rig ends in :meth:`Controller.shutdown` -- zero setpoints,
then DISABLE to every drive -- at the end, on Ctrl-C/SIGTERM and on any error. Missing or stale
feedback for ``realtime.stale_feedback_cycles`` cycles, a drive reporting FAULT or leaving
ENABLED, or a bus that keeps refusing frames stops the run (:class:`SafetyStop`) with a line
naming the drive and the reason; an interface that goes down (ENETDOWN from a send or a
receive, see :data:`dad_hil.transport.link.LINK_GONE_ERRNOS`) stops it at once with a line naming the
bus. Error frames are counted and never decoded as data; foreign and malformed frames are counted
and ignored.

Frames go through one :class:`~dad_hil.transport.link.Link` the caller builds
(:func:`loop_link`: sends with bounded retries, receives, the wait for each deadline, the
recording); with the in-process emulator it is a :class:`~dad_hil.transport.link.ServicedLink`,
which gives the emulator its turns while the loop waits, so the loop itself has no emulator
hooks. What is not the cycle or its safety is the caller's: the OS switches
(:mod:`dad_hil.loop.ostune`), the status line (:mod:`dad_hil.loop.status`), the recording (the
link's recorder, :mod:`dad_hil.loop.recording`) and building a whole run
(:mod:`dad_hil.loop.run`). The record's rows are :data:`dad_hil.series.LOOP_SIGNALS`.

The law never sees the plant: only the frames on the bus.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import can
import numpy as np
import numpy.typing as npt

from dad_hil.config import Config, DriveProfile
from dad_hil.control import law
from dad_hil.control.allocations import Allocation, resolve_allocation
from dad_hil.control.law import control_step, make_controller_params, new_controller_state
from dad_hil.control.reference import make_reference_params
from dad_hil.errors import DadHilError, SafetyStop
from dad_hil.loop.drives import Drives
from dad_hil.loop.timing import StallPattern, schedule_report, timing_summary
from dad_hil.series import (
    CLAMPED,
    COMPUTE_S,
    ERROR,
    FEEDBACK_LATENCY_S,
    FEEDBACK_OK,
    I1_CMD,
    I1_MEAS,
    I2_CMD,
    I2_MEAS,
    LATENESS_S,
    LOAD_COUNTS,
    LOOP_SIGNALS,
    MOTOR1_COUNTS,
    MOTOR2_COUNTS,
    OMEGA_EST,
    SEND_S,
    SYNC_S,
    TAU1_CMD,
    TAU2_CMD,
    TAU_D,
    THETA,
    R,
    T,
    as_series,
)
from dad_hil.transport.link import Link, SendPolicy, ServicedLink
from dad_hil.wire.busload import ScheduleLoad, schedule_load_from_config
from dad_hil.wire.protocol import (
    FeedbackFrame,
    Protocol,
)

if TYPE_CHECKING:
    from dad_hil.loop.status import LoopObserver

__all__ = ["SEND_POLICY", "Controller", "LoopStats", "RunResult", "loop_link"]

SEND_POLICY = SendPolicy(attempts=3, timeout_s=0.05, deadline_timeout_s=0.0005, link_gone_raises=True)
"""The controller's sends: 3 attempts per frame within one cycle, back to back (ENOBUFS is
transient; a refusal is a ``CanOperationError``), a short ``bus.send`` timeout for frames of a
cycle (they have a deadline), and a link that is gone stops the run at once
(:data:`dad_hil.transport.link.LINK_GONE_ERRNOS`)."""
SERVICED_LOCKSTEP_COLLECT_S = 0.02
"""Lockstep with an inline emulator (a :class:`ServicedLink`): how long a cycle waits for feedback.
The peer answers inside the link's own ``service()`` call, so what has not come after a few
service rounds never will (a lost frame must not cost a second, as with a peer of its own)."""


def loop_link(
    bus: can.BusABC,
    cfg: Config,
    *,
    name: str = "bus",
    recorder: Callable[[can.Message], None] | None = None,
    service: Callable[[], None] | None = None,
    peer_in_process: bool = False,
    clock: Callable[[], float] = time.perf_counter,
) -> Link:
    """The link a :class:`Controller` runs over: :data:`SEND_POLICY`, sends time-stamped.

    ``service``: the peer runs in the caller's thread (``InlineEmulator.service``): a
    :class:`~dad_hil.transport.link.ServicedLink` gives it its turns. ``peer_in_process``:
    another thread of this process answers (the embedded emulator thread). With either, the
    loop sleeps to each deadline (no spin): a spinning loop would hold the GIL and the CPU the
    peer needs to answer. ``recorder`` (a :class:`~dad_hil.loop.recording.Recorder`) gets every
    frame sent and received.
    """
    spin = 0.0 if (service is not None or peer_in_process) else cfg.realtime.spin_s
    args: dict[str, Any] = {
        "name": name,
        "policy": SEND_POLICY,
        "recorder": recorder,
        "stamp": True,
        "clock": clock,
        "spin_s": spin,
    }
    return ServicedLink(bus, service, **args) if service is not None else Link(bus, **args)


@dataclass
class LoopStats:
    """Counters of one run (all JSON-able through :meth:`as_dict`)."""

    cycles: int = 0
    scheduled_cycles: int = 0
    """Slots of the schedule the run covered: executed + skipped."""
    overruns: int = 0
    skipped_cycles: int = 0
    injected_stalls: int = 0
    """Stalls of a :class:`~dad_hil.loop.timing.StallPattern` (tests and benchmarks only)."""
    missed_feedback: dict[str, int] = field(default_factory=dict)
    stale_feedback: int = 0
    implausible_feedback: int = 0
    """FEEDBACK whose load position moved more than the rig can (:mod:`dad_hil.loop.plausibility`)."""
    duplicate_feedback: int = 0
    """A drive's FEEDBACK for the same cycle more than once (the last one is used)."""
    stop_cycle: int = -1
    """The cycle a safety stop ended the run in (-1: none)."""
    error_frames: int = 0
    malformed_frames: int = 0
    foreign_frames: int = 0
    tx_retries: int = 0
    tx_failures: int = 0
    frames_sent: int = 0
    frames_received: int = 0
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """Plain-data form."""
        return {
            k: (dict(v) if isinstance(v, dict) else list(v) if isinstance(v, list) else v)
            for k, v in vars(self).items()
        }

    def count_link(self, link: Link) -> None:
        """Copy the link's frame counters (the keys runs have always reported).

        ``tx_retries`` counts every refused attempt, the last one of a failed frame too (as it
        always has), so ``tx_retries >= tx_failures``.
        """
        self.frames_sent = link.sent
        self.frames_received = link.received
        self.tx_retries = link.refused
        self.tx_failures = link.failures


@dataclass
class RunResult:
    """What a run produced: the series, the loop statistics, the reason it ended."""

    series: dict[str, npt.NDArray[np.float64]]
    stats: LoopStats
    timing: dict[str, Any]
    bus_load: dict[str, Any]
    stop_reason: str
    error: DadHilError | None = None
    shutdown: dict[str, str] | None = None
    """Each drive's shutdown outcome by name (:meth:`~dad_hil.loop.drives.Drives.shutdown`,
    :meth:`~dad_hil.loop.cia402.Cia402Drives.shutdown`: the same words); None when the drive
    side reports none."""


class Controller:
    """The controller side of a run, over one :class:`~dad_hil.transport.link.Link`.

    The link's clock is the loop's; law and protocol are those of the simulator and emulator. ``step``:
    the setpoint source, with ``control_step``'s signature (``dad-hil identify``: an experiment's).
    ``stalls``: deliberate stalls before SYNCs (tests). ``status``: told of progress every interval_s.
    """

    def __init__(
        self,
        cfg: Config,
        link: Link,
        *,
        lockstep: bool = False,
        protocol: Protocol | None = None,
        allocation: Allocation | str | None = None,
        status: LoopObserver | None = None,
        clear_faults: bool = False,
        stalls: StallPattern | None = None,
    ) -> None:
        self.cfg, self.link, self.lockstep, self.status = cfg, link, lockstep, status
        self.stalls, self.clear_faults = stalls, clear_faults
        self.clock = link.clock
        self.bus_name = link.name
        self.proto = protocol or Protocol.from_config(cfg)
        self.allocation = resolve_allocation(allocation, cfg.control.allocation)
        self.nodes = [d.node_id for d in cfg.drives]
        self._node_set = frozenset(self.nodes)
        self.stats = LoopStats(missed_feedback={d.name: 0 for d in cfg.drives})
        self.period = cfg.control.period_s
        self.load: ScheduleLoad = schedule_load_from_config(cfg)
        self._c = make_controller_params(cfg, self.proto.current_lsb_a, allocation=self.allocation)
        self._s = new_controller_state()
        self._q = make_reference_params(cfg.control.reference)
        self._out = np.zeros(law.N_OUT)
        self.step: law.StepFn = control_step  # the setpoint source (identify: an experiment's)
        self._rad_per_count = 2.0 * math.pi / cfg.rig.sensors.load_encoder_cpr
        # Compile / load the jitted law now, not inside the first cycle (that takes ~1 s).
        law.warm_up(self._c, self._q)
        self.drives, self._frames = _drive_side(cfg, link, self.proto, self.stats, lockstep)
        self.woke_late_max_s = 0.0
        """Real time: the latest wake-up after a slot's deadline (before any skip)."""
        # State carried from cycle to cycle.
        self._u = [0.0, 0.0]
        self._tx_fail_run = 0  # cycles in a row with a frame the bus refused
        self._i_meas = [0.0, 0.0]
        self._fb: dict[int, FeedbackFrame] = {}
        self._start = 0.0
        rt = cfg.realtime
        # How long after its SYNC a cycle takes feedback (lockstep: waits for it, deadline-free).
        serviced = isinstance(link, ServicedLink)  # an inline peer: its answer is there or lost
        wait = SERVICED_LOCKSTEP_COLLECT_S if serviced else max(rt.startup_timeout_s, 1.0)
        self._collect_s = wait if lockstep else rt.feedback_deadline_fraction * self.period
        self._k = -1  # the slot of the cycle running now (-1: none yet), for the stop message

    def run(self, duration_s: float, should_stop: Callable[[], bool] = lambda: False) -> RunResult:
        """Start up, run ``duration_s`` seconds of cycles, shut down. Never leaves drives enabled.

        Errors that stop the run are returned in ``RunResult.error`` (after shutdown), so the
        caller can still write everything that was recorded.
        """
        n_cycles = max(1, round(duration_s / self.period))
        rec = np.full((len(LOOP_SIGNALS), n_cycles), np.nan)
        error: DadHilError | None = None
        reason = "completed"
        try:
            self.drives.startup(clear_faults=self.clear_faults)
            self._c[law.C_LSB] = self._frames.current_lsb_a  # cia402: per mille of the 0x6076 read
            if self._cycles(rec, n_cycles, should_stop) < n_cycles:
                reason = "stopped by signal"
        except SafetyStop as exc:
            error, reason = exc, "safety stop"
        except DadHilError as exc:
            error, reason = exc, "error"
        except (can.CanError, OSError) as exc:
            error, reason = DadHilError(f"{self.bus_name}: {exc}"), "bus error"
        finally:
            outcome = self.drives.shutdown()
            self.stats.count_link(self.link)
        return _result(self, rec, reason, self.drives.final_error(error, self._k), outcome)

    def _cycles(self, rec: npt.NDArray[np.float64], n_cycles: int, should_stop: Callable[[], bool]) -> int:
        """Run the cycles into ``rec``; the slot that was next when ``should_stop`` said so, else n_cycles."""
        status = self.status
        status_next = 0.0
        self._start = self.clock() + 0.001
        k = 0
        while k < n_cycles:
            if should_stop():
                return k
            k = self._slot(k, n_cycles)
            if k >= n_cycles:
                break
            self._k = k
            t_sync = self._cycle(rec[:, k], k)
            if status is not None and t_sync >= status_next:
                status_next = t_sync + status.interval_s
                status.update(rec, k, self.stats)
            k += 1
        if status is not None:
            status.close()
        return n_cycles

    def _slot(self, k: int, n_cycles: int) -> int:
        """Wait for slot ``k``'s deadline; the slot to run (later than ``k`` after a stall or an
        overrun; ``>= n_cycles`` when the skipped slots reach the end of the run)."""
        period, lockstep = self.period, self.lockstep
        deadline = self._start + k * period
        if not lockstep:
            # Absolute schedule: sleep until just before the deadline, then spin (with a peer
            # in this process the link sleeps to the deadline: no spin, it costs ~0.1 ms of
            # lateness, not the peer's cycle).
            self.link.wait_until(deadline)
        stalls = self.stalls
        if stalls is not None:
            pause = stalls.stall_s(k)
            if pause > 0.0:
                self.stats.injected_stalls += 1
                if lockstep:
                    # No clock to fall behind: skip the slots the stall would have cost.
                    jump = min(stalls.lockstep_slots(pause, period), n_cycles - k)
                    self.stats.skipped_cycles += jump
                    return k + jump
                time.sleep(pause)  # a real stall: the overrun logic below handles it
        if lockstep:
            return k
        late = self.clock() - deadline
        if late > self.woke_late_max_s:
            self.woke_late_max_s = late
        return self._skip_overrun(k, late, n_cycles) if late > period else k

    def _skip_overrun(self, k: int, late: float, n_cycles: int) -> int:
        """Slot ``k`` woke ``late`` (> one period): skip the slots that have passed instead of
        firing them back to back with no time for the drives; wait for the next one."""
        self.stats.overruns += 1
        skipped = int(late // self.period)
        if skipped % 256 == 0:
            # Never skip a whole number of SYNC-counter wraps: then Δcounter = 1 in a log always
            # means "the next cycle" (log analysis relies on it).
            skipped += 1
        # Slots k .. k+skipped-1 passed; only those inside the run count as skipped.
        self.stats.skipped_cycles += min(skipped, n_cycles - k)
        k += skipped
        if k < n_cycles:
            deadline = self._start + k * self.period
            clock, sleep = self.clock, self.link.sleep
            while clock() < deadline:  # only after the one-slot bump above
                sleep(0)
        return k

    def _cycle(self, col: npt.NDArray[np.float64], k: int) -> float:
        """One cycle in slot ``k``: SYNC, feedback, law, setpoints, recorded in ``col``; when
        the SYNC left (loop clock)."""
        clock, link, period = self.clock, self.link, self.period
        deadline = self._start + k * period
        # Lateness against the absolute grid (start + k·T of the slot used), taken when the SYNC
        # actually goes out (after any skip and its wait, so it is never re-based).
        t_sync = clock()
        sync = self._frames.sync(k & 0xFF)  # None: a profile without SYNC (odrive); send nothing
        if not (sync_sent := link.send(sync, deadline + period) if sync is not None else True):
            self._tx_fail_run += 1
        cyc = k & 0xF
        # The drives always get their share of the period after the SYNC actually left.
        collect_end = t_sync + self._collect_s
        latency, compute = self._collect(cyc, t_sync, collect_end)
        send_before = link.send_s  # this cycle's send_s: the setpoints' time inside bus.send
        t0 = clock()
        drives, u, out, (n1, n2) = self.drives, self._u, self._out, self.nodes
        ok = drives.take_feedback(self._fb)
        if ok:
            (load1, motor1), (_, motor2) = drives.counts[n1], drives.counts[n2]
            self.step(self._c, self._s, self._q, float(k), float(load1), float(motor1), float(motor2), out)
            u[0] = out[law.O_I1]
            u[1] = out[law.O_I2]
        # else: hold the previous setpoints for this cycle (no new information)
        send, setpoint = link.send, self._frames.setpoint
        sent = send(setpoint(n1, u[0], cyc), deadline + period)
        sent &= send(setpoint(n2, u[1], cyc), deadline + period)
        self._tx_fail_run = 0 if sent else self._tx_fail_run + 1
        if self._tx_fail_run >= drives.stale_limit:  # a bus that keeps refusing frames stops the run
            raise DadHilError(
                f"{self.bus_name}: frames refused for {self._tx_fail_run} cycles in a row"
                f" ({link.failures} send failures); is the interface down?"
            )
        compute += clock() - t0
        self._record(col, k, ok)
        col[LATENESS_S] = 0.0 if self.lockstep else t_sync - deadline
        col[COMPUTE_S] = compute
        col[FEEDBACK_LATENCY_S] = latency
        col[SEND_S] = link.send_s - send_before
        col[SYNC_S] = t_sync - self._start if sync_sent else math.nan
        return t_sync

    def _collect(self, cyc: int, t_sync: float, end: float) -> tuple[float, float]:
        """This cycle's FEEDBACK (cycle field ``cyc``) into ``_fb`` until ``end``: (latency of
        the last one after the SYNC or NaN, time spent parsing)."""
        clock, recv, fb = self.clock, self.link.recv, self._fb
        classify, ours = self.drives.classify, self._node_set
        n_nodes = len(self.nodes)
        fb.clear()
        latency = math.nan
        compute = 0.0
        while len(fb) < n_nodes:
            # Past the deadline this only polls: frames that arrived while this thread was not
            # scheduled are still taken, nothing is waited for.
            msg = recv(end - clock())
            if msg is None:
                if clock() >= end:
                    break
                continue
            t0 = clock()
            parsed = classify(msg)
            if isinstance(parsed, FeedbackFrame) and parsed.node in ours:
                if parsed.cycle != cyc:
                    self.stats.stale_feedback += 1
                else:
                    if parsed.node in fb:
                        self.stats.duplicate_feedback += 1
                    fb[parsed.node] = parsed
                    latency = t0 - t_sync
            compute += clock() - t0
        return latency, compute

    def _record(self, col: npt.NDArray[np.float64], k: int, ok: bool) -> None:
        """The measured rows of cycle ``k``'s column (the timing rows are :meth:`_cycle`'s)."""
        out, u, drives = self._out, self._u, self.drives
        n1, n2 = self.nodes
        load, motor1 = drives.counts[n1]
        col[T] = k * self.period
        col[R] = out[law.O_R]
        col[THETA] = load * self._rad_per_count  # the load encoder, as a log has it
        col[ERROR] = out[law.O_E]
        col[OMEGA_EST] = out[law.O_OMEGA]
        col[TAU_D] = out[law.O_TAU_D]
        col[TAU1_CMD] = out[law.O_T1]
        col[TAU2_CMD] = out[law.O_T2]
        col[I1_CMD] = u[0]
        col[I2_CMD] = u[1]
        f1, f2 = self._fb.get(n1), self._fb.get(n2)
        if f1 is not None:  # else the last current measured (the setpoints were held too)
            self._i_meas[0] = f1.current_a
        if f2 is not None:
            self._i_meas[1] = f2.current_a
        col[I1_MEAS] = self._i_meas[0]
        col[I2_MEAS] = self._i_meas[1]
        col[LOAD_COUNTS] = load
        col[MOTOR1_COUNTS] = motor1
        col[MOTOR2_COUNTS] = drives.counts[n2][1]
        col[CLAMPED] = out[law.O_CLAMPED]
        col[FEEDBACK_OK] = 1.0 if ok else 0.0


def _drive_side(
    cfg: Config, link: Link, proto: Protocol, stats: LoopStats, lockstep: bool = False
) -> tuple[Any, Any]:
    """(the drives' start-up/checks/shutdown, the builder of the SYNC and the setpoints): the
    DBC protocol's (with a CiA 406 load encoder: :mod:`dad_hil.loop.native_cia406`), the ODrive
    axes', or the CiA 402 master (imported only for that profile: it brings canopen)."""
    if cfg.profile is DriveProfile.CIA402:
        from dad_hil.loop.cia402 import Cia402Drives

        cia = Cia402Drives(cfg, link, stats)
        return cia, cia
    if cfg.profile is DriveProfile.ODRIVE:
        from dad_hil.loop.odrive import OdriveDrives

        od = OdriveDrives(cfg, link, stats, lockstep=lockstep)
        return od, od
    if cfg.load_encoder.present:  # native with a CiA 406 load encoder
        from dad_hil.loop.native_cia406 import EncoderDrives

        nat = EncoderDrives(cfg, link, proto, stats, lockstep=lockstep)
        return nat, nat
    return Drives(cfg, link, proto, stats), proto


def _result(
    ctl: Controller,
    rec: npt.NDArray[np.float64],
    reason: str,
    error: DadHilError | None,
    shutdown: Any = None,
) -> RunResult:
    """A run's series, counters, timing and bus load from the record of its cycles (``ctl`` has run);
    ``shutdown`` what the drive side's shutdown returned (a report by drive name, or None)."""
    rec = rec[:, ~np.isnan(rec[T])]  # drop skipped slots (overruns) and the unrun tail
    st = ctl.stats
    st.cycles = rec.shape[1]
    st.scheduled_cycles = st.cycles + st.skipped_cycles
    series = as_series(rec, LOOP_SIGNALS)
    schedule = schedule_report(
        series,
        period_s=ctl.period,
        lockstep=ctl.lockstep,
        gains=ctl.cfg.control.gains,
        skipped=st.skipped_cycles,
        scheduled=st.scheduled_cycles,
        executed=st.cycles,
        wake_lateness_max_s=ctl.woke_late_max_s,
    )
    if schedule["warning"] is not None:
        st.warnings.append(schedule["warning"])
    timing = timing_summary(series, schedule, period_s=ctl.period, lockstep=ctl.lockstep)
    load = {
        "worst_case_load": ctl.load.worst_load,
        "nominal_load": ctl.load.nominal_load,
        "bitrate": ctl.cfg.bus.bitrate,
        "describe": ctl.load.describe(),
    }
    return RunResult(
        series, st, timing, load, reason, error, shutdown if isinstance(shutdown, dict) else None
    )
