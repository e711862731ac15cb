"""``dad-hil run``: control the rig over a CAN bus in real time.

With no bus configured (``bus.interface: embedded``, the default) the emulated rig runs inside
this process on a python-can virtual bus -- no hardware, no kernel modules. ``--bus vcan0``
drives whatever answers on SocketCAN vcan0 (``dad-hil emulate --bus vcan0`` in another shell),
and a config naming ``can0`` or any python-can interface drives physical amplifiers with no
code change.

Against the embedded emulator the run also records the plant truth (``true_*`` series, from the
emulator at each SYNC latch, merged into the run's series by cycle index after the run; the law
never sees them), and the report's ``truth`` section carries the metrics in plant truth (the
same keys as the measured ones, :func:`dad_hil.results.metrics.truth_metrics`) beside them. A separate
emulator or real drives have no truth to give.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from dad_hil.commands import _shared, add_command_parser
from dad_hil.config import Config
from dad_hil.control.allocations import ALLOCATIONS
from dad_hil.errors import DadHilError
from dad_hil.loop.controller import Controller, RunResult, StallPattern
from dad_hil.loop.recording import Recorder
from dad_hil.results.metrics import (
    METRIC_KEYS,
    TRUTH_EXTRA_KEYS,
    MetricSpec,
    compute_metrics,
    truth_extras,
    truth_metrics,
)
from dad_hil.results.output import ensure_out_dir, write_figures, write_metrics, write_series
from dad_hil.transport.bus import EMBEDDED_INTERFACE, open_bus, resolve_bus
from dad_hil.wire.busload import schedule_load_from_config
from dad_hil.wire.protocol import Protocol

EXIT_SIGNAL = 130


def add_subparser(sub: Any) -> None:
    """Register ``run``."""
    p = add_command_parser(sub, "run", __doc__)
    _shared.add_config_arg(p)
    p.add_argument(
        "--bus", metavar="CHANNEL", help="CAN channel, e.g. vcan0 or can0 (SocketCAN unless --interface)"
    )
    p.add_argument(
        "--interface", metavar="NAME", help="python-can interface (socketcan, pcan, kvaser, virtual, ...)"
    )
    p.add_argument(
        "--duration", type=_shared.positive_float, metavar="S", help="seconds to run (default: config)"
    )
    p.add_argument(
        "--log", metavar="FILE", help="record every frame; format by suffix (.blf .asc .log .csv .trc .mf4)"
    )
    p.add_argument("--out", metavar="DIR", help="write series, metrics and figures here")
    p.add_argument("--series", choices=("npz", "csv"), default="npz", help="time-series file format")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="no deadlines: wait for each cycle's feedback (lockstep emulator)",
    )
    p.add_argument(
        "--allocation", choices=[a.value for a in ALLOCATIONS], help="torque allocation (default: config)"
    )
    p.add_argument(
        "--clear-faults", action="store_true", help="send FAULT_CLEAR to the drives before enabling"
    )
    p.add_argument(
        "--emulator-thread",
        action="store_true",
        help="embedded bus only: run the emulator in its own thread instead of servicing it inline"
        " (closer to a separate device; needs an idle machine to keep 1 kHz)",
    )
    p.add_argument(
        "--json", action="store_true", help="print only JSON (metrics + loop statistics) on stdout"
    )
    p.add_argument(
        "--inject-stalls",
        type=_stall_pattern,
        metavar="P,MAX_S[,SEED]",
        help="TEST/BENCHMARK AID, not for rig work: before each slot's SYNC stall with probability P"
        " for up to MAX_S seconds (seeded; real time: really sleeps; lockstep: skips round(stall/T)"
        " slots). 0.011,0.02 skips ~10 %% of the slots",
    )
    p.set_defaults(func=main)


def _stall_pattern(text: str) -> StallPattern:
    """argparse type of ``--inject-stalls``: ``P,MAX_S`` or ``P,MAX_S,SEED``."""
    parts = text.split(",")
    try:
        if len(parts) not in (2, 3):
            raise ValueError
        seed = int(parts[2]) if len(parts) == 3 else 0
        pattern = StallPattern(float(parts[0]), float(parts[1]), seed)
    except ValueError as exc:
        why = f": {exc}" if str(exc) else ""
        raise argparse.ArgumentTypeError(f"expected P,MAX_S[,SEED], got {text!r}{why}") from None
    if pattern.max_stall_s > 1.0:
        raise argparse.ArgumentTypeError(f"MAX_S is at most 1 s, got {pattern.max_stall_s:g}")
    return pattern


def execute(
    cfg: Config,
    *,
    bus_arg: str | None = None,
    interface_arg: str | None = None,
    duration: float | None = None,
    log: str | None = None,
    lockstep: bool = False,
    allocation: str | None = None,
    clear_faults: bool = False,
    status: bool = False,
    emulator_thread: bool = False,
    stalls: StallPattern | None = None,
) -> tuple[RunResult, dict[str, Any]]:
    """Run the controller (embedded emulator when configured) and return (result, report).

    ``stalls`` injects deliberate controller stalls (tests and benchmarks). With the embedded
    emulator, the plant truth it recorded is merged into ``result.series`` (``true_*``, by cycle
    index) after the run, and ``report["truth"]`` says whether there is any.
    """
    load = schedule_load_from_config(cfg)
    load.check(cfg.bus.max_load)
    spec = resolve_bus(cfg, bus_arg, interface_arg)
    alloc = allocation or cfg.control.allocation
    if alloc != cfg.control.allocation:
        cfg = cfg.with_changes(**{"control.allocation": alloc})
    seconds = duration if duration is not None else cfg.control.duration_s
    proto = Protocol.from_config(cfg)
    embedded = spec.interface == EMBEDDED_INTERFACE
    emulator_stats: dict[str, Any] | None = None
    truth: tuple[npt.NDArray[np.int64], dict[str, npt.NDArray[np.float64]]] | None = None
    with contextlib.ExitStack() as stack:
        service = None
        emu: Any = None
        if embedded:
            from firmware_model.embedded import EmbeddedEmulator, InlineEmulator  # harness, not law

            # No trailing digits: python-can's log writers read them as a channel number
            # (BLF fails on "...-a1234567" > 65535); this way every frame logs on one channel.
            channel = f"dad-hil-embedded-{uuid.uuid4().hex[:8]}-bus"
            if emulator_thread:
                emu = stack.enter_context(EmbeddedEmulator(cfg, channel, lockstep=lockstep))
            else:
                emu = stack.enter_context(InlineEmulator(cfg, channel, lockstep=lockstep))
                service = emu.service
            # Before the first SYNC. The recording stays in the emulator until the run is over.
            emu.emulator.record_truth()
            bus = open_bus("virtual", channel, spec.bitrate, spec.fd, {"receive_own_messages": False})
            name = "embedded emulator"
        else:
            bus = open_bus(*spec)
            name = spec.describe()
        stack.callback(bus.shutdown)
        recorder = stack.enter_context(Recorder(log)) if log else None
        got = stack.enter_context(_shared.stop_on_signals())
        ctl = Controller(
            cfg,
            bus,
            lockstep=lockstep,
            protocol=proto,
            recorder=recorder,
            status_stream=sys.stderr if status and sys.stderr.isatty() else None,
            bus_name=name,
            clear_faults=clear_faults,
            share_gil=embedded,
            service=service,
            stalls=stalls,
        )
        result = ctl.run(seconds, should_stop=lambda: bool(got))
        if got:
            result.stop_reason = f"stopped by {signal.Signals(got[0]).name}"
        if emu is not None:
            emulator_stats = _as_plain(emu.stats)
    if emu is not None:
        # After the with-block: the emulator (and its thread, if any) has stopped.
        truth = emu.emulator.truth()
    if truth is not None:
        merge_truth(result.series, cfg.control.period_s, *truth)
    report: dict[str, Any] = {}
    metric_spec = MetricSpec.from_config(cfg, alloc, proto.current_lsb_a)
    if result.stats.cycles:
        report.update(compute_metrics(result.series, metric_spec))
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
    }
    if stalls is not None:
        report["loop"]["injected_stall_pattern"] = {
            "probability": stalls.probability,
            "max_stall_s": stalls.max_stall_s,
            "seed": stalls.seed,
        }
    report["truth"] = (
        {"available": True, "source": "embedded emulator (true_* series, recorded at each SYNC latch)"}
        if truth is not None
        else {"available": False, "source": "not available (external bus)"}
    )
    if truth is not None and result.stats.cycles:
        report["truth"].update(_truth_section(result.series, metric_spec))
    if log:
        report["loop"]["log"] = log
    if emulator_stats is not None:
        report["emulator"] = emulator_stats
    return result, report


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
    import dataclasses

    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {k: _as_plain(v) for k, v in dataclasses.asdict(obj).items()}
    if isinstance(obj, dict):
        return {str(k): _as_plain(v) for k, v in obj.items()}
    return obj


def main(args: argparse.Namespace) -> int:
    """Run ``run``."""
    cfg = _shared.load(args)
    out = ensure_out_dir(Path(args.out)) if args.out else None
    result, report = execute(
        cfg,
        bus_arg=args.bus,
        interface_arg=args.interface,
        duration=args.duration,
        log=args.log,
        lockstep=args.lockstep,
        allocation=args.allocation,
        clear_faults=args.clear_faults,
        status=not args.json,
        emulator_thread=args.emulator_thread,
        stalls=args.inject_stalls,
    )
    if out is not None and result.stats.cycles:
        prefix = out / "run"
        write_series(result.series, prefix, args.series)
        write_metrics(report, out / "run.metrics.json")
        if not args.no_plots:
            write_figures(
                result.series, prefix, f"dad-hil run: {report['allocation']} ({report['loop']['bus']})"
            )
    if args.json:
        _shared.print_json(report)
    else:
        _print_human(report)
    warning = report["loop"]["timing"]["warning"]
    if warning is not None:
        print(f"dad-hil: warning: {warning}", file=sys.stderr)
    if result.error is not None:
        print(f"dad-hil: error: {result.error}", file=sys.stderr)
        return 1
    if result.stop_reason.startswith("stopped by"):
        return EXIT_SIGNAL
    return 0


def _print_human(report: dict[str, Any]) -> None:
    loop = report["loop"]
    if "iae" in report and "iae" in report.get("truth", {}):
        _shared.print_measured_truth_table({report["allocation"]: report}, METRIC_KEYS, TRUTH_EXTRA_KEYS)
    elif "iae" in report:
        _shared.print_metrics_table({report["allocation"]: report}, METRIC_KEYS)
    late, comp, fbl = loop["lateness_s"], loop["compute_s"], loop["feedback_latency_s"]

    def ms(v: float | None) -> str:
        return "—" if v is None else f"{v * 1e3:.3f} ms"

    print(
        f"loop: {loop['cycles']} cycles ({loop['stop_reason']}), lateness p50/p99/max"
        f" {ms(late['p50'])} / {ms(late['p99'])} / {ms(late['max'])}, overruns {loop['overruns']}"
    )
    print(
        f"      compute p50/p99 {ms(comp['p50'])} / {ms(comp['p99'])}, feedback latency p50/p99/max"
        f" {ms(fbl['p50'])} / {ms(fbl['p99'])} / {ms(fbl['max'])}"
    )
    print(
        f"      missed feedback {loop['missed_feedback']},"
        f" stale {loop['stale_feedback']}, error frames {loop['error_frames']}, malformed {loop['malformed_frames']},"
        f" foreign {loop['foreign_frames']}, tx failures {loop['tx_failures']}"
    )
    print(
        f"      bus {loop['bus']}: worst-case load {loop['bus_load_worst_case'] * 100:.1f} %"
        f" of {loop['bus_bitrate'] / 1e3:g} kbit/s"
    )
    tim = loop["timing"]
    step = tim["sync_step_max_cycles"]
    print(
        f"timing: {tim['executed_cycles']} of {tim['scheduled_cycles']} scheduled cycles executed,"
        f" {tim['skipped_slots']} slots skipped ({tim['skipped_fraction'] * 100:.2f} %),"
        f" longest SYNC interval {ms(tim['sync_interval_max_s'])}"
        f" (largest counter step {'—' if step is None else step})"
        + (
            f", hold {ms(tim['longest_hold_s'])} of plant time"
            if loop["lockstep"]
            else f", latest wake-up {ms(tim['wake_lateness_max_s'])} after a deadline"
        )
        + f"; limit {ms(tim['limits']['max_interval_s'])}"
        f" / {tim['limits']['max_skipped_fraction'] * 100:g} % skipped"
    )
    truth = report.get("truth", {})
    print(f"truth: {truth.get('source', 'not available')}")


__all__ = ["DadHilError", "add_subparser", "execute", "main", "merge_truth"]
