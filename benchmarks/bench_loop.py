"""Real-time loop figures: per-cycle controller CPU time, and a 60 s real-time run at 1 kHz.

Run:  python benchmarks/bench_loop.py [--seconds 60] [--profile native|cia402|odrive|both|all] [--no-realtime]

1. **Per-cycle controller compute** -- the time the controller spends in one cycle on decoding
   the feedback frames, the law, encoding the setpoints and handing them to the bus (the
   ``compute_s`` column the loop records itself, i.e. the real code path, not a model of it).
   Measured in a lockstep run against the embedded emulator, so no waiting is included;
   the python-can virtual bus's ``send`` (a deep copy per receiver) is part of it.
   With ``--profile cia402`` (or ``both``, the default) the same lockstep run over CiA 402
   (``config/cia402.yaml``: SYNC, two TPDOs per drive unpacked with precomputed structs, one
   RPDO per drive), beside native, and the PDO paths alone: canopen's per-message path
   (``PdoMap.on_message`` + ``PdoVariable.raw`` per object, ``.raw =`` setters) against the
   struct path the loop uses, per cycle (two drives: 4 TPDOs decoded, 2 RPDOs encoded).
   ``--profile odrive`` (in ``all``, the default) adds the same lockstep run over ODrive CAN
   Simple (``config/odrive.yaml``: two Get_Encoder_Estimates decoded, two Set_Input_Torque
   encoded per cycle, the Get_Iq RTRs every 10th cycle), so the three p99 stand in one run.
2. **Real-time run** (native only here; the embedded CiA 402 rig also runs in real time now): ``seconds`` at 1 kHz against the embedded emulator (same process, its own
   thread): cycle lateness p50/p99/max, overruns and skipped slots, missed feedback, feedback
   latency, and the schedule's bus load. On a shared VM the tails come from the hypervisor
   (docs/design.md §5), so read p99/max with that in mind.
3. **The live view's cost** (``--live``, instead of 1 and 2): real-time native runs of
   ``seconds`` each, alternately without and with the live view (``dad-hil run --live``'s feed
   and server, with a client reading the event stream from a process of its own, as an open
   page does), ``--pairs`` times; the cycle lateness of all runs of each kind pooled (p50, p99,
   p99.9, max), the ratio with/without, the live chunks sent and dropped. Lateness is the loop's
   own measurement (its clock at each SYNC against the absolute schedule).

   Run:  python benchmarks/bench_loop.py --live [--seconds 20] [--pairs 2]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from typing import Any

import can
import canopen
import numpy as np

from dad_hil.config import load_config, shipped_file
from dad_hil.loop.run import run_rig
from dad_hil.wire import cia402 as w
from dad_hil.wire.cia402 import PdoLayout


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


def _pdo_maps(node: canopen.RemoteNode) -> tuple[Any, Any, Any]:
    """RPDO1 / TPDO1 / TPDO2 of ``node`` mapped as the master maps them (locally, no SDO)."""
    maps = (
        (node.rpdo[1], 0x201, ((w.CONTROLWORD, 0), (w.TARGET_TORQUE, 0))),
        (node.tpdo[1], 0x181, ((w.STATUSWORD, 0), (w.POSITION_ACTUAL, 0), (w.TORQUE_ACTUAL, 0))),
        (node.tpdo[2], 0x281, ((w.ADDITIONAL_POSITION, 1),)),
    )
    for pdo, cob, objects in maps:
        pdo.clear()
        for index, sub in objects:
            pdo.add_variable(index, sub)
        pdo.cob_id, pdo.trans_type, pdo.enabled = cob, 1, True
    return maps[0][0], maps[1][0], maps[2][0]


def pdo_paths(n: int = 20000) -> dict[str, list[float]]:
    """Per-cycle cost of the PDO work for two drives: canopen's path vs precomputed structs."""
    node = canopen.RemoteNode(1, canopen.import_od(str(shipped_file("cia402_drive.eds")), 1))
    canopen.Network().add_node(node)
    rpdo, tpdo1, tpdo2 = _pdo_maps(node)
    lay = {
        m: PdoLayout.from_mapping(m.cob_id, [(v.index, v.subindex, v.length, v.od.data_type) for v in m.map])
        for m in (rpdo, tpdo1, tpdo2)
    }
    d1, d2 = bytearray(lay[tpdo1].codec.pack(0x1237, 123456, -42)), bytearray(lay[tpdo2].codec.pack(-98765))

    def canopen_cycle() -> None:
        for _ in range(2):
            tpdo1.on_message(0x181, d1, 0.0)
            tpdo2.on_message(0x281, d2, 0.0)
            _ = (tpdo1.map[0].raw, tpdo1.map[1].raw, tpdo1.map[2].raw, tpdo2.map[0].raw)
            rpdo.map[0].raw = 0x0F
            rpdo.map[1].raw = 321
            can.Message(arbitration_id=0x201, data=bytes(rpdo.data), is_extended_id=False, check=False)

    t1, t2, r = lay[tpdo1].codec, lay[tpdo2].codec, lay[rpdo].codec

    def struct_cycle() -> None:
        for _ in range(2):
            _ = (t1.unpack_from(d1), t2.unpack_from(d2))
            can.Message(arbitration_id=0x201, data=r.pack(0x0F, 321), is_extended_id=False, check=False)

    out: dict[str, list[float]] = {}
    for name, fn in (("canopen per-message path", canopen_cycle), ("precomputed struct path", struct_cycle)):
        samples = np.empty(n)
        for i in range(n):
            t0 = time.perf_counter()
            fn()
            samples[i] = time.perf_counter() - t0
        out[name] = [float(np.percentile(samples, q)) for q in (50, 99)] + [float(samples.max())]
    return out


