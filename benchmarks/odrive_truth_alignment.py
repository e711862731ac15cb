"""How far the plant truth of a real-time ODrive run is off the controller's cycles, keyed two ways.

A real-time run of ``config/odrive.yaml`` against the embedded ODrive rig (its inline service, as
``dad-hil run``), then, for every cycle whose feedback the law used, the rig's latch that cycle's
estimate came from (:class:`firmware_model.odrive.latches.LatchLog`, by receive timestamp) and
whether the truth row gives the true motor 1 angle the controller's count was read from
(``floor(true_motor1_rad · cpr / 2π) == motor1_counts``), with the truth keyed

* **by latch count** (the rig's own index, as runs were merged before: "latch k is cycle k"), and
* **by the latch each cycle took** (``EmbeddedOdriveRig.truth_at``, what ``run`` does now).

Prints the offset (latch − cycle) histogram and both match rates. Not a speed figure: it is the
measurement behind docs/design.md §13's "Real time" paragraph.

    python benchmarks/odrive_truth_alignment.py [--seconds 3] [--repeat 3]
"""

from __future__ import annotations

import argparse
import collections
import math
import uuid

import can
import numpy as np

from dad_hil.config import Config, load_config, shipped_file
from dad_hil.loop.controller import Controller, loop_link
from dad_hil.loop.run import merge_truth
from firmware_model.odrive.embedded import EmbeddedOdriveRig


def one_run(cfg: Config, seconds: float) -> dict[str, object]:
    """One real-time run; the offsets and the two match rates."""
    channel = f"align-{uuid.uuid4().hex[:8]}-bus"
    with EmbeddedOdriveRig(cfg, channel, lockstep=False) as emu:
        emu.record_truth()
        bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        try:
            link = loop_link(bus, cfg, name="bench", service=emu.service, peer_in_process=True)
            ctl = Controller(cfg, link, lockstep=False)
            result = ctl.run(seconds)
        finally:
            bus.shutdown()
    assert emu.rig is not None and result.error is None, result.error
    stamps = ctl.drives.estimate_stamps  # type: ignore[union-attr]
    series = result.series
    ok = series["feedback_ok"] > 0.5
    k = np.rint(series["t"] / cfg.control.period_s).astype(np.int64)
    taken = emu.rig.latches.latch_of(stamps)
    offsets = collections.Counter(taken[int(c)] - int(c) for c in k[ok] if int(c) in taken)
    cpr = cfg.rig.sensors.motor_encoder_cpr
    rates = {}
    for how, truth in (("by latch count", emu.truth()), ("by latch taken", emu.truth_at(stamps))):
        assert truth is not None
        merged = {"t": series["t"]}
        merge_truth(merged, cfg.control.period_s, *truth)
        counts = np.floor(merged["true_motor1_rad"] * cpr / (2 * math.pi))
        rates[how] = float(np.mean(counts[ok] == series["motor1_counts"][ok]))
    return {"cycles": int(ok.sum()), "offsets": dict(sorted(offsets.items())), **rates}


def main() -> None:
    """Run and print."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args()
    cfg = load_config(shipped_file("odrive.yaml"))
    for i in range(args.repeat):
        r = one_run(cfg, args.seconds)
        print(
            f"run {i + 1}: {r['cycles']} cycles with feedback; latch - cycle: {r['offsets']};"
            f" truth motor 1 = count used: by latch count {100 * r['by latch count']:.1f} %,"  # type: ignore[operator]
            f" by latch taken {100 * r['by latch taken']:.1f} %"  # type: ignore[operator]
        )


if __name__ == "__main__":
    main()
