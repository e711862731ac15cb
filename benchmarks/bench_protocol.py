"""Per-call cost of the protocol's fast path against cantools on the same DBC.

Run: ``python benchmarks/bench_protocol.py [--n 20000]``. Prints µs per call (best of 5 runs
of ``n`` calls; the best run is the least disturbed by the VM's steal time) for building and
parsing each frame, and for one control cycle's protocol work (2 FEEDBACK decodes + 2 SETPOINT
encodes + 1 SYNC). Both columns produce/consume a ``can.Message``, so the comparison is
like for like. A measurement, not a test: nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import timeit
from collections.abc import Callable

import can

from dad_hil.wire.protocol import DriveState, FaultCode, Protocol


def _us(fn: Callable[[], object], n: int) -> float:
    return min(timeit.repeat(fn, number=n, repeat=5)) / n * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000, help="calls per timing run")
    n = ap.parse_args().n

    p = Protocol([1, 2])
    db = p.database
    sp_msg = db.get_message_by_name("SETPOINT_DRIVE1")
    fb_msg = db.get_message_by_name("FEEDBACK_DRIVE1")
    st_msg = db.get_message_by_name("STATUS_DRIVE1")
    sync_msg = db.get_message_by_name("SYNC")

    def ct_message(m: can.Message | None, fid: int, data: bytes) -> can.Message:
        return can.Message(arbitration_id=fid, data=data, is_extended_id=False)

    fb_values = {
        "load_position": -1234,
        "motor_position": 456789,
        "current_measured": -1.25,
        "cycle": 7,
        "state": 1,
    }
    fb = p.feedback(1, -1234, 456789, -1.25, 7, DriveState.ENABLED)
    sp = p.setpoint(1, 0.731, 7)
    st = p.status(1, DriveState.ENABLED, FaultCode.NONE, 3)
    sp_data, fb_data, st_data = bytes(sp.data), bytes(fb.data), bytes(st.data)

    rows: list[tuple[str, Callable[[], object], Callable[[], object]]] = [
        (
            "encode SYNC",
            lambda: p.sync(42),
            lambda: ct_message(None, 0x080, sync_msg.encode({"counter": 42})),
        ),
        (
            "encode SETPOINT",
            lambda: p.setpoint(1, 0.731, 7),
            lambda: ct_message(None, 0x201, sp_msg.encode({"current_setpoint": 0.731, "cycle": 7})),
        ),
        (
            "encode FEEDBACK",
            lambda: p.feedback(1, -1234, 456789, -1.25, 7, DriveState.ENABLED),
            lambda: ct_message(None, 0x181, fb_msg.encode(fb_values)),
        ),
        (
            "decode SETPOINT",
            lambda: p.parse(sp),
            lambda: db.decode_message(sp.arbitration_id, sp_data),
        ),
        (
            "decode FEEDBACK",
            lambda: p.parse(fb),
            lambda: db.decode_message(fb.arbitration_id, fb_data),
        ),
        (
            "decode STATUS",
            lambda: p.parse(st),
            lambda: st_msg.decode(st_data),
        ),
    ]

    def cycle_fast() -> None:
        p.sync(42)
        p.parse(fb)
        p.parse(fb)
        p.setpoint(1, 0.731, 7)
        p.setpoint(2, -0.731, 7)

    def cycle_cantools() -> None:
        ct_message(None, 0x080, sync_msg.encode({"counter": 42}))
        db.decode_message(fb.arbitration_id, fb_data)
        db.decode_message(fb.arbitration_id, fb_data)
        ct_message(None, 0x201, sp_msg.encode({"current_setpoint": 0.731, "cycle": 7}))
        ct_message(None, 0x202, sp_msg.encode({"current_setpoint": -0.731, "cycle": 7}))

    rows.append(("cycle: SYNC + 2 FB decode + 2 SP encode", cycle_fast, cycle_cantools))

    print(f"{'µs per call':<42}{'fast path':>10}{'cantools':>10}{'ratio':>8}")
    for name, fast, ref in rows:
        tf, tr = _us(fast, n), _us(ref, n)
        print(f"{name:<42}{tf:>10.2f}{tr:>10.2f}{tr / tf:>7.1f}x")
    base = _us(lambda: can.Message(arbitration_id=0x201, data=b"\x00\x00\x00", is_extended_id=False), n)
    print(f"(for scale: constructing one can.Message costs {base:.2f} µs)")


if __name__ == "__main__":
    main()
