"""``dad-hil faults``: every injected fault class against the embedded emulator, as a table.

Runs the fault matrix (:func:`dad_hil.loop.fault_matrix.run_fault_matrix`) in lockstep, one
short run per fault, for the config's allocation or each ``--allocation`` given, and prints
for each fault whether the controller detected it and in how many cycles, its reaction, the
cycles until both currents were zero, the largest current commanded after the fault and
whether the recording reads back complete (``--json``: the same as JSON). Exits 1 if any row
is unsafe (the README's Safety table states what each row must do).
"""

from __future__ import annotations

import argparse
from typing import Any

from dad_hil.commands import _shared, add_command_parser
from dad_hil.control.allocations import ALLOCATIONS


def add_subparser(sub: Any) -> None:
    """Register ``faults``."""
    p = add_command_parser(sub, "faults", __doc__)
    _shared.add_config_arg(p)
    p.add_argument(
        "--allocation",
        action="append",
        choices=[a.value for a in ALLOCATIONS],
        help="torque allocation (repeatable; default: the config's control.allocation)",
    )
    p.add_argument("--json", action="store_true", help="print only JSON on stdout")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run ``faults``."""
    from dad_hil.loop.fault_matrix import run_fault_matrix  # numba, python-can: only when run

    cfg = _shared.load(args)
    matrices = [run_fault_matrix(cfg, allocation=a) for a in args.allocation or [None]]
    if args.json:
        _shared.print_json([m.as_dict() for m in matrices])
    else:
        for m in matrices:
            _print_table(m)
    unsafe = [(m.allocation, r.name) for m in matrices for r in m.unsafe]
    if unsafe and not args.json:
        print(f"unsafe: {', '.join(f'{name} ({alloc})' for alloc, name in unsafe)}")
    return 1 if unsafe else 0


def _print_table(m: Any) -> None:
    """One allocation's rows as an aligned table, the reaction last (it is the long column)."""
    print(f"fault matrix: {m.allocation} ({m.config}), lockstep, embedded emulator")
    head = ("fault", "expected", "detected", "to zero", "max |i| A", "log", "safe", "reaction")
    rows = [
        (
            r.name,
            r.expected,
            ("yes" if r.detected else "no") + ("" if r.detect_cycles is None else f" in {r.detect_cycles}"),
            "—" if r.zero_cycles is None else str(r.zero_cycles),
            f"{r.max_current_a:.3f}",
            "complete" if r.recording_complete else "INCOMPLETE",
            "yes" if r.safe else "NO",
            r.reaction + (f" [{'; '.join(r.problems)}]" if r.problems else ""),
        )
        for r in m.rows
    ]
    widths = [max(len(str(x[i])) for x in [head, *rows]) for i in range(len(head) - 1)]
    for line in [head, *rows]:
        print("  ".join(str(c).ljust(w) for c, w in zip(line, widths, strict=False)) + "  " + line[-1])
    print()
