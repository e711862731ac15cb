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
(:func:`timing_limits`, :func:`timing_verdict`). :class:`StallPattern` injects deliberate stalls
(tests and the timing benchmark only).

Safety: anything that can hurt the rig ends in :meth:`Controller.shutdown` -- zero setpoints,
then DISABLE to every drive -- at the end, on Ctrl-C/SIGTERM and on any error. Missing or stale
feedback for ``realtime.stale_feedback_cycles`` cycles, a drive reporting FAULT or leaving
ENABLED, or a bus that keeps refusing frames stops the run (:class:`SafetyStop`) with a line
naming the drive and the reason; an interface that goes down (ENETDOWN from a send or a
receive, see :data:`dad_hil.transport.link.LINK_GONE_ERRNOS`) stops it at once with a line naming the
bus. Error frames are counted and never decoded as data; foreign and malformed frames are counted
and ignored.

Frames go through one :class:`~dad_hil.transport.link.Link` (sends with bounded retries, receives,
the wait for each deadline, the recording); with the in-process emulator it is a
:class:`~dad_hil.transport.link.ServicedLink`, which gives the emulator its turns while the loop
waits, so the loop itself has no emulator hooks.

The law never sees the plant: only the frames on the bus.
"""

from __future__ import annotations

import contextlib
import gc
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TextIO

import can
import numpy as np
import numpy.typing as npt

from dad_hil.config import Config
from dad_hil.control import law
from dad_hil.control.allocations import Allocation, resolve_allocation
from dad_hil.control.law import control_step, make_controller_params, new_controller_state
from dad_hil.control.reference import make_reference_params
from dad_hil.errors import DadHilError, SafetyStop, UsageError
from dad_hil.results.metrics import MEASURED_SIGNALS
from dad_hil.transport.link import Link, SendPolicy, ServicedLink
from dad_hil.wire.busload import ScheduleLoad, schedule_load_from_config
from dad_hil.wire.protocol import (
    Command,
    DriveState,
    ErrorFrameError,
    FaultCode,
    FeedbackFrame,
    Protocol,
    ProtocolError,
    StatusFrame,
)

__all__ = [
    "MAX_SKIPPED_FRACTION",
    "PHASE_LAG_LIMIT_RAD",
    "Controller",
    "LoopStats",
    "RunResult",
    "StallPattern",
    "TimingLimits",
    "percentiles",
    "timing_limits",
    "timing_verdict",
]

# Recorded per cycle, in this order (a superset of the simulator's measured signals).
RT_SIGNALS = (
    *MEASURED_SIGNALS,
    "lateness_s",
    "compute_s",
    "feedback_ok",
    "feedback_latency_s",
    "send_s",
    "sync_s",
)
_R = {name: i for i, name in enumerate(RT_SIGNALS)}
# Plain-int column indices for the per-cycle writes (a dict lookup per value costs µs per cycle).
(
    _T,
    _RR,
    _THETA,
    _ERR,
    _OMEGA,
    _TAUD,
    _TAU1,
    _TAU2,
    _I1C,
    _I2C,
    _I1M,
    _I2M,
    _LC,
    _M1C,
    _M2C,
    _CLAMP,
    _LATE,
    _COMP,
    _FBOK,
    _FBLAT,
    _SEND,
    _SYNC,
) = range(len(RT_SIGNALS))

SEND_POLICY = SendPolicy(attempts=3, timeout_s=0.05, deadline_timeout_s=0.0005, link_gone_raises=True)
"""The controller's sends: 3 attempts per frame within one cycle, back to back (ENOBUFS is
transient; a refusal is a ``CanOperationError``), a short ``bus.send`` timeout for frames of a
cycle (they have a deadline), and a link that is gone stops the run at once
(:data:`dad_hil.transport.link.LINK_GONE_ERRNOS`)."""


POLE_RTOL = 1e-4
"""Relative tolerance of the interval limit: numpy.roots finds a root of multiplicity m only to
~ε^(1/m) (the default (λ + 5)³ comes out as 5.00001), so a hold of exactly 0.1/p must not count."""
PHASE_LAG_LIMIT_RAD = 0.1
"""Phase lag a hold may add at the error dynamics' fastest pole before timing counts as broken."""
MAX_SKIPPED_FRACTION = 0.05
"""Share of the scheduled slots that may be skipped before timing counts as broken."""


