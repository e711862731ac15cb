"""``dad-hil check-config FILE``: validate a rig config and print a short summary of the rig."""

from __future__ import annotations

import argparse
from typing import Any

from dad_hil.commands import _shared, add_command_parser
from dad_hil.config import OMEGA_DT_ADVICE, rig_summary


def add_subparser(sub: Any) -> None:
    """Register ``check-config``."""
    p = add_command_parser(sub, "check-config", __doc__)
    p.add_argument("file", metavar="FILE", help="config YAML to check")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run ``check-config``."""
    cfg = _shared.read_config(args.file)
    info = rig_summary(cfg)
    if args.json:
        _shared.print_json({"ok": True, **info})
        return 0
    print(f"{args.file}: OK")
    for k, v in info.items():
        if k != "file":
            print(f"  {k:<30} {_shared.fmt_value(v)}")
    if info["omega_dt"] > OMEGA_DT_ADVICE:
        print(
            f"  warning: omega*dt = {info['omega_dt']:.3f} > {OMEGA_DT_ADVICE}; consider a smaller rig.substep_s"
        )
    return 0
