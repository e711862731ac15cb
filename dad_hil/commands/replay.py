"""``dad-hil replay``: re-send a recorded CAN log on a bus, or re-run the controller against it.

``dad-hil replay LOG --bus vcan0`` sends every frame of LOG (any python-can format) with its
original timing -- absolute deadlines from the first frame's timestamp, scaled by ``--speed`` --
to feed the emulator or a real drive, and reports the drift (actual minus scheduled send time,
p50/p99/max). ``--as-fast-as-possible`` drops the pacing, ``--loop`` repeats until Ctrl-C,
``--filter 0x080,0x181/0x7F0`` keeps only some ids (``ID`` or ``ID/MASK``; ``0x`` = hex).

``dad-hil replay LOG --controller [--config F]`` needs no bus: it feeds the recorded feedback to a
fresh controller (the same jitted law as the run) and compares every recorded SETPOINT with what
the law computes now. It reports the first divergence (cycle, time, recorded, computed) and
exits non-zero when any setpoint differs by more than one LSB -- a recorded run becomes a
regression test of the controller.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from dad_hil.commands import _shared, add_command_parser
from dad_hil.errors import DadHilError
from dad_hil.logs.analysis import stderr_progress
from dad_hil.logs.controller_check import ControllerCheck, check_controller
from dad_hil.logs.replay import IdFilter, ReplayResult, replay_log
from dad_hil.signals import stop_on_signals
from dad_hil.transport.bus import EMBEDDED_INTERFACE, open_bus, resolve_bus

__all__ = ["add_subparser", "main"]

EXIT_DIVERGED = 1
EXIT_SIGNAL = 130


def add_subparser(sub: Any) -> None:
    """Register ``replay``."""
    p = add_command_parser(sub, "replay", __doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("log", metavar="LOG", help="log file (.blf .asc .log .csv .trc .mf4 ...)")
    _shared.add_config_arg(p)
    p.add_argument(
        "--bus", metavar="CHANNEL", help="CAN channel to send on, e.g. vcan0 (SocketCAN unless --interface)"
    )
    p.add_argument("--interface", metavar="NAME", help="python-can interface (socketcan, pcan, virtual, ...)")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument(
        "--speed",
        type=_shared.positive_float,
        default=1.0,
        metavar="F",
        help="time scale (2 = twice as fast)",
    )
    pace.add_argument(
        "--as-fast-as-possible", action="store_true", help="no pacing: send as fast as the bus takes"
    )
    p.add_argument("--loop", action="store_true", help="repeat the log until Ctrl-C")
    p.add_argument(
        "--filter",
        metavar="IDS",
        help="only these ids: comma-separated ID or ID/MASK (0x181, 385, 0x180/0x7F0)",
    )
    p.add_argument(
        "--controller", action="store_true", help="no bus: re-run the control law on the recorded feedback"
    )
    _shared.add_allocation_arg(p, "with --controller: allocation of the run")
    p.add_argument("--json", action="store_true", help="print only JSON on stdout")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run ``replay``."""
    cfg = _shared.load(args)
    if args.controller:
        if args.bus or args.interface or args.loop or args.filter or args.as_fast_as_possible:
            raise DadHilError(
                "--controller re-runs the law offline: it takes no --bus/--interface/--loop/--filter"
            )
        check = check_controller(args.log, cfg, allocation=args.allocation, progress=stderr_progress("check"))
        if args.json:
            _shared.print_json(check.as_dict())
        else:
            _print_check(check)
        if check.error is not None:
            print(f"dad-hil: error: {check.error}", file=sys.stderr)
        return 0 if check.passed else EXIT_DIVERGED
    spec = resolve_bus(cfg, args.bus, args.interface)
    if spec.interface == EMBEDDED_INTERFACE:
        raise DadHilError("replay needs a bus: --bus vcan0 (SocketCAN), or --interface NAME --bus CHANNEL")
    id_filter = IdFilter.parse(args.filter) if args.filter else None
    if not Path(args.log).is_file():
        raise DadHilError(f"{args.log}: no such log file")
    bus = open_bus(*spec)
    try:
        with stop_on_signals() as got:
            result = replay_log(
                args.log,
                bus,
                speed=args.speed,
                paced=not args.as_fast_as_possible,
                loop=args.loop,
                id_filter=id_filter,
                should_stop=lambda: bool(got),
                progress=stderr_progress(f"replay {Path(args.log).name}"),
            )
    finally:
        bus.shutdown()
    report = {"bus": spec.describe(), **result.as_dict()}
    if args.json:
        _shared.print_json(report)
    else:
        _print_replay(result, spec.describe())
    if result.error is not None:
        print(f"dad-hil: error: {result.error}", file=sys.stderr)
        return 1
    if result.stopped:
        # Also with --loop, where a signal is the only way to end: the shell's convention says the
        # replay did not finish on its own (128 + the signal).
        return 128 + got[0] if got else EXIT_SIGNAL
    return 0


def _ms(v: float | None) -> str:
    return "—" if v is None else f"{v * 1e3:.3f} ms"


def _print_replay(r: ReplayResult, bus: str) -> None:
    rate = r.as_dict()["rate_frames_per_s"]
    speed = f" ({rate:,.0f} frames/s)" if rate else ""
    print(f"replayed {r.frames_sent} frames on {bus} in {r.wall_s:.3f} s{speed}")
    print(
        f"  log span {r.log_span_s:.3f} s, speed {'max' if not r.paced else f'{r.speed:g}×'},"
        f" passes {r.passes}, filtered out {r.frames_filtered}, error frames not re-sent"
        f" {r.error_frames_skipped}, send failures {r.tx_failures}"
    )
    if r.drift_s is not None:
        d = r.drift_s
        print(f"  drift (sent − scheduled) p50/p99/max {_ms(d['p50'])} / {_ms(d['p99'])} / {_ms(d['max'])}")
    if r.stopped:
        print("  stopped by signal")


def _print_check(c: ControllerCheck) -> None:
    print(
        f"controller check of {c.path}: {c.cycles} cycles, {c.setpoints_compared} setpoints compared,"
        f" {c.equal} equal, {c.within_tolerance} within {c.tolerance_lsb} LSB, max |diff| {c.max_abs_diff_lsb} LSB"
    )
    for label, d in (("first difference", c.first_difference), ("first divergence", c.first_divergence)):
        if d is not None:
            print(
                f"  {label}: cycle {d.cycle} (t = {d.time_s:.6g} s), {d.drive}: recorded {d.expected_a:+.3f} A,"
                f" control law {d.got_a:+.3f} A ({d.diff_lsb:+d} LSB)"
            )
    print("  PASS: the control law reproduces the recorded setpoints" if c.passed else "  FAIL")
