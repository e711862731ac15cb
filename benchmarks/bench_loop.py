"""Real-time loop figures: per-cycle controller CPU time, and a 60 s real-time run at 1 kHz.

Run:  python benchmarks/bench_loop.py [--seconds 60]

1. **Per-cycle controller compute** -- the time the controller spends in one cycle on decoding
   the feedback frames, the law, encoding the setpoints and handing them to the bus (the
   ``compute_s`` column the loop records itself, i.e. the real code path, not a model of it).
   Measured in a lockstep run against the embedded emulator, so no waiting is included;
   the python-can virtual bus's ``send`` (a deep copy per receiver) is part of it.
2. **Real-time run**: ``seconds`` at 1 kHz against the embedded emulator (same process, its own
   thread): cycle lateness p50/p99/max, overruns and skipped slots, missed feedback, feedback
   latency, and the schedule's bus load. On a shared VM the tails come from the hypervisor
   (docs/design.md §5), so read p99/max with that in mind.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from dad_hil.config import load_config
from dad_hil.loop.run import run_rig


def us(v: float | None) -> str:
    return "—" if v is None else f"{v * 1e6:8.1f} us"


def show(title: str, report: dict[str, Any]) -> None:
    loop = report["loop"]
    print(
        f"== {title}: {loop['cycles']} cycles, {loop['stop_reason']}{' — ' + loop['error'] if loop['error'] else ''}"
    )
    for key in ("compute_s", "compute_excluding_send_s", "lateness_s", "feedback_latency_s"):
        p = loop[key]
        print(f"  {key:<26} p50 {us(p['p50'])}  p99 {us(p['p99'])}  max {us(p['max'])}")
    print(
        f"  overruns {loop['overruns']} (skipped slots {loop['skipped_cycles']}), missed feedback"
        f" {loop['missed_feedback']}, stale {loop['stale_feedback']}, tx failures {loop['tx_failures']}"
    )
    print(
        f"  bus load (worst case, schedule) {loop['bus_load_worst_case'] * 100:.1f} % of"
        f" {loop['bus_bitrate'] / 1e6:g} Mbit/s; nominal {loop['bus_load_nominal'] * 100:.1f} %"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--json", action="store_true", help="also dump both reports as JSON")
    args = ap.parse_args()
    cfg = load_config()
    run_rig(cfg, lockstep=True, duration=0.2)  # warm caches outside the measurement
    lock = run_rig(cfg, lockstep=True, duration=args.seconds).report
    show(f"lockstep {args.seconds:g} s (controller compute per cycle)", lock)
    rt = run_rig(cfg, duration=args.seconds).report
    show(f"real time {args.seconds:g} s at {1 / cfg.control.period_s:g} Hz", rt)
    if args.json:
        print(json.dumps({"lockstep": lock["loop"], "realtime": rt["loop"]}, indent=2, default=str))


if __name__ == "__main__":
    main()
