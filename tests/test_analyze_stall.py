"""A lockstep run may pause for longer than 256 periods between two cycles (a loaded machine, a
VM): consecutive SYNC counters must still be consecutive cycles, not a counter wrap."""

from __future__ import annotations

from pathlib import Path

import can

from dad_hil.config import Config
from dad_hil.logs.analysis import reconstruct
from dad_hil.wire.protocol import Command, DriveState, Protocol


def test_stall_between_consecutive_lockstep_cycles_is_not_a_wrap(default_cfg: Config, tmp_path: Path) -> None:
    proto = Protocol.from_config(default_cfg)
    n1, n2 = proto.node_ids
    period = default_cfg.control.period_s
    msgs: list[can.Message] = []
    t = 1_700_000_000.0

    def add(msg: can.Message) -> None:
        msg.timestamp = t
        msgs.append(msg)

    add(proto.command(n1, Command.ENABLE))
    add(proto.command(n2, Command.ENABLE))
    for k in range(40):
        # a 0.9 s pause (900 periods) before cycle 20, as a stalled lockstep run would log it
        t += 0.9 if k == 20 else 3 * period
        add(proto.sync(k & 0xFF))
        for n in (n1, n2):
            t += 1e-5
            add(proto.feedback(n, k, 66 * k, 0.0, k & 0xF, DriveState.ENABLED))
        for n in (n1, n2):
            t += 1e-5
            add(proto.setpoint(n, 0.001 * k, k & 0xF))
    t += 1e-3
    for n in (n1, n2):
        add(proto.setpoint(n, 0.0, 0))
        add(proto.command(n, Command.DISABLE))
    path = tmp_path / "stalled.log"
    with can.Logger(str(path)) as writer:
        for m in msgs:
            writer.on_message_received(m)
    rows = reconstruct(path, default_cfg).rows
    assert rows.k.tolist() == list(range(40))