@dataclass(frozen=True)
class TimingLimits:
    """When a run's timing broke the control (see :func:`timing_limits`)."""

    pole_rad_s: float
    """Magnitude of the error dynamics' fastest pole p (rad/s)."""
    max_interval_s: float
    """Longest acceptable hold between two SYNCs: PHASE_LAG_LIMIT_RAD / p."""
    max_skipped_fraction: float = MAX_SKIPPED_FRACTION


def timing_limits(k1: float, k2: float, ki: float) -> TimingLimits:
    """The timing a run must keep for the law to be the law it was designed as.

    The law places the tracking error's dynamics at the roots of λ³ + k2·λ² + k1·λ + ki
    (λ² + k2·λ + k1 with ki = 0); let p be the magnitude of the fastest root (numpy.roots of the
    configured gains: (λ + 5)³ → p = 5 rad/s). While no SYNC comes, the drives hold the last
    setpoint: a hold of Δ seconds is a delay, which adds a phase lag of p·Δ rad at that pole --
    the fastest mode is the first to lose its damping. Timing broke the control when the longest
    hold between two SYNCs exceeds 0.1/p seconds (0.1 rad ≈ 5.7° of lag; 20 ms for the defaults)
    or more than 5 % of the scheduled slots were skipped (then it is no longer a 1/T-rate
    controller, even if each single gap is short). The lead developer's definition; the numbers
    are :data:`PHASE_LAG_LIMIT_RAD` and :data:`MAX_SKIPPED_FRACTION`.
    """
    coeffs = [1.0, k2, k1, ki] if ki != 0.0 else [1.0, k2, k1]
    pole = float(np.max(np.abs(np.roots(coeffs))))
    return TimingLimits(pole_rad_s=pole, max_interval_s=PHASE_LAG_LIMIT_RAD / pole)


def timing_verdict(
    limits: TimingLimits, longest_hold_s: float | None, skipped: int, scheduled: int
) -> str | None:
    """The one-line warning when the timing broke the control (``limits``), else None."""
    why: list[str] = []
    if longest_hold_s is not None and longest_hold_s > limits.max_interval_s * (1.0 + POLE_RTOL):
        why.append(
            f"longest interval between SYNCs {longest_hold_s * 1e3:.1f} ms > {limits.max_interval_s * 1e3:.1f} ms"
            f" ({longest_hold_s * limits.pole_rad_s:.2f} rad of lag at the {limits.pole_rad_s:.3g} rad/s pole)"
        )
    frac = skipped / scheduled if scheduled else 0.0
    if frac > limits.max_skipped_fraction:
        why.append(
            f"{skipped} of {scheduled} slots skipped ({frac * 100:.1f} % > {limits.max_skipped_fraction * 100:g} %)"
        )
    if not why:
        return None
    return "timing broke the control: " + "; ".join(why) + " -- the metrics are not those of the designed law"


