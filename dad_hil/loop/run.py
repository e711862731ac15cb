"""One whole run of the rig, as a library call: :func:`run_rig`.

What ``dad-hil run`` does, without the argument parsing and the printing (tests and benchmarks
call it directly): check the schedule's bus load, open the bus -- or, with
``bus.interface: embedded``, start the emulated rig in this process and open a python-can
virtual bus to it --, build the controller's :class:`~dad_hil.transport.link.Link` (a
:class:`~dad_hil.transport.link.ServicedLink` for the inline emulator; recording into a
:class:`~dad_hil.loop.recording.Recorder` with ``log``), enter the OS switches
(:func:`~dad_hil.loop.ostune.os_switches`), run the :class:`~dad_hil.loop.controller.Controller`,
and build the report: metrics, the loop section, and against the embedded emulator the plant
truth (``true_*`` series from the emulator at each SYNC latch, merged by cycle index after the
run; the law never sees them) with the metrics in plant truth beside the measured ones.
"""

from __future__ import annotations

import contextlib
import dataclasses
import signal
import sys
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from dad_hil import compile_ahead
from dad_hil.config import Config, DriveProfile
from dad_hil.control.law import StepFn
from dad_hil.loop.controller import Controller, RunResult, loop_link
from dad_hil.loop.ostune import os_switches
from dad_hil.loop.recording import Recorder, check_log_path
from dad_hil.loop.status import LoopObserver
from dad_hil.loop.timing import StallPattern
from dad_hil.results.metrics import MetricSpec, compute_metrics, truth_extras, truth_metrics
from dad_hil.results.metrics import warm_up as metrics_warm_up
from dad_hil.signals import stop_on_signals
from dad_hil.transport.bus import EMBEDDED_INTERFACE, BusSpec, open_bus, resolve_bus
from dad_hil.wire.busload import schedule_load_from_config
from dad_hil.wire.cia402 import current_lsb_a
from dad_hil.wire.protocol import Protocol

__all__ = ["RunOutcome", "merge_truth", "run_rig"]

Truth = tuple[npt.NDArray[np.int64], dict[str, npt.NDArray[np.float64]]]
"""The emulator's plant truth: (cycle index per recorded SYNC, ``true_*`` name → values)."""


@dataclass
class RunOutcome:
    """What :func:`run_rig` produced."""

    result: RunResult
    """The controller's series (with ``true_*`` against the embedded emulator), counters, timing."""
    report: dict[str, Any]
    """Plain data for ``run.metrics.json`` and ``--json``: metrics, ``allocation``, ``loop``,
    ``truth``, and ``emulator`` (its counters) against the embedded emulator."""

    def __iter__(self) -> Iterator[Any]:
        """Unpacks as ``result, report``."""
        return iter((self.result, self.report))


