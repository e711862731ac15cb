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

This module parses the arguments and prints; the run itself is :func:`dad_hil.loop.run.run_rig`.
It says what it is about to do as soon as the bus is open (one banner line on stderr: bus,
drives, profile, rate, duration, log, output folder), before the law's compilation and the
drives' start-up, which take seconds; while running, a status line on a terminal or a progress line every few seconds on a
pipe or a log (none with ``--quiet``); at the end the metrics, the scheduled vs executed
cycles and skipped slots, what became of each drive at shutdown, and where every file went.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dad_hil.commands import _faults, _shared, add_command_parser
from dad_hil.config import Config
from dad_hil.control.allocations import ALLOCATIONS
from dad_hil.errors import DadHilError

if TYPE_CHECKING:
    from dad_hil.liveview import LiveServer
    from dad_hil.loop.status import LoopObserver
    from dad_hil.loop.timing import StallPattern

# The loop, the law, python-can (which imports asammdf) and the figures are imported in main,
# after the banner: they take seconds, and the banner is what says the command has started.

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
        "--duration",
        type=_shared.positive_float,
        metavar="S",
        help="seconds to run (default: the config's control.duration_s)",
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
        "--allocation",
        choices=[a.value for a in ALLOCATIONS],
        help="torque allocation (default: the config's control.allocation)",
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
        "--quiet", "-q", action="store_true", help="no status or progress lines while the loop runs"
    )
    p.add_argument(
        "--inject-stalls",
        type=_stall_pattern,
        metavar="P,MAX_S[,SEED]",
        help="TEST/BENCHMARK AID, not for rig work: before each slot's SYNC stall with probability P"
        " for up to MAX_S seconds (seeded; real time: really sleeps; lockstep: skips round(stall/T)"
        " slots). 0.011,0.02 skips ~10 %% of the slots",
    )
    p.add_argument(
        "--live",
        nargs="?",
        const=LIVE_PORT,
        type=_port,
        metavar="PORT",
        help=f"serve a live view of the run on http://127.0.0.1:PORT/ (default port {LIVE_PORT};"
        " 0 picks a free one and prints it)",
    )
    _faults.add_fault_arg(p, "the embedded emulator (bus.interface: embedded only)")
    p.set_defaults(func=main)


LIVE_PORT = 8765
"""``--live`` without a port (:data:`dad_hil.liveview.DEFAULT_PORT`, not imported here: it is not cheap)."""


def _port(text: str) -> int:
    """argparse type of ``--live``: a TCP port, 0 for any free one."""
    try:
        port = int(text)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"expected a TCP port 0..65535, got {text!r}")
    return port


@contextlib.contextmanager
def _live(args: argparse.Namespace, cfg: Config) -> Iterator[LiveServer | None]:
    """The live view's server while the run lasts (``--live``), else None; says where on stderr."""
    if args.live is None:
        yield None
        return
    from dad_hil.liveview import LiveFeed, LiveServer

    with LiveServer(LiveFeed(), [d.name for d in cfg.drives], cfg.control.period_s, args.live) as server:
        print(f"dad-hil run: live view on {server.url}", file=sys.stderr, flush=True)
        yield server


def _stall_pattern(text: str) -> StallPattern:
    """argparse type of ``--inject-stalls``: ``P,MAX_S`` or ``P,MAX_S,SEED``."""
    from dad_hil.loop.timing import StallPattern  # only when the option is given: it is not cheap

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


def main(args: argparse.Namespace) -> int:
    """Run ``run``."""
    from dad_hil import compile_ahead

    # First of all: on a cold kernel cache the law compiles in a child from now on, while this
    # process imports, starts the emulator and compiles its physics (docs/design.md §15).
    with contextlib.closing(compile_ahead.start_law()) as ahead:
        return _main(args, ahead)