class StallPattern:
    """Deliberate controller stalls, for tests and the timing benchmark (not a config key).

    Slot k stalls with ``probability`` for a time uniform in (0, ``max_stall_s``], drawn from a
    hash of (``seed``, k): the same slots stall whatever ran before, in lockstep and in real
    time. A stall happens just before the slot's SYNC. In real time the loop really sleeps that
    long, so the ordinary overrun logic skips the slots that passed; in lockstep (no clock) it
    skips round(stall / T) slots, so the SYNC counter jumps just the same. Skipped slots do not
    stall; with stalls up to 20 ms (10 slots skipped on average) ``probability`` 0.011 skips
    about 10 % of the slots.
    """

    def __init__(self, probability: float, max_stall_s: float, seed: int = 0) -> None:
        if not (0.0 <= probability <= 1.0):
            raise UsageError(f"stall probability must be in [0, 1], got {probability}")
        if not (math.isfinite(max_stall_s) and max_stall_s >= 0.0):
            raise UsageError(f"max stall must be a finite number of seconds >= 0, got {max_stall_s}")
        self.probability = float(probability)
        self.max_stall_s = float(max_stall_s)
        self.seed = int(seed)

    def __repr__(self) -> str:
        return f"StallPattern({self.probability:g}, {self.max_stall_s:g}, seed={self.seed})"

    @staticmethod
    def _unit(seed: int, k: int, stream: int) -> float:
        """A uniform number in [0, 1) from (seed, k, stream): splitmix64 (a few integer ops)."""
        m = 0xFFFFFFFFFFFFFFFF
        z = (seed * 0x9E3779B97F4A7C15 + k * 0xBF58476D1CE4E5B9 + stream * 0x94D049BB133111EB + 1) & m
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & m
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & m
        z ^= z >> 31
        return (z >> 11) * (1.0 / (1 << 53))

    def stall_s(self, k: int) -> float:
        """How long the controller stalls before the SYNC of slot ``k`` (0.0: not at all)."""
        if self.probability <= 0.0 or self.max_stall_s <= 0.0:
            return 0.0
        if self._unit(self.seed, k, 0) >= self.probability:
            return 0.0
        return self.max_stall_s * (1.0 - self._unit(self.seed, k, 1))

    @staticmethod
    def lockstep_slots(stall_s: float, period_s: float) -> int:
        """Slots a lockstep loop skips for a stall: round(stall / T), never a multiple of 256 > 0."""
        n = round(stall_s / period_s)
        if n and n % 256 == 0:
            n += 1  # Δcounter = 0 would read as a repeated SYNC, not a jump
        return n


def percentiles(values: npt.NDArray[np.float64]) -> dict[str, float | None]:
    """p50 / p99 / max of a sample (None when empty)."""
    if len(values) == 0:
        return {"p50": None, "p99": None, "max": None}
    return {
        "p50": float(np.percentile(values, 50)),
        "p99": float(np.percentile(values, 99)),
        "max": float(np.max(values)),
    }


@dataclass
class LoopStats:
    """Counters of one run (all JSON-able through :meth:`as_dict`)."""

    cycles: int = 0
    scheduled_cycles: int = 0
    """Slots of the schedule the run covered: executed + skipped."""
    overruns: int = 0
    skipped_cycles: int = 0
    injected_stalls: int = 0
    """Stalls of a :class:`StallPattern` (tests and benchmarks only)."""
    missed_feedback: dict[str, int] = field(default_factory=dict)
    stale_feedback: int = 0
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


@dataclass
class RunResult:
    """What a run produced: the series, the loop statistics, the reason it ended."""

    series: dict[str, npt.NDArray[np.float64]]
    stats: LoopStats
    timing: dict[str, Any]
    bus_load: dict[str, Any]
    stop_reason: str
    error: DadHilError | None = None


