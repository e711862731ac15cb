"""Communication supervision of one drive: heartbeat consumer, SYNC and RPDO deadlines.

Pure logic on the caller's clock (``now`` in seconds, any monotonic origin: the lockstep
harness passes ``SYNC count x period``). Each watched thing is a :class:`Deadline` keyed by what
it watches; it is *armed* by its first reception (CiA 301: heartbeat consumption and RPDO
deadline monitoring start with the first frame) and *expires* when ``now`` passes the last
reception by more than its timeout. An expired deadline is reported once and disarmed, so one
loss gives one EMCY; the next reception arms it again.

* heartbeat consumer (0x1016 sub n = node id << 16 | time in ms): key ``("heartbeat", node)``;
* SYNC: 1.5 x the communication cycle period 0x1006 (µs), as CANopenNode does: ``("sync", 0)``;
* RPDO n: its event timer (0x14xx sub 5, ms) used as deadline monitoring: ``("rpdo", n)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

__all__ = ["SYNC_TIMEOUT_FACTOR", "CommSupervisor", "Deadline", "Key"]

SYNC_TIMEOUT_FACTOR: Final = 1.5
TIME_EPS_S: Final = 1e-9
"""Lockstep times are products k x period: compare with this much float slack."""

Key = tuple[str, int]


@dataclass
class Deadline:
    """One watched reception: its timeout and, once armed, the time it was last seen."""

    timeout_s: float
    last_seen: float | None = None


class CommSupervisor:
    """The deadlines of one drive (see the module docstring)."""

    def __init__(self) -> None:
        self._deadlines: dict[Key, Deadline] = {}

    def configure(self, kind: str, timeouts_s: dict[int, float]) -> None:
        """Replace every deadline of ``kind`` by ``timeouts_s`` (number -> seconds; <= 0 is off).

        A deadline whose timeout did not change keeps its arming, so rewriting the same
        configuration does not restart the supervision.
        """
        old = {k: d for k, d in self._deadlines.items() if k[0] == kind}
        for k in old:
            del self._deadlines[k]
        for number, timeout in timeouts_s.items():
            if timeout > 0 and math.isfinite(timeout):
                prev = old.get((kind, number))
                armed = prev.last_seen if prev is not None and prev.timeout_s == timeout else None
                self._deadlines[(kind, number)] = Deadline(timeout, armed)

    def watched(self, key: Key) -> bool:
        """True if ``key`` has a deadline configured."""
        return key in self._deadlines

    def numbers(self, kind: str) -> list[int]:
        """The numbers of ``kind`` with a deadline (e.g. the heartbeat producers consumed)."""
        return sorted(n for k, n in self._deadlines if k == kind)

    def seen(self, key: Key, now: float) -> None:
        """``key`` was received at ``now`` (arms its deadline; unknown keys are ignored)."""
        d = self._deadlines.get(key)
        if d is not None:
            d.last_seen = now

    def disarm(self, kind: str | None = None) -> None:
        """Stop watching until the next reception (all deadlines, or those of ``kind``)."""
        for k, d in self._deadlines.items():
            if kind is None or k[0] == kind:
                d.last_seen = None

    def expired(self, now: float) -> list[Key]:
        """The armed deadlines that ``now`` has passed, in key order; each is disarmed."""
        out: list[Key] = []
        for k in sorted(self._deadlines):
            d = self._deadlines[k]
            if d.last_seen is not None and now - d.last_seen > d.timeout_s + TIME_EPS_S:
                d.last_seen = None
                out.append(k)
        return out