def _main(args: argparse.Namespace, ahead: Any) -> int:
    """``run`` with the law's compile-ahead started."""
    cfg = _faults.with_faults(_shared.load(args), args.fault)
    from dad_hil.transport.bus import EMBEDDED_INTERFACE, resolve_bus

    if args.fault and resolve_bus(cfg, args.bus, args.interface).interface != EMBEDDED_INTERFACE:
        raise DadHilError(
            "--fault needs the embedded emulator (bus.interface: embedded);"
            " against another bus give --fault to the dad-hil emulate that answers on it"
        )
    out = _shared.out_dir(args, "run") if args.out else None

    def opened() -> None:
        # Once the bus is open (a bus that will not open stays one error line), before the law's
        # compilation and the drives' start-up, which take seconds. Not under --json: there
        # stderr carries only what needs attention.
        if not args.json:
            print(banner(cfg, args, out), file=sys.stderr, flush=True)

    with _live(args, cfg) as live:
        outcome = _run(args, cfg, opened, live, ahead)
    result, report = outcome.result, outcome.report
    written = _write(args, out, result, report)
    # Where everything went, the recording included (the summary above is only the start).
    files = [*written, *([Path(args.log)] if args.log and Path(args.log).exists() else [])]
    if args.json:
        _shared.print_json(report)
        if not clean_shutdown(report["loop"]):  # in the JSON anyway; on stderr when it needs a look
            print(f"dad-hil: {shutdown_line(report['loop'])}", file=sys.stderr)
        if files:
            _shared.print_wrote(files, out, json_mode=True)
    else:
        _print_human(report)
        print(shutdown_line(report["loop"]))
        _shared.print_wrote(files, out)
    warning = report["loop"]["timing"]["warning"]
    if warning is not None:
        print(f"dad-hil: warning: {warning}", file=sys.stderr)
    if result.error is not None:
        print(f"dad-hil: error: {result.error}", file=sys.stderr)
        return 1
    if result.stop_reason.startswith("stopped by"):
        # The shell's convention: 128 + the signal that stopped the run (130 SIGINT, 143 SIGTERM).
        name = result.stop_reason.removeprefix("stopped by ").strip()
        return 128 + signal.Signals[name] if name in signal.Signals.__members__ else EXIT_SIGNAL
    return 0


def _run(args: argparse.Namespace, cfg: Config, opened: Any, live: LiveServer | None, ahead: Any) -> Any:
    """:func:`~dad_hil.loop.run.run_rig` with the arguments; the live view told how it ended."""
    from dad_hil.loop.run import run_rig
    from dad_hil.loop.status import Observers

    status = _observer(args)
    if live is not None:
        status = live.feed if status is None else Observers(status, live.feed)
    outcome = run_rig(
        cfg,
        bus=args.bus,
        interface=args.interface,
        duration=args.duration,
        log=args.log,
        lockstep=args.lockstep,
        allocation=args.allocation,
        clear_faults=args.clear_faults,
        status=status,
        emulator_thread=args.emulator_thread,
        stalls=args.inject_stalls,
        opened=opened,
        ahead=ahead,
    )
    if live is not None:
        result = outcome.result
        live.finish(result.stop_reason, result.shutdown, shutdown_line(outcome.report["loop"]))
    return outcome


def banner(cfg: Config, args: argparse.Namespace, out: Path | None) -> str:
    """The start line: bus, drives and profile, rate and duration, allocation, log, output folder.

    From the config and the arguments alone (nothing slow imported yet): ``--bus`` without
    ``--interface`` is SocketCAN, as :func:`dad_hil.transport.bus.resolve_bus` has it.
    """
    interface = args.interface or ("socketcan" if args.bus else cfg.bus.interface)
    if interface == "embedded":
        bus = "embedded emulator (in-process virtual bus)"
    else:
        bus = f"{interface} {args.bus or cfg.bus.channel} @ {cfg.bus.bitrate / 1e3:g} kbit/s"
    drives = ", ".join(f"{d.name}=node {d.node_id}" for d in cfg.drives)
    duration = args.duration if args.duration is not None else cfg.control.duration_s
    mode = "lockstep" if args.lockstep else "real time"
    return (
        f"dad-hil run: bus {bus}; drives {drives} ({cfg.profile}); {1 / cfg.control.period_s:g} Hz"
        f" for {duration:g} s ({mode}); allocation {args.allocation or cfg.control.allocation};"
        f" log {args.log or 'none'}; out {out if out is not None else 'none (no --out)'}"
    )