STREAM_CLIENT = "import sys, urllib.request\nfor _ in urllib.request.urlopen(sys.argv[1]): pass"
"""An open page, as far as the server can tell: reads the event stream until it ends."""


def _live_run(cfg: Any, seconds: float) -> tuple[Any, int, int]:
    """A real-time run with the live view and a client on its stream: (result, messages, dropped)."""
    from dad_hil.liveview import LiveFeed, LiveServer

    feed = LiveFeed()
    with LiveServer(feed, [d.name for d in cfg.drives], cfg.control.period_s, port=0) as server:
        client = subprocess.Popen([sys.executable, "-c", STREAM_CLIENT, server.url + "events"])
        time.sleep(0.5)  # connected before the first cycle
        outcome = run_rig(cfg, duration=seconds, status=feed)
        server.finish(outcome.result.stop_reason, outcome.result.shutdown, "benchmark")
        messages = server.hub.seq
    client.wait(timeout=10)
    return outcome.result, messages, feed.dropped


def live_cost(cfg: Any, seconds: float, pairs: int) -> None:
    """Section 3: lateness without and with the live view, alternating, pooled per kind."""
    runs: dict[str, list[np.ndarray]] = {"without --live": [], "with --live": []}
    skipped = dict.fromkeys(runs, 0)
    sent = dropped = 0
    run_rig(cfg, lockstep=True, duration=0.2)  # warm caches outside the measurement
    for _ in range(pairs):
        plain = run_rig(cfg, duration=seconds).result
        live, messages, lost = _live_run(cfg, seconds)
        for kind, result in (("without --live", plain), ("with --live", live)):
            runs[kind].append(result.series["lateness_s"])
            skipped[kind] += result.stats.skipped_cycles
        sent, dropped = sent + messages, dropped + lost
    print(
        f"== live view's cost: real time, {pairs} x {seconds:g} s each kind, alternating (loop-measured lateness)"
    )
    pooled = {k: np.concatenate(v) for k, v in runs.items()}
    qs = (50, 99, 99.9)
    figures = {
        k: [float(np.nanpercentile(v, q)) for q in qs] + [float(np.nanmax(v))] for k, v in pooled.items()
    }
    for kind, (p50, p99, p999, mx) in figures.items():
        print(
            f"  {kind:<15} {len(pooled[kind]):6d} cycles ({skipped[kind]} slots skipped)  p50 {us(p50)}  p99 {us(p99)}  p99.9 {us(p999)}  max {us(mx)}"
        )
    ratio = [
        w / o if o else float("nan")
        for w, o in zip(figures["with --live"], figures["without --live"], strict=True)
    ]
    print("  ratio with/without   p50 {:.2f}  p99 {:.2f}  p99.9 {:.2f}  max {:.2f}".format(*ratio))
    print(f"  live messages published {sent}, chunks dropped (queue full) {dropped}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--profile", choices=("native", "cia402", "odrive", "both", "all"), default="all")
    ap.add_argument("--no-realtime", action="store_true", help="the lockstep compute figures only")
    ap.add_argument("--json", action="store_true", help="also dump both reports as JSON")
    ap.add_argument("--live", action="store_true", help="only the live view's cost (section 3)")
    ap.add_argument("--pairs", type=int, default=2, help="--live: runs of each kind (default 2)")
    args = ap.parse_args()
    cfg = load_config()
    if args.live:
        live_cost(cfg, args.seconds, args.pairs)
        return
    groups = {"both": ["native", "cia402"], "all": ["native", "cia402", "odrive"]}
    profiles = groups.get(args.profile, [args.profile])
    lock: dict[str, Any] = {}
    for profile in profiles:
        c = cfg if profile == "native" else load_config(shipped_file(f"{profile}.yaml"))
        run_rig(c, lockstep=True, duration=0.2)  # warm caches outside the measurement
        lock[profile] = run_rig(c, lockstep=True, duration=args.seconds).report
        show(f"{profile}, lockstep {args.seconds:g} s (controller compute per cycle)", lock[profile])
    if "cia402" in profiles:
        print("== CiA 402 PDO work per cycle (2 drives: 4 TPDOs decoded, 2 RPDOs encoded)")
        for name, (p50, p99, mx) in pdo_paths().items():
            print(f"  {name:<26} p50 {us(p50)}  p99 {us(p99)}  max {us(mx)}")
    print("== per-cycle controller compute, lockstep, one run (p50 / p99 / max)")
    for profile, report in lock.items():
        c = report["loop"]["compute_s"]
        print(f"  {profile:<8} {us(c.get('p50'))} / {us(c.get('p99'))} / {us(c.get('max'))}")
    if "native" not in profiles or args.no_realtime:
        return
    rt = run_rig(cfg, duration=args.seconds).report
    show(f"real time {args.seconds:g} s at {1 / cfg.control.period_s:g} Hz", rt)
    if args.json:
        dump = {f"lockstep_{p}": r["loop"] for p, r in lock.items()} | {"realtime": rt["loop"]}
        print(json.dumps(dump, indent=2, default=str))


if __name__ == "__main__":
    main()