class Controller:
    """The controller side of a run, over one python-can bus.

    ``clock`` is injectable so tests can drive it; the law and the protocol are the same objects
    the offline simulator and the emulator use. ``stalls`` injects deliberate stalls before
    SYNCs (:class:`StallPattern`; tests and the timing benchmark). ``service`` is the in-process
    emulator's turn (``InlineEmulator.service``): the bus is then a
    :class:`~dad_hil.transport.link.ServicedLink` that calls it while waiting for frames.
    ``share_gil``: another thread of this process must answer (the embedded emulator), so the
    loop sleeps to each deadline instead of spinning.
    """

    def __init__(
        self,
        cfg: Config,
        bus: can.BusABC,
        *,
        lockstep: bool = False,
        protocol: Protocol | None = None,
        recorder: Callable[[can.Message], None] | None = None,
        allocation: Allocation | str | None = None,
        clock: Callable[[], float] = time.perf_counter,
        status_stream: TextIO | None = None,
        bus_name: str = "bus",
        clear_faults: bool = False,
        share_gil: bool = False,
        service: Callable[[], None] | None = None,
        stalls: StallPattern | None = None,
    ) -> None:
        self.cfg = cfg
        self.stalls = stalls
        self.bus = bus
        # With a thread of the process on the other side, sleep to the deadline (spin 0): a
        # spinning loop would hold the GIL and the CPU the emulator needs to answer.
        spin = 0.0 if share_gil else cfg.realtime.spin_s
        link_args: dict[str, Any] = {
            "name": bus_name,
            "policy": SEND_POLICY,
            "recorder": recorder,
            "stamp": True,
            "clock": clock,
            "spin_s": spin,
        }
        self.link: Link = (
            ServicedLink(bus, service, **link_args) if service is not None else Link(bus, **link_args)
        )
        self.lockstep = lockstep
        self.proto = protocol or Protocol.from_config(cfg)
        self.allocation = resolve_allocation(allocation, cfg.control.allocation)
        self.clock = clock
        self.bus_name = bus_name
        self.clear_faults = clear_faults
        self.share_gil = share_gil
        self.nodes = [d.node_id for d in cfg.drives]
        self.names = {d.node_id: d.name for d in cfg.drives}
        self.stats = LoopStats(missed_feedback={d.name: 0 for d in cfg.drives})
        self.period = cfg.control.period_s
        self.load: ScheduleLoad = schedule_load_from_config(cfg)
        self._c = make_controller_params(cfg, self.proto.current_lsb_a, allocation=self.allocation)
        self._s = new_controller_state()
        self._q = make_reference_params(cfg.control.reference)
        self._out = np.zeros(law.N_OUT)
        self._rad_per_count = 2.0 * math.pi / cfg.rig.sensors.load_encoder_cpr
        # Compile / load the jitted law now, not inside the first cycle (that takes ~1 s).
        control_step(self._c, new_controller_state(), self._q, 0.0, 0.0, 0.0, 0.0, np.zeros(law.N_OUT))
        self._load_unwrap = {n: self.proto.load_unwrapper() for n in self.nodes}
        self._motor_unwrap = {n: self.proto.motor_unwrapper() for n in self.nodes}
        self._last_status: dict[int, StatusFrame] = {}
        self._status_stream = status_stream
        self._enabled = False
        self._fault_code_pending: int | None = None
        self._woke_late_max = 0.0  # real time: latest wake-up after a slot's deadline (pre-skip)

    # --- frames ---------------------------------------------------------------------------

    def _classify(self, msg: can.Message) -> Any:
        """Parse a received frame; count and drop what is not usable data."""
        try:
            parsed = self.proto.parse(msg)
        except ErrorFrameError:
            self.stats.error_frames += 1
            return None
        except ProtocolError:
            self.stats.malformed_frames += 1
            return None
        if parsed is None:
            self.stats.foreign_frames += 1
            return None
        if isinstance(parsed, StatusFrame):
            self._last_status[parsed.node] = parsed
            if self._enabled and parsed.state != DriveState.ENABLED:
                raise SafetyStop(self._drive_problem(parsed.node, parsed.state, parsed.fault))
        return parsed

    def _drive_problem(self, node: int, state: DriveState, fault: FaultCode | None = None) -> str:
        if fault is None:
            st = self._last_status.get(node)
            fault = st.fault if st is not None else None
        name = self.names.get(node, f"node {node}")
        if state == DriveState.FAULT:
            if fault is None or fault == FaultCode.NONE:
                # FEEDBACK says FAULT before the STATUS with the code has arrived.
                self._fault_code_pending = node
                return f"{name} (node {node}) reported FAULT (fault code not received)"
            return f"{name} (node {node}) reported fault {fault.name}"
        return f"{name} (node {node}) left ENABLED (state {state.name})"

    # --- start-up and shutdown ----------------------------------------------------------

    def startup(self, clear_faults: bool = False) -> None:
        """Enable every drive and wait until each reports ENABLED, or fail naming the missing ones."""
        timeout = self.cfg.realtime.startup_timeout_s
        if clear_faults:
            for n in self.nodes:
                self.link.send(self.proto.command(n, Command.FAULT_CLEAR))
        for n in self.nodes:
            if not self.link.send(self.proto.command(n, Command.ENABLE)):
                raise DadHilError(f"{self.bus_name}: cannot send ENABLE to {self.names[n]} (node {n})")
        state: dict[int, DriveState | None] = dict.fromkeys(self.nodes)
        end = self.clock() + timeout
        keepalive = 0.0
        while self.clock() < end and any(s != DriveState.ENABLED for s in state.values()):
            now = self.clock()
            if now >= keepalive:
                # Zero setpoints while waiting keep each drive's watchdog fed from the moment
                # it enables, however slowly the others answer.
                keepalive = now + 0.4 * self.cfg.firmware.watchdog_s
                for n in self.nodes:
                    self.link.send(self.proto.setpoint(n, 0.0, 0))
            msg = self.link.recv(min(end, keepalive) - self.clock())
            if msg is None:
                continue
            parsed = self._classify(msg)
            if isinstance(parsed, StatusFrame | FeedbackFrame) and parsed.node in state:
                state[parsed.node] = parsed.state
                if parsed.state == DriveState.FAULT:
                    fault = parsed.fault if isinstance(parsed, StatusFrame) else None
                    raise SafetyStop(
                        f"{self._drive_problem(parsed.node, DriveState.FAULT, fault)} at start-up;"
                        " clear it with --clear-faults once the cause is fixed"
                    )
        missing = [f"{self.names[n]} (node {n})" for n, s in state.items() if s != DriveState.ENABLED]
        if missing:
            seen = [f"{self.names[n]}: {s.name}" for n, s in state.items() if s is not None]
            raise SafetyStop(
                f"no ENABLED answer within {timeout:g} s from {', '.join(missing)} on {self.bus_name}"
                f" (seen: {', '.join(seen) or 'nothing'}); is the drive powered and on this bus?"
            )
        self._enabled = True
        for n in self.nodes:  # a first zero setpoint also starts each drive's watchdog cleanly
            self.link.send(self.proto.setpoint(n, 0.0, 0))

    def shutdown(self) -> None:
        """Zero both setpoints, then disable every drive; never raises."""
        was = self._enabled
        self._enabled = False
        # Frame by frame: one refused frame (e.g. an ENETDOWN still pending from a link that has
        # come back up) must not keep the others from going out.
        for msg in [self.proto.setpoint(n, 0.0, 0) for n in self.nodes] + [
            self.proto.command(n, Command.DISABLE) for n in self.nodes
        ]:
            with contextlib.suppress(Exception):
                self.link.send(msg)
        if was:
            # Drain briefly so the recording contains the drives' answers.
            end = self.clock() + 0.05
            with contextlib.suppress(Exception):
                while self.clock() < end:
                    if self.link.recv(end - self.clock()) is None:
                        break

    # --- the loop -------------------------------------------------------------------------

    def _apply_os_switches(self) -> list[str]:
        rt = self.cfg.realtime
        warn: list[str] = []
        if rt.sched_fifo_priority > 0:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt.sched_fifo_priority))
            except (PermissionError, OSError, AttributeError) as exc:
                warn.append(
                    f"SCHED_FIFO priority {rt.sched_fifo_priority} not applied ({exc}); running normal"
                )
        if rt.cpu >= 0:
            try:
                os.sched_setaffinity(0, {rt.cpu})
            except (OSError, ValueError, AttributeError) as exc:
                warn.append(f"CPU pinning to {rt.cpu} not applied ({exc})")
        return warn

    def run(self, duration_s: float, should_stop: Callable[[], bool] = lambda: False) -> RunResult:
        """Start up, run ``duration_s`` seconds of cycles, shut down. Never leaves drives enabled.

        Errors that stop the run are returned in ``RunResult.error`` (after shutdown), so the
        caller can still write everything that was recorded.
        """
        n_cycles = max(1, round(duration_s / self.period))
        rec = np.full((len(RT_SIGNALS), n_cycles), np.nan)
        error: DadHilError | None = None
        reason = "completed"
        k = 0
        for w in self._apply_os_switches():
            self.stats.warnings.append(w)
            print(f"dad-hil: warning: {w}", file=sys.stderr)
        gc_frozen = False
        try:
            if self.cfg.realtime.gc_freeze:
                # Before enabling: a full collection takes tens of ms, longer than the watchdog.
                gc.collect()
                gc.freeze()
                gc.disable()
                gc_frozen = True
            self.startup(clear_faults=self.clear_faults)
            old_switch = sys.getswitchinterval()
            if self.share_gil:
                sys.setswitchinterval(1e-4)  # hand the GIL to the emulator thread promptly
            try:
                k = self._cycles(rec, n_cycles, should_stop)
            finally:
                sys.setswitchinterval(old_switch)
            if k < n_cycles:
                reason = "stopped by signal"
        except SafetyStop as exc:
            error, reason = exc, "safety stop"
        except DadHilError as exc:
            error, reason = exc, "error"
        except (can.CanError, OSError) as exc:
            error, reason = DadHilError(f"{self.bus_name}: {exc}"), "bus error"
        finally:
            if gc_frozen:
                gc.enable()
                gc.unfreeze()
            self.shutdown()
            self._count_link()
        node = self._fault_code_pending
        if isinstance(error, SafetyStop) and node is not None:
            # The drain in shutdown() usually brings the drive's STATUS with the fault code.
            st = self._last_status.get(node)
            if st is not None and st.fault != FaultCode.NONE:
                error = SafetyStop(
                    f"{self.names.get(node, node)} (node {node}) reported fault {st.fault.name}"
                )
        rec = rec[:, ~np.isnan(rec[0])]  # drop skipped slots (overruns) and the unrun tail
        self.stats.cycles = rec.shape[1]
        self.stats.scheduled_cycles = self.stats.cycles + self.stats.skipped_cycles
        series = {name: rec[i] for i, name in enumerate(RT_SIGNALS)}
        schedule = self._schedule_report(series)
        timing: dict[str, Any] = {
            "lateness_s": percentiles(series["lateness_s"]),
            "compute_s": percentiles(series["compute_s"]),
            "compute_excluding_send_s": percentiles(series["compute_s"] - series["send_s"]),
            "feedback_latency_s": percentiles(
                series["feedback_latency_s"][~np.isnan(series["feedback_latency_s"])]
            ),
            "period_s": self.period,
            "lockstep": self.lockstep,
            "schedule": schedule,
        }
        if schedule["warning"] is not None:
            self.stats.warnings.append(schedule["warning"])
        load = {
            "worst_case_load": self.load.worst_load,
            "nominal_load": self.load.nominal_load,
            "bitrate": self.cfg.bus.bitrate,
            "describe": self.load.describe(),
        }
        return RunResult(series, self.stats, timing, load, reason, error)

    def _count_link(self) -> None:
        """Copy the link's frame counters into :attr:`stats` (the keys runs have always reported).

        ``tx_retries`` counts every refused attempt, the last one of a failed frame too (as it
        always has), so ``tx_retries >= tx_failures``.
        """
        link, st = self.link, self.stats
        st.frames_sent = link.sent
        st.frames_received = link.received
        st.tx_retries = link.refused
        st.tx_failures = link.failures

    def _schedule_report(self, series: dict[str, npt.NDArray[np.float64]]) -> dict[str, Any]:
        """Scheduled vs executed cycles, skips, the longest SYNC interval, the timing verdict.

        The longest interval is between consecutive SYNCs actually sent, on the loop's clock
        (``sync_s``), however many slots apart. What the control felt is that interval in real
        time; in lockstep the plant does not follow the wall clock but the counter, so there the
        hold is the largest counter step times the period.
        """
        period = self.period
        st = self.stats
        sent = series["sync_s"][~np.isnan(series["sync_s"])]
        intervals = np.diff(sent)
        interval_max = float(intervals.max()) if len(intervals) else None
        steps = np.diff(np.rint(series["t"] / period))
        gap_max = int(steps.max()) if len(steps) else None
        hold = (gap_max * period if gap_max is not None else None) if self.lockstep else interval_max
        g = self.cfg.control.gains
        limits = timing_limits(g.k1, g.k2, g.ki)
        warning = timing_verdict(limits, hold, st.skipped_cycles, st.scheduled_cycles)
        return {
            "scheduled_cycles": st.scheduled_cycles,
            "executed_cycles": st.cycles,
            "skipped_slots": st.skipped_cycles,
            "skipped_fraction": st.skipped_cycles / st.scheduled_cycles if st.scheduled_cycles else 0.0,
            "sync_interval_max_s": interval_max,
            "sync_step_max_cycles": gap_max,
            # How late the loop woke for a slot, before skipping: the stall that caused a skip.
            "wake_lateness_max_s": None if self.lockstep else self._woke_late_max,
            "longest_hold_s": hold,
            "limits": {
                "pole_rad_s": limits.pole_rad_s,
                "max_interval_s": limits.max_interval_s,
                "max_skipped_fraction": limits.max_skipped_fraction,
            },
            "broke_control": warning is not None,
            "warning": warning,
        }

    def _cycles(self, rec: npt.NDArray[np.float64], n_cycles: int, should_stop: Callable[[], bool]) -> int:
        proto, period, clock = self.proto, self.period, self.clock
        nodes = self.nodes
        n1, n2 = nodes[0], nodes[1]
        rt = self.cfg.realtime
        deadline_frac = rt.feedback_deadline_fraction
        stale_limit = rt.stale_feedback_cycles
        link = self.link
        send, recv, sleep = link.send, link.recv, link.sleep
        lockstep_wait = max(rt.startup_timeout_s, 1.0)
        missing_run = dict.fromkeys(nodes, 0)
        tx_fail_run = 0
        u = [0.0, 0.0]
        i_meas = [0.0, 0.0]
        fb: dict[int, FeedbackFrame] = {}
        counts = {n: (0, 0) for n in nodes}
        c, s, q, out = self._c, self._s, self._q, self._out
        status_next = 0.0
        stalls = self.stalls
        start = clock() + 0.001
        k = -1
        while k + 1 < n_cycles:
            k += 1
            if should_stop():
                return k
            deadline = start + k * period
            if not self.lockstep:
                # Absolute schedule: sleep until just before the deadline, then spin (with an
                # emulator thread in this process the link sleeps to the deadline: no spin, it
                # costs ~0.1 ms of lateness, not the emulator's cycle).
                link.wait_until(deadline)
            if stalls is not None:
                pause = stalls.stall_s(k)
                if pause > 0.0:
                    self.stats.injected_stalls += 1
                    if self.lockstep:
                        # No clock to fall behind: skip the slots the stall would have cost.
                        jump = min(stalls.lockstep_slots(pause, period), n_cycles - k)
                        self.stats.skipped_cycles += jump
                        k += jump
                        if k >= n_cycles:
                            break
                        deadline = start + k * period
                    else:
                        time.sleep(pause)  # a real stall: the overrun logic below handles it
            woke = clock()
            if not self.lockstep and woke - deadline > self._woke_late_max:
                self._woke_late_max = woke - deadline
            if not self.lockstep and woke - deadline > period:
                # Overrun (the process was not scheduled in time): skip the slots that have
                # passed instead of firing them back to back with no time for the drives.
                self.stats.overruns += 1
                skipped = int((woke - deadline) // period)
                if skipped % 256 == 0:
                    # Never skip a whole number of SYNC-counter wraps: then Δcounter = 1 in a
                    # log always means "the next cycle" (log analysis relies on it).
                    skipped += 1
                # Slots k .. k+skipped-1 passed; only those inside the run count as skipped.
                self.stats.skipped_cycles += min(skipped, n_cycles - k)
                k += skipped
                if k >= n_cycles:
                    break
                deadline = start + k * period
                while clock() < deadline:  # only after the one-slot bump above
                    sleep(0)
            # Lateness against the absolute grid (start + k·T of the slot used), taken when the
            # SYNC actually goes out -- after any skip and its wait, so it is never re-based.
            t_sync = clock()
            lateness = t_sync - deadline if not self.lockstep else 0.0
            t_nominal = k * period
            sync_sent = send(proto.sync(k & 0xFF), deadline + period)
            if not sync_sent:
                tx_fail_run += 1
            cyc = k & 0xF
            fb.clear()
            latency = math.nan
            # The drives always get their share of the period after the SYNC actually left.
            collect_end = (t_sync + lockstep_wait) if self.lockstep else (t_sync + deadline_frac * period)
            compute = 0.0
            while len(fb) < len(nodes):
                # Past the deadline this only polls: frames that arrived while this thread was
                # not scheduled are still taken, nothing is waited for.
                msg = recv(collect_end - clock())
                if msg is None:
                    if clock() >= collect_end:
                        break
                    continue
                t0 = clock()
                parsed = self._classify(msg)
                if isinstance(parsed, FeedbackFrame) and parsed.node in missing_run:
                    if parsed.cycle != cyc:
                        self.stats.stale_feedback += 1
                    else:
                        fb[parsed.node] = parsed
                        latency = t0 - t_sync
                compute += clock() - t0
            send_before = link.send_s  # this cycle's send_s: the setpoints' time inside bus.send
            t0 = clock()
            ok = True
            for n in nodes:
                f = fb.get(n)
                if f is None:
                    missing_run[n] += 1
                    self.stats.missed_feedback[self.names[n]] += 1
                    ok = False
                    if missing_run[n] >= stale_limit:
                        raise SafetyStop(
                            f"no fresh feedback from {self.names[n]} (node {n}) for {missing_run[n]} cycles"
                            f" (limit {stale_limit}); stopped the rig"
                        )
                    continue
                missing_run[n] = 0
                if f.state != DriveState.ENABLED:
                    raise SafetyStop(self._drive_problem(n, f.state))
                counts[n] = (
                    self._load_unwrap[n].update(f.load_counts),
                    self._motor_unwrap[n].update(f.motor_counts),
                )
            if ok:
                control_step(
                    c, s, q, float(k), float(counts[n1][0]), float(counts[n1][1]), float(counts[n2][1]), out
                )
                u[0] = out[law.O_I1]
                u[1] = out[law.O_I2]
            # else: hold the previous setpoints for this cycle (no new information)
            sent = send(proto.setpoint(n1, u[0], cyc), deadline + period)
            sent &= send(proto.setpoint(n2, u[1], cyc), deadline + period)
            tx_fail_run = 0 if sent else tx_fail_run + 1
            if tx_fail_run >= stale_limit:
                raise DadHilError(
                    f"{self.bus_name}: frames refused for {tx_fail_run} cycles in a row"
                    f" ({link.failures} send failures); is the interface down?"
                )
            compute += clock() - t0
            col = rec[:, k]
            col[_T] = t_nominal
            col[_RR] = out[law.O_R]
            col[_THETA] = counts[n1][0] * self._rad_per_count  # the load encoder, as a log has it
            col[_ERR] = out[law.O_E]
            col[_OMEGA] = out[law.O_OMEGA]
            col[_TAUD] = out[law.O_TAU_D]
            col[_TAU1] = out[law.O_T1]
            col[_TAU2] = out[law.O_T2]
            col[_I1C] = u[0]
            col[_I2C] = u[1]
            f1, f2 = fb.get(n1), fb.get(n2)
            if f1 is not None:
                i_meas[0] = f1.current_a
            if f2 is not None:
                i_meas[1] = f2.current_a
            col[_I1M] = i_meas[0]
            col[_I2M] = i_meas[1]
            col[_LC] = counts[n1][0]
            col[_M1C] = counts[n1][1]
            col[_M2C] = counts[n2][1]
            col[_CLAMP] = out[law.O_CLAMPED]
            col[_LATE] = lateness
            col[_COMP] = compute
            col[_FBOK] = 1.0 if ok else 0.0
            col[_FBLAT] = latency
            col[_SEND] = link.send_s - send_before
            col[_SYNC] = t_sync - start if sync_sent else math.nan
            if self._status_stream is not None and t_sync >= status_next:
                status_next = t_sync + 0.2
                self._status_line(rec, k)
        if self._status_stream is not None:
            self._status_stream.write("\n")
        return n_cycles

    def _status_line(self, rec: npt.NDArray[np.float64], k: int) -> None:
        late = rec[_LATE, : k + 1]
        recent = late[-2000:]
        recent = recent[~np.isnan(recent)]
        p99 = float(np.percentile(recent, 99)) * 1e3 if len(recent) else 0.0
        line = (
            f"\rt={rec[_T, k]:7.2f}s θ={rec[_THETA, k]:+.4f} e={rec[_ERR, k]:+.4f} rad"
            f" i=({rec[_I1C, k]:+.3f},{rec[_I2C, k]:+.3f}) A"
            f" late p99={p99:.2f} ms overruns={self.stats.overruns}"
            f" missed={sum(self.stats.missed_feedback.values())} errfr={self.stats.error_frames}  "
        )
        assert self._status_stream is not None
        self._status_stream.write(line)
        self._status_stream.flush()
