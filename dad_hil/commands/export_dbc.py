"""``dad-hil export-dbc``: write the CAN database of a config's traffic (cantools, SavvyCAN, analyze).

For ``profile: cia402`` the DBC of the PDO mapping the controller configures (NMT, SYNC, each
drive's RPDO1 / TPDO1 / TPDO2, EMCY and heartbeat, the master's heartbeat), built from the same
PDO layouts the master uses (:mod:`dad_hil.wire.dbc_export`); for ``profile: odrive`` the CAN
Simple messages of the configured axes (:mod:`dad_hil.wire.odrive`) plus, with a CiA 406 load
encoder, its NMT, SYNC, TPDO1, EMCY and heartbeat (the mixed schedule); for a native config the
protocol's own DBC. It refuses to overwrite a file unless ``--force``.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from dad_hil.commands import _shared, add_command_parser
from dad_hil.errors import DadHilError, UsageError, writing

__all__ = ["add_subparser", "main"]

DEFAULT_OUT = "dad_hil_bus.dbc"


def add_subparser(sub: Any) -> None:
    """Register ``export-dbc``."""
    p = add_command_parser(sub, "export-dbc", __doc__)
    _shared.add_config_arg(p)
    p.add_argument(
        "--out", "-o", metavar="FILE", default=DEFAULT_OUT, help=f"DBC file to write (default: {DEFAULT_OUT})"
    )
    p.add_argument("--force", action="store_true", help="overwrite FILE if it exists")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run ``export-dbc``."""
    from dad_hil.wire.dbc_export import dbc_text  # cantools and canopen: only when it runs

    cfg = _shared.load(args)
    out = Path(args.out)
    if out.is_dir():
        raise UsageError(f"--out {out}: is a directory, expected a file name")
    if out.exists() and not args.force:
        raise UsageError(f"--out {out}: file exists (pass --force to overwrite it)")
    try:
        text = dbc_text(cfg)
    except KeyError as exc:  # an object the EDS lacks
        raise DadHilError(f"{cfg.source}: drives: {exc.args[0]}; cannot export the PDO mapping") from exc
    except ValueError as exc:  # an object the master cannot pack either
        raise DadHilError(f"{cfg.source}: drives: {exc}; cannot export the PDO mapping") from exc
    except OSError as exc:  # an EDS that cannot be read
        raise DadHilError(f"{cfg.source}: drives: cannot read an EDS: {exc}") from exc
    with writing(out), open(out, "w" if args.force else "x", encoding="utf-8") as f:
        f.write(text)
    print(f"wrote {out} ({cfg.profile} profile, {len(cfg.drives)} drives, from {cfg.source})")
    return 0
