"""Control quality against timing: real time vs lockstep, as the machine is and with deliberate stalls.

Run:  python benchmarks/bench_timing.py [--duration 60] [--stalls P,MAX_S,SEED] [--json]

Four runs of the default rig against the embedded emulator, all in this process:

1. ``lockstep``          -- ``run --lockstep``: no deadlines, the reference (deterministic);
2. ``real time``         -- 1 kHz on the wall clock, the machine as it is;
3. ``real time + stalls``-- the same with a :class:`~dad_hil.loop.controller.StallPattern` (default
   0.011, 20 ms: the controller sleeps before ~1 % of its SYNCs for up to 20 ms, ~10 % of the
   slots skipped);
4. ``lockstep + stalls`` -- the same stall pattern in lockstep (slots skipped, no clock).

For each: steady RMS error in plant truth (the emulator's true angle at each SYNC latch; the
law never sees it) and as measured (load encoder), 5 % settling in truth, the ratio of the truth
RMS to the lockstep reference's (goal ≤ 1.1 for both real-time runs), executed / scheduled
cycles, skipped slots, the longest interval between SYNCs actually sent, and whether the run's
timing warning fired (:func:`dad_hil.loop.controller.timing_verdict`). Truth metrics are the run's own
``truth`` section (:func:`dad_hil.results.metrics.truth_metrics`). Measurements, not tests: nothing asserts.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from dad_hil.config import Config, load_config
from dad_hil.loop.run import run_rig
from dad_hil.loop.timing import StallPattern


def one(
    cfg: Config, label: str, lockstep: bool, seconds: float, stalls: StallPattern | None
) -> dict[str, Any]:
    t0 = time.perf_counter()
    report = run_rig(cfg, lockstep=lockstep, duration=seconds, stalls=stalls).report
    wall = time.perf_counter() - t0
    truth = report["truth"]  # the run's metrics in plant truth (dad_hil.results.metrics.truth_metrics)
    tim, loop = report["loop"]["timing"], report["loop"]
    return {
        "label": label,
        "wall_s": wall,
        "stop_reason": loop["stop_reason"],
        "error": loop["error"],
        "truth_rms_rad": truth["rms_error_steady_rad"],
        "truth_settling_5pct_s": truth["settling_time_5pct_s"],
        "truth_settling_2pct_s": truth["settling_time_2pct_s"],
        "measured_rms_rad": report.get("rms_error_steady_rad"),
        "truth_missing": truth.get("missing_cycles", 0),
        "executed": tim["executed_cycles"],
        "scheduled": tim["scheduled_cycles"],
        "skipped": tim["skipped_slots"],
        "skipped_fraction": tim["skipped_fraction"],
        "overruns": loop["overruns"],
        "injected_stalls": loop["injected_stalls"],
        "sync_interval_max_s": tim["sync_interval_max_s"],
        "sync_step_max_cycles": tim["sync_step_max_cycles"],
        "longest_hold_s": tim["longest_hold_s"],
        "lateness_s": loop["lateness_s"],
        "missed_feedback": loop["missed_feedback"],
        "warning": tim["warning"],
    }


def _f(v: float | None, scale: float = 1.0, digits: int = 3) -> str:
    return "—" if v is None else f"{v * scale:.{digits}f}"


def show(rows: list[dict[str, Any]], ref: dict[str, Any]) -> None:
    head = (
        f"{'run':<20} {'truth RMS':>10} {'meas RMS':>9} {'ratio':>6} {'5% (truth)':>10} {'2% (truth)':>10}"
        f" {'executed/scheduled':>19} {'skipped':>8} {'max SYNC int.':>13} {'hold':>8} {'warning':>8}"
    )
    print(head)
    print(
        f"{'':<20} {'mrad':>10} {'mrad':>9} {'':>6} {'s':>10} {'s':>10} {'':>19} {'':>8} {'ms':>13} {'ms':>8}"
    )
    for r in rows:
        ratio = (
            r["truth_rms_rad"] / ref["truth_rms_rad"] if r["truth_rms_rad"] and ref["truth_rms_rad"] else None
        )
        print(
            f"{r['label']:<20} {_f(r['truth_rms_rad'], 1e3, 4):>10} {_f(r['measured_rms_rad'], 1e3, 3):>9}"
            f" {_f(ratio, 1, 2):>6} {_f(r['truth_settling_5pct_s']):>10} {_f(r['truth_settling_2pct_s']):>10}"
            f" {r['executed']:>9}/{r['scheduled']:<9} {r['skipped']:>8} {_f(r['sync_interval_max_s'], 1e3, 1):>13}"
            f" {_f(r['longest_hold_s'], 1e3, 1):>8} {'yes' if r['warning'] else 'no':>8}"
        )
    for r in rows:
        late = r["lateness_s"]
        print(
            f"  {r['label']}: {r['stop_reason']}{' -- ' + r['error'] if r['error'] else ''};"
            f" wall {r['wall_s']:.1f} s; overruns {r['overruns']}, injected stalls {r['injected_stalls']},"
            f" largest counter step {r['sync_step_max_cycles']}, lateness p50/p99/max"
            f" {_f(late['p50'], 1e3)}/{_f(late['p99'], 1e3)}/{_f(late['max'], 1e3)} ms,"
            f" missed feedback {r['missed_feedback']}, truth rows missing {r['truth_missing']}"
        )
        if r["warning"]:
            print(f"    warning: {r['warning']}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="seconds per run (default 60)")
    ap.add_argument(
        "--stalls",
        default="0.011,0.02,1",
        metavar="P,MAX_S,SEED",
        help="stall pattern (default 0.011,0.02,1)",
    )
    ap.add_argument("--json", action="store_true", help="also print the rows as JSON")
    args = ap.parse_args()
    p, max_s, *seed = args.stalls.split(",")
    stalls = StallPattern(float(p), float(max_s), int(seed[0]) if seed else 0)
    cfg = load_config()
    run_rig(cfg, lockstep=True, duration=0.2)  # load the jitted kernels outside the measurement
    d = args.duration
    rows = [
        one(cfg, "lockstep", True, d, None),
        one(cfg, "real time", False, d, None),
        one(cfg, "real time + stalls", False, d, stalls),
        one(cfg, "lockstep + stalls", True, d, stalls),
    ]
    print(f"== {d:g} s per run, default rig, stall pattern {stalls!r}; ratio = truth RMS / lockstep's")
    show(rows, rows[0])
    if args.json:
        print(json.dumps(rows, indent=2, default=str))


if __name__ == "__main__":
    main()