def run_rig(
    cfg: Config,
    *,
    bus: str | None = None,
    interface: str | None = None,
    duration: float | None = None,
    log: str | None = None,
    lockstep: bool = False,
    allocation: str | None = None,
    clear_faults: bool = False,
    status: LoopObserver | None = None,
    emulator_thread: bool = False,
    stalls: StallPattern | None = None,
    opened: Callable[[], None] | None = None,
    step: StepFn | None = None,
    ahead: compile_ahead.Ahead | None = None,
) -> RunOutcome:
    """Run the controller over ``bus`` (embedded emulator when configured so) and report.

    ``bus`` / ``interface`` override the config's channel and python-can interface;
    ``duration`` its run length; ``allocation`` its torque allocation. ``log`` records every
    frame (format by suffix). ``emulator_thread`` runs the embedded emulator in a thread of its
    own instead of servicing it inline. ``status`` is told of the loop's progress. ``stalls``
    injects deliberate controller stalls (tests and benchmarks). ``opened`` is called once the bus
    is open (and the embedded emulator started), before the law is compiled and the drives are
    started up (``dad-hil run`` prints its banner there). SIGINT/SIGTERM stop the run
    cleanly at a cycle boundary (``stop_reason`` "stopped by SIGINT"). Errors that stop the run
    are in ``result.error`` after the drives were shut down. ``step`` replaces the law as the
    setpoint source (:attr:`Controller.step`; ``dad-hil identify``'s experiments). ``ahead``: the
    law's compile-ahead (design §15) if the caller started it; else it is started here.
    """
    if log:
        check_log_path(log)  # before anything starts: a bad --log costs nothing
    schedule_load_from_config(cfg).check(cfg.bus.max_load)
    spec = resolve_bus(cfg, bus, interface)
    alloc = allocation or cfg.control.allocation
    if alloc != cfg.control.allocation:
        cfg = cfg.with_changes(**{"control.allocation": alloc})
    seconds = duration if duration is not None else cfg.control.duration_s
    proto = Protocol.from_config(cfg)
    with contextlib.ExitStack() as stack:
        # First in, last out: from here until the recording is finished and the bus shut down,
        # SIGINT/SIGTERM are only noted (a signal raised inside the recorder's close would leave
        # the log unfinished); the run stops at its next safe point instead.
        got = stack.enter_context(stop_on_signals())
        ahead = ahead or stack.enter_context(contextlib.closing(compile_ahead.start_law()))
        emu, link, name = _open(cfg, spec, stack, lockstep, emulator_thread, log)
        if opened is not None:
            opened()
        ahead.join(meanwhile=[metrics_warm_up])
        ctl = Controller(
            cfg,
            link,
            lockstep=lockstep,
            protocol=proto,
            status=status,
            clear_faults=clear_faults,
            stalls=stalls,
        )
        if step is not None:
            ctl.step = step
        with os_switches(cfg.realtime, share_gil=emu is not None) as warnings:
            for w in warnings:
                print(f"dad-hil: warning: {w}", file=sys.stderr)
            result = ctl.run(seconds, should_stop=lambda: bool(got))
        result.stats.warnings[:0] = warnings  # the OS's first, as they were raised first
        if got:
            result.stop_reason = f"stopped by {signal.Signals(got[0]).name}"
        emulator_stats = _as_plain(emu.stats) if emu is not None else None
    # After the with-block: the emulator (and its thread, if any) has stopped.
    truth = _truth(emu, ctl, lockstep)
    if truth is not None:
        merge_truth(result.series, cfg.control.period_s, *truth)
    metric_spec = MetricSpec.from_config(cfg, alloc, current_lsb_a(cfg))
    report = _report(result, metric_spec, alloc, name, lockstep, stalls, truth is not None)
    if log:
        report["loop"]["log"] = log
    if emulator_stats is not None:
        report["emulator"] = emulator_stats
    return RunOutcome(result, report)


def _truth(emu: Any, ctl: Controller, lockstep: bool) -> Truth | None:
    """The embedded emulator's plant truth, keyed by the controller's cycle index. ODrive in real
    time has no SYNC: the rig's latch count is not the cycle index, so each cycle gets the latch
    whose estimate it took, from the receive times the drive side kept (``estimate_stamps``)."""
    if emu is None:
        return None
    stamps = getattr(ctl.drives, "estimate_stamps", None)
    if stamps is not None and not lockstep:
        return emu.emulator.truth_at(stamps)
    return emu.emulator.truth()


def _open(
    cfg: Config,
    spec: BusSpec,
    stack: contextlib.ExitStack,
    lockstep: bool,
    emulator_thread: bool,
    log: str | None,
) -> tuple[Any, Any, str]:
    """(embedded emulator or None, the controller's link, the bus's name), entered on ``stack``."""
    recorder = stack.enter_context(Recorder(log)) if log else None
    if spec.interface != EMBEDDED_INTERFACE:
        bus = open_bus(*spec)
        stack.callback(bus.shutdown)
        name = spec.describe()
        return None, loop_link(bus, cfg, name=name, recorder=recorder), name
    from firmware_model.embedded import EmbeddedEmulator, InlineEmulator  # harness, not law

    # No trailing digits: python-can's log writers read them as a channel number (BLF fails
    # on "...-a1234567" > 65535); this way every frame logs on one channel.
    channel = f"dad-hil-embedded-{uuid.uuid4().hex[:8]}-bus"
    kind: Any = EmbeddedEmulator if emulator_thread else InlineEmulator
    if cfg.profile is DriveProfile.CIA402:
        # canopen's thread answers; in lockstep the link waits until it has (EmbeddedCia402Rig.service)
        kind, emulator_thread = _cia402_rig(cfg, lockstep), not lockstep
    elif cfg.profile is DriveProfile.ODRIVE:
        from firmware_model.odrive.embedded import EmbeddedOdriveRig  # harness, not law

        kind, emulator_thread = EmbeddedOdriveRig, False  # serviced by the controller's link
    emu: Any = stack.enter_context(kind(cfg, channel, lockstep=lockstep))
    # Before the first SYNC. The recording stays in the emulator until the run is over.
    emu.emulator.record_truth()
    bus = open_bus("virtual", channel, spec.bitrate, spec.fd, {"receive_own_messages": False})
    stack.callback(bus.shutdown)
    name = "embedded emulator"
    service = None if emulator_thread else emu.service
    link = loop_link(bus, cfg, name=name, recorder=recorder, service=service, peer_in_process=True)
    return emu, link, name


