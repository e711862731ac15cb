"""Start-up time in lockstep: bus open -> first cycle's SYNC, CiA 402 beside native.

Run:  python benchmarks/bench_cia402_startup.py [--repeats 15]

For each profile, ``repeats`` times: the embedded emulator is built first (not timed: the
emulated drives are "powered" before the controller starts, as real ones would be), then the
clock starts, the controller's bus is opened, and a lockstep :class:`Controller` runs one
cycle. The figure is the time from opening the bus to the first SYNC leaving it (the link's
recorder sees every frame sent), i.e. the start-up the controller does:

* native: ENABLE each drive, wait for ENABLED in its STATUS;
* cia402 (``config/cia402.yaml``): canopen's NMT + SDO start-up (0x1000 / 0x6502 / 0x6076 reads,
  the PDO mapping with ``PdoMap.save()``, 0x6007, 0x1006, heartbeats, mode 10, the state walk to
  OPERATION ENABLED, each confirmed by SDO), then the hand-over of the bus to the cycle.

Prints median, min and max per profile (wall clock of this machine, not the plant's: the
emulator knows nothing of it).
"""

from __future__ import annotations

import argparse
import statistics
import time
import uuid
from typing import Any

import can

from dad_hil.config import Config, DriveProfile, load_config, shipped_file
from dad_hil.loop.controller import Controller, loop_link
from dad_hil.wire.protocol import MessageKind, Protocol
from firmware_model.cia402.embedded import EmbeddedCia402Rig
from firmware_model.embedded import EmbeddedEmulator


def startup_once(cfg: Config) -> float:
    """Seconds from opening the controller's bus to its first SYNC, against a fresh emulator."""
    channel = f"bench-startup-{uuid.uuid4().hex[:8]}-bus"
    cia402 = cfg.profile is DriveProfile.CIA402
    sync_id = 0x080 if cia402 else Protocol.from_config(cfg).frame_id(MessageKind.SYNC)
    emu: Any = (EmbeddedCia402Rig if cia402 else EmbeddedEmulator)(cfg, channel, lockstep=True)
    first_sync: list[float] = []

    def record(msg: can.Message) -> None:
        if msg.arbitration_id == sync_id and not first_sync:
            first_sync.append(time.perf_counter())

    with emu:
        t0 = time.perf_counter()
        bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        try:
            link = loop_link(bus, cfg, name="bench", recorder=record, peer_in_process=True)
            result = Controller(cfg, link, lockstep=True).run(cfg.control.period_s)
        finally:
            bus.shutdown()
    if result.error is not None or not first_sync:
        raise SystemExit(f"start-up failed: {result.error}")
    return first_sync[0] - t0


def main() -> None:
    """Measure and print the start-up times."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=15)
    args = p.parse_args()
    configs = {"native": load_config(), "cia402": load_config(shipped_file("cia402.yaml"))}
    for cfg in configs.values():
        startup_once(cfg)  # warm: imports, jitted kernels, canopen's EDS parser
    print(f"lockstep start-up, bus open -> first SYNC, {args.repeats} runs each (wall clock):")
    for name, cfg in configs.items():
        times = [startup_once(cfg) for _ in range(args.repeats)]
        print(
            f"  {name:<7} median {statistics.median(times) * 1e3:7.1f} ms"
            f"   min {min(times) * 1e3:7.1f} ms   max {max(times) * 1e3:7.1f} ms"
        )


if __name__ == "__main__":
    main()
