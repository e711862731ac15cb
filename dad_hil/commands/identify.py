"""``dad-hil identify``: commission a rig: identify backlash, friction, gravity and inertia over the bus.

Short, bounded experiments, each a run of the rig through the same transport, drive start-up,
shutdown and safety stops as ``dad-hil run``, with an open-loop (or gently servoed) plan in place
of the control law: slow reversals of each motor for the backlash of its mesh; constant-speed
sweeps driven by each motor alone, the other kept in the middle of its gap, for each motor's
Coulomb and viscous friction, the gravity term m·g·l and the load's friction; a free swing for
the inertia J. The estimates come from the encoders and the measured currents only, each with
its uncertainty; the figures show the hysteresis loop, the friction against speed and the fits.

The pendulum must hang (rig.pendulum.configuration: hanging) at rest. Every experiment stays
inside identify.window_rad and identify.current_limit_a: leaving the window is a safe stop
(both currents zero, the drives disabled) with one line. ``--write-config`` writes the whole
config with the estimates filled in; ``dad-hil check-config`` accepts it.

Examples::

    dad-hil identify --lockstep --config rig.yaml --write-config rig-identified.yaml
    dad-hil identify --bus vcan0 --tests backlash,friction --json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from dad_hil.commands import _shared, add_command_parser

__all__ = ["add_subparser", "main"]


def add_subparser(sub: Any) -> None:
    """Register ``identify``."""
    p = add_command_parser(sub, "identify", __doc__)
    _shared.add_config_arg(p)
    p.add_argument(
        "--bus", metavar="CHANNEL", help="CAN channel, e.g. vcan0 or can0 (SocketCAN unless --interface)"
    )
    p.add_argument(
        "--interface", metavar="NAME", help="python-can interface (socketcan, pcan, kvaser, virtual, ...)"
    )
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="no deadlines: wait for each cycle's feedback (lockstep emulator)",
    )
    p.add_argument(
        "--tests",
        metavar="LIST",
        help="comma-separated, of backlash,friction,gravity,inertia (default: all; backlash always"
        " runs first, the others need its gap centres; inertia also runs the sweeps for m·g·l)",
    )
    p.add_argument("--out", metavar="DIR", help="write the data, figures and estimates here")
    p.add_argument("--json", action="store_true", help="print only JSON (the estimates) on stdout")
    p.add_argument("--write-config", metavar="NEW.yaml", help="write the config with the estimates filled in")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run ``identify``."""
    from dad_hil.identify import report
    from dad_hil.identify.session import identify, parse_tests, rig_runner
    from dad_hil.results.output import write_metrics

    cfg = _shared.load(args)
    tests = parse_tests(args.tests)
    out = _shared.out_dir(args, "identify")

    def progress(text: str) -> None:
        print(f"dad-hil: identify: {text}", file=sys.stderr)

    ident = identify(cfg, tests, rig_runner(args.bus, args.interface, args.lockstep), progress)
    paths: list[Path] = [*report.write_data(ident, cfg, out), *report.write_figures(ident, cfg, out)]
    summary = ident.report()
    if args.write_config:
        paths.append(report.write_config(ident, cfg, Path(args.write_config)))
        summary["config_written"] = args.write_config
        summary["config_changes"] = ident.config_changes(cfg)
    paths.append(write_metrics(summary, out / "identify.json"))
    if args.json:
        _shared.print_json(summary)
    else:
        for line in report.format_estimates(ident, cfg):
            print(line)
    _shared.print_wrote(paths, out, json_mode=args.json)
    return 0
