"""``dad-hil run``: control the rig over a CAN bus in real time.

With no bus configured (``bus.interface: embedded``, the default) the emulated rig runs inside
this process on a python-can virtual bus -- no hardware, no kernel modules. ``--bus vcan0``
drives whatever answers on SocketCAN vcan0 (``dad-hil emulate --bus vcan0`` in another shell),
and a config naming ``can0`` or any python-can interface drives physical amplifiers with no
code change.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import uuid
from pathlib import Path
from typing import Any

from dad_hil.allocations import ALLOCATIONS
from dad_hil.bus import EMBEDDED_INTERFACE, open_bus, resolve_bus
from dad_hil.busload import schedule_load_from_config
from dad_hil.commands import _shared
from dad_hil.config import Config
from dad_hil.errors import DadHilError
from dad_hil.metrics import METRIC_KEYS, MetricSpec, compute_metrics
from dad_hil.output import ensure_out_dir, write_figures, write_metrics, write_series
from dad_hil.protocol import Protocol
from dad_hil.realtime import Controller, RunResult
from dad_hil.recording import Recorder

EXIT_SIGNAL = 130


def add_subparser(sub: Any) -> None:
    """Register ``run``."""
    from dad_hil.commands import common_parent

    p = sub.add_parser(
        "run", parents=[common_parent()], help="control the rig over CAN in real time", description=__doc__
    )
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
    p.set_defaults(func=main)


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
) -> tuple[RunResult, dict[str, Any]]:
    """Run the controller (embedded emulator when configured) and return (result, report)."""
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
        )
        result = ctl.run(seconds, should_stop=lambda: bool(got))
        if got:
            result.stop_reason = f"stopped by {signal.Signals(got[0]).name}"
        if emu is not None:
            emulator_stats = _as_plain(emu.stats)
    report: dict[str, Any] = {}
    if result.stats.cycles:
        report.update(compute_metrics(result.series, MetricSpec.from_config(cfg, alloc, proto.current_lsb_a)))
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
        "bus": name,
        "bus_load_worst_case": result.bus_load["worst_case_load"],
        "bus_load_nominal": result.bus_load["nominal_load"],
        "bus_bitrate": result.bus_load["bitrate"],
    }
    if log:
        report["loop"]["log"] = log
    if emulator_stats is not None:
        report["emulator"] = emulator_stats
    return result, report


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
    if result.error is not None:
        print(f"dad-hil: error: {result.error}", file=sys.stderr)
        return 1
    if result.stop_reason.startswith("stopped by"):
        return EXIT_SIGNAL
    return 0


def _print_human(report: dict[str, Any]) -> None:
    loop = report["loop"]
    if "iae" in report:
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


__all__ = ["DadHilError", "add_subparser", "execute", "main"]
