"""Benchmark: ``analyze`` on a CiA 402 recording beside a native one (frames/s, same machine, same run).

Both logs come from real lockstep runs of the embedded emulator (``config/default.yaml`` and
``config/cia402.yaml``, 1 s each, recorded by python-can's candump writer); their cyclic part
(first SYNC to the last cycle before the shutdown) is repeated, shifted by whole periods, to
``--frames`` frames and written as candump ``.log`` and Vector ``.blf``. The repeated values make
the metrics meaningless (positions jump at each repeat); only the read, decode and cycle
reconstruction speed is measured -- ``analyze_log`` (what ``dad-hil analyze LOG`` runs) end to end,
after one warm-up call that compiles the kernels.

Usage::

    python benchmarks/bench_analyze_cia402.py                  # 2 M frames per log
    python benchmarks/bench_analyze_cia402.py --frames 500000

A measurement, not a test: nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import can

from dad_hil.config import Config, load_config, shipped_file
from dad_hil.logs.analysis import analyze_log
from dad_hil.loop.run import run_rig

SYNC_ID = 0x080
RPDO_IDS = (0x201, 0x202)


def record(cfg: Config, path: Path) -> list[can.Message]:
    """A 1 s lockstep run of ``cfg``, every frame, read back."""
    run_rig(cfg, lockstep=True, duration=1.0, log=str(path))
    with can.LogReader(str(path)) as reader:
        return list(reader)


def cyclic_part(msgs: list[can.Message], cia402: bool) -> list[can.Message]:
    """From the first SYNC up to the last SYNC before the shutdown (whole cycles only)."""
    syncs = [i for i, m in enumerate(msgs) if m.arbitration_id == SYNC_ID]
    if cia402:  # the shutdown: a SYNC followed by a disable-voltage RPDO (controlword 0)
        for s in syncs:
            nxt = next((m for m in msgs[s + 1 :] if m.arbitration_id in RPDO_IDS), None)
            if nxt is not None and nxt.data[0] == 0 and nxt.data[1] == 0:
                return msgs[syncs[0] : syncs[syncs.index(s) - 1]]
    return msgs[syncs[0] : syncs[-2]]


def tiled(part: list[can.Message], n_frames: int, period: float) -> list[can.Message]:
    """``part`` repeated to ``n_frames``, each copy shifted past the previous one's timestamps."""
    out: list[can.Message] = []
    span = part[-1].timestamp - part[0].timestamp + period
    rep = 0
    while len(out) < n_frames:
        for m in part:
            out.append(
                can.Message(
                    timestamp=m.timestamp + rep * span,
                    arbitration_id=m.arbitration_id,
                    is_extended_id=False,
                    data=m.data,
                    channel=m.channel,
                )
            )
        rep += 1
    return out[:n_frames]


def write(path: Path, msgs: list[can.Message]) -> Path:
    with can.Logger(str(path)) as writer:
        for m in msgs:
            writer.on_message_received(m)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=2_000_000)
    args = ap.parse_args()
    profiles = {"native": load_config(), "cia402": load_config(shipped_file("cia402.yaml"))}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        rows = []
        for name, cfg in profiles.items():
            msgs = record(cfg, d / f"{name}-run.log")
            part = cyclic_part(msgs, name == "cia402")
            big = tiled(part, args.frames, cfg.control.period_s)
            analyze_log(d / f"{name}-run.log", cfg)  # warm-up: compile the kernels
            for suffix in (".log", ".blf"):
                path = write(d / f"{name}{suffix}", big)
                t = time.perf_counter()
                c = time.process_time()
                a = analyze_log(path, cfg, full_series=False)
                wall, cpu = time.perf_counter() - t, time.process_time() - c
                rows.append((name, suffix, len(big), a.report["cycles"], wall, cpu))
    print(
        f"{'profile':<8} {'format':<6} {'frames':>9} {'cycles':>8} {'wall s':>7} {'cpu s':>7} {'Mframes/s wall':>15} {'per cpu s':>10}"
    )
    for name, suffix, n, cycles, wall, cpu in rows:
        print(
            f"{name:<8} {suffix:<6} {n:>9} {cycles:>8} {wall:>7.2f} {cpu:>7.2f} {n / wall / 1e6:>15.2f} {n / cpu / 1e6:>10.2f}"
        )


if __name__ == "__main__":
    main()