def _cia402_rig(cfg: Config, lockstep: bool) -> Any:
    """The embedded CiA 402 rig's class (lockstep or real time; its faults are those of
    :data:`~dad_hil.fault_spec.CIA402_FAULT_KINDS`, checked with the config)."""
    from firmware_model.cia402.embedded import EmbeddedCia402Rig  # harness, not law

    return EmbeddedCia402Rig


def _report(
    result: RunResult,
    spec: MetricSpec,
    alloc: str,
    name: str,
    lockstep: bool,
    stalls: StallPattern | None,
    has_truth: bool,
) -> dict[str, Any]:
    """The run's report: metrics, allocation, the loop section, the truth section."""
    report: dict[str, Any] = {}
    if result.stats.cycles:
        report.update(compute_metrics(result.series, spec))
    report["allocation"] = alloc
    report["loop"] = {
        "stop_reason": result.stop_reason,
        "error": str(result.error) if result.error else None,
        **result.stats.as_dict(),
        "lateness_s": result.timing["lateness_s"],
        "compute_s": result.timing["compute_s"],
        "compute_excluding_send_s": result.timing["compute_excluding_send_s"],
        "feedback_latency_s": result.timing["feedback_latency_s"],
        "lockstep": lockstep,
        "timing": result.timing["schedule"],
        "bus": name,
        "bus_load_worst_case": result.bus_load["worst_case_load"],
        "bus_load_nominal": result.bus_load["nominal_load"],
        "bus_bitrate": result.bus_load["bitrate"],
        "shutdown": result.shutdown,
    }
    if stalls is not None:
        report["loop"]["injected_stall_pattern"] = {
            "probability": stalls.probability,
            "max_stall_s": stalls.max_stall_s,
            "seed": stalls.seed,
        }
    report["truth"] = (
        {"available": True, "source": "embedded emulator (true_* series, recorded at each SYNC latch)"}
        if has_truth
        else {"available": False, "source": "not available (external bus)"}
    )
    if has_truth and result.stats.cycles:
        report["truth"].update(_truth_section(result.series, spec))
    return report


def _truth_section(series: dict[str, npt.NDArray[np.float64]], spec: MetricSpec) -> dict[str, Any]:
    """Truth metrics of a run, or how many cycles lack a truth row (then no metrics: they would
    silently be of a different run length than the measured ones)."""
    missing = int(np.count_nonzero(np.isnan(series["true_theta"])))
    if missing:
        return {"missing_cycles": missing}
    return {**truth_metrics(series, spec), **truth_extras(series)}


def merge_truth(
    series: dict[str, npt.NDArray[np.float64]],
    period_s: float,
    ticks: npt.NDArray[np.int64],
    truth: dict[str, npt.NDArray[np.float64]],
) -> None:
    """Add the emulator's ``true_*`` rows to the run's ``series`` by cycle index (in place).

    The run's cycle k is t / T (exact: t is recorded as k·T); ``ticks`` is the emulator's
    unwrapped SYNC counter per recorded row. A cycle with no truth row gets NaN.
    """
    k = np.rint(series["t"] / period_s).astype(np.int64)
    rows = np.zeros(len(k), dtype=np.int64)
    found = np.zeros(len(k), dtype=bool)
    if len(ticks):
        order = np.argsort(ticks, kind="stable")
        pos = np.minimum(np.searchsorted(ticks[order], k), len(ticks) - 1)
        rows = order[pos]
        found = ticks[rows] == k
    for name, values in truth.items():
        merged = np.full(len(k), np.nan)
        merged[found] = values[rows[found]]
        series[name] = merged


def _as_plain(obj: Any) -> Any:
    """Dataclasses and dicts as plain JSON-able data (the emulator's counters)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {k: _as_plain(v) for k, v in dataclasses.asdict(obj).items()}
    if isinstance(obj, dict):
        return {str(k): _as_plain(v) for k, v in obj.items()}
    return obj