def _observer(args: argparse.Namespace) -> LoopObserver | None:
    """On a terminal the status line; on a pipe or a log a line every few seconds; none if quiet."""
    if args.json or args.quiet:
        return None
    from dad_hil.loop.status import ProgressLines, StatusLine

    return StatusLine(sys.stderr) if sys.stderr.isatty() else ProgressLines(sys.stderr)


def _write(args: argparse.Namespace, out: Path | None, result: Any, report: dict[str, Any]) -> list[Path]:
    """The output folder's files (none without ``--out`` or without a cycle run)."""
    if out is None or not result.stats.cycles:
        return []
    from dad_hil.results.output import write_run

    return write_run(
        "run",
        result.series,
        report,
        out_dir=out,
        series_format=args.series,
        plot_dir=None if args.no_plots else out,
        title=f"dad-hil run: {report['allocation']} ({report['loop']['bus']})",
    )


def clean_shutdown(loop: dict[str, Any]) -> bool:
    """Whether every drive answered its shutdown as zeroed and disabled."""
    from dad_hil.loop.drives import ZEROED_AND_DISABLED

    outcome = loop.get("shutdown")
    return outcome is not None and all(v == ZEROED_AND_DISABLED for v in outcome.values())


def shutdown_line(loop: dict[str, Any]) -> str:
    """What became of the drives when the loop stopped (the loop's own account of its shutdown)."""
    outcome = loop.get("shutdown")
    reason = loop["stop_reason"]
    if outcome is None:  # a drive side that reports no outcome (both profiles report one now)
        return f"shutdown ({reason}): torque 0 and disable voltage sent to every drive (outcome not reported)"
    if clean_shutdown(loop):
        return f"shutdown ({reason}): both drives zeroed and disabled ({', '.join(outcome)})"
    return f"shutdown ({reason}): " + "; ".join(f"{name} {what}" for name, what in outcome.items())


def missed_line(missed: dict[str, int]) -> str:
    """Missed feedback by drive for people: ``drive1 1, drive2 0`` (``--json`` keeps the dict)."""
    return ", ".join(f"{name} {count}" for name, count in missed.items()) or "none"


def _print_human(report: dict[str, Any]) -> None:
    from dad_hil.results.metrics import METRIC_KEYS, TRUTH_EXTRA_KEYS

    loop = report["loop"]
    if "iae" in report and "iae" in report.get("truth", {}):
        _shared.print_measured_truth_table({report["allocation"]: report}, METRIC_KEYS, TRUTH_EXTRA_KEYS)
    elif "iae" in report:
        _shared.print_metrics_table({report["allocation"]: report}, METRIC_KEYS)
    late, comp, fbl = loop["lateness_s"], loop["compute_s"], loop["feedback_latency_s"]

    def ms(v: float | None) -> str:
        return "—" if v is None else f"{v * 1e3:.3f} ms"

    tim = loop["timing"]
    print(
        f"loop: {tim['executed_cycles']} of {tim['scheduled_cycles']} scheduled cycles executed,"
        f" {tim['skipped_slots']} slots skipped ({loop['stop_reason']}), lateness p50/p99/max"
        f" {ms(late['p50'])} / {ms(late['p99'])} / {ms(late['max'])}, overruns {loop['overruns']}"
    )
    print(
        f"      compute p50/p99 {ms(comp['p50'])} / {ms(comp['p99'])}, feedback latency p50/p99/max"
        f" {ms(fbl['p50'])} / {ms(fbl['p99'])} / {ms(fbl['max'])}"
    )
    print(
        f"      missed feedback {missed_line(loop['missed_feedback'])},"
        f" stale {loop['stale_feedback']}, error frames {loop['error_frames']}, malformed {loop['malformed_frames']},"
        f" foreign {loop['foreign_frames']}, tx failures {loop['tx_failures']}"
    )
    print(
        f"      bus {loop['bus']}: worst-case load {loop['bus_load_worst_case'] * 100:.1f} %"
        f" of {loop['bus_bitrate'] / 1e3:g} kbit/s"
    )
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


__all__ = ["DadHilError", "add_subparser", "banner", "main", "shutdown_line"]
