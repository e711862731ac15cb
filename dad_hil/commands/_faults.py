"""``--fault KIND[:key=value,...]`` of ``emulate`` and ``run``: faults injected on purpose.

Each option adds one entry to the config's ``faults:`` list (:mod:`dad_hil.fault_spec`),
validated like the YAML: an error is one line naming the option and the key.
"""

from __future__ import annotations

import argparse

from dad_hil.config import Config, parse_config, to_dict
from dad_hil.errors import DadHilError
from dad_hil.fault_spec import FaultKind, parse_fault_arg

__all__ = ["add_fault_arg", "with_faults"]


def add_fault_arg(p: argparse.ArgumentParser, where: str) -> None:
    """Register the repeatable ``--fault`` (``where``: who carries the faults out, for the help)."""
    kinds = ", ".join(k.value for k in FaultKind)
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND[:key=value,...]",
        help=f"inject a fault into {where} (repeatable; keys as in the config's faults: list,"
        f" e.g. drop-feedback:start_cycle=200,duration_cycles=20); kinds: {kinds}",
    )


def with_faults(cfg: Config, texts: list[str]) -> Config:
    """``cfg`` with the ``--fault`` entries ``texts`` appended to its ``faults:`` list."""
    if not texts:
        return cfg
    entries = []
    for text in texts:
        try:
            entry = parse_fault_arg(text)
        except ValueError as exc:
            raise DadHilError(str(exc)) from None
        # Alone first, so that an error names this option rather than an index in the list.
        probe = {**to_dict(cfg), "faults": [entry]}
        parse_config(probe, source=f"--fault {text}")
        entries.append(entry)
    return cfg.with_changes(faults=[*to_dict(cfg.faults), *entries])
