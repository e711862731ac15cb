"""``dad-hil check-config [FILE...] [--set KEY=VALUE]...``: validate a rig config and print a short summary.

The files are layered as ``--config`` layers them everywhere else (the first the base, the rest
overlays, later wins; ``--config`` and ``--set`` apply after them): what is checked is the merged
result, and the summary lists the layers it came from.

It checks everything ``run`` checks before it opens a bus: the config itself, the wire protocol
the drives' node ids give (no two frames on one CAN id) and the schedule's worst-case bus load
against ``bus.max_load``, so a config that passes here is not refused by ``run`` later.
"""

from __future__ import annotations

import argparse
from typing import Any

from dad_hil.commands import _shared, add_command_parser
from dad_hil.config import OMEGA_DT_ADVICE, Config, ConfigError, rig_summary


def add_subparser(sub: Any) -> None:
    """Register ``check-config``."""
    p = add_command_parser(sub, "check-config", __doc__)
    p.add_argument(
        "files",
        nargs="*",
        metavar="FILE",
        help="config YAML to check; several are layered, later wins (default: the shipped default)",
    )
    _shared.add_config_arg(p)
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=main)


def check_runnable(cfg: Config) -> None:
    """What ``run`` refuses before opening the bus: raises its error (ConfigError, BusLoadError)."""
    from dad_hil.wire.busload import BusLoadError, schedule_load_from_config  # the DBC, when checking
    from dad_hil.wire.protocol import Protocol

    Protocol.from_config(cfg)
    try:
        schedule_load_from_config(cfg).check(cfg.bus.max_load)
    except BusLoadError as exc:
        raise ConfigError(f"{cfg.source}: bus: {exc}") from exc


def main(args: argparse.Namespace) -> int:
    """Run ``check-config``."""
    from dad_hil.wire.busload import schedule_load_from_config

    layered = _shared.load_layered(args, args.files)
    cfg = layered.config
    check_runnable(cfg)
    info = rig_summary(cfg)
    if args.json:
        _shared.print_json({"ok": True, **info, "sources": list(layered.sources)})
        return 0
    print(f"{cfg.source}: OK")
    print(f"  {'sources':<30} {', '.join(layered.sources)}")
    for k, v in info.items():
        if k != "file":
            print(f"  {k:<30} {_shared.fmt_value(v)}")
    print(f"  {'bus_load':<30} {schedule_load_from_config(cfg).describe()}")  # worst case: bit stuffing
    if info["omega_dt"] > OMEGA_DT_ADVICE:
        print(
            f"  warning: omega*dt = {info['omega_dt']:.3f} > {OMEGA_DT_ADVICE}; consider a smaller rig.substep_s"
        )
    return 0
