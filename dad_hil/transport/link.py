"""The transport: one python-can bus as the controller, the emulator and replay use it.

:class:`Link` wraps a bus with the three things every sender here needs, written once:

- :meth:`Link.send` -- send with bounded retries. SocketCAN's ENOBUFS (a full tx queue) is
  transient and worth another try; the errnos of an interface that is down or gone
  (:data:`LINK_GONE_ERRNOS`) are not, and by policy either stop at once with a
  :class:`~dad_hil.errors.DadHilError` naming the bus (the controller) or count as one more
  failure (the emulator and replay, which outlive a link that comes back up).
- :meth:`Link.recv` -- receive with a timeout, counting and recording what came.
- :meth:`Link.wait_until` -- reach an absolute deadline by sleeping until ``spin_s`` before it
  and spinning the rest: ``time.sleep`` on a stock kernel wakes 50--100 µs late, a spin on the
  clock is exact, and absolute deadlines never accumulate delays the way a chain of sleeps does.

Counters (:attr:`Link.sent`, :attr:`~Link.received`, :attr:`~Link.refused`,
:attr:`~Link.retries`, :attr:`~Link.failures`, :attr:`~Link.last_error`) and the time spent inside
``bus.send`` (:attr:`Link.send_s`, which the controller reports per cycle as ``send_s``) are
plain attributes, cheap to read from any thread. An optional recorder sees every frame sent and
received (``dad-hil run --log``).

Where the callers have always differed -- per-send timeouts, attempts, the pause between them,
which exceptions count as refusals, what a gone link does -- the difference is a
:class:`SendPolicy`, and each caller keeps its own values in its own module.

:class:`ServicedLink` is the transport to a peer that runs in the same thread (the in-process
emulator of ``dad-hil run``): while it waits for a frame it gives the peer the chance to answer.

The clock and the sleep are injectable (tests drive :meth:`Link.wait_until` with a fake clock).
This module imports no control code and no emulator: both sides of the bus use it.
"""

from __future__ import annotations

import errno
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final

import can

from dad_hil.errors import DadHilError

__all__ = [
    "DEFAULT_SPIN_S",
    "LINK_GONE_ERRNOS",
    "SERVICE_IDLE_S",
    "Link",
    "SendPolicy",
    "ServicedLink",
]

LINK_GONE_ERRNOS: Final = frozenset({errno.ENETDOWN, errno.ENODEV, errno.ENXIO})
"""Send errors of an interface that is down or gone (``ip link set vcan0 down``, an adapter
unplugged): not transient. For the controller, retrying would only count failures while each
lockstep cycle waits for feedback that cannot come, and the loop would end many cycles later
blaming the drives for missing feedback. SocketCAN reports the downing of a link once, to the next
``send`` or ``recv`` of each socket, whichever comes first: both must stop a run."""

DEFAULT_SPIN_S: Final = 0.0002
"""Sleep until this long before a deadline, then spin (docs/design.md §5)."""

SERVICE_IDLE_S: Final = 50e-6
"""Idle step while waiting on a serviced in-process peer that has nothing to say yet."""


@dataclass(frozen=True)
class SendPolicy:
    """How :meth:`Link.send` treats a refused frame.

    The defaults are plain (three attempts back to back, python-can's blocking send, only
    ``CanOperationError`` counts, a gone link raises); each caller states its own values.
    """

    attempts: int = 3
    """Tries per frame before it counts as a failure (a full SocketCAN queue drains in ~0.1 ms)."""
    pause_s: float = 0.0
    """Sleep between two tries (0: try again at once)."""
    timeout_s: float | None = None
    """``timeout`` of each ``bus.send`` when the frame has no deadline (None: python-can's default)."""
    deadline_timeout_s: float | None = None
    """``timeout`` of each ``bus.send`` when the frame has a deadline."""
    refusals: type[Exception] | tuple[type[Exception], ...] = can.CanOperationError
    """Exceptions of ``bus.send`` that count as a refused attempt (anything else propagates)."""
    link_gone_raises: bool = True
    """A refusal with an errno of :data:`LINK_GONE_ERRNOS` raises ``DadHilError`` at once
    (after counting one failure), instead of being retried."""

    def __post_init__(self) -> None:
        if self.attempts < 1:
            raise ValueError(f"SendPolicy.attempts must be >= 1, got {self.attempts}")
        if not (math.isfinite(self.pause_s) and self.pause_s >= 0.0):
            raise ValueError(f"SendPolicy.pause_s must be a finite number >= 0, got {self.pause_s}")


class Link:
    """One python-can bus with bounded-retry sends, counted receives and deadline waits.

    ``name`` names the bus in errors (``"<name>: <python-can's message>"``). ``recorder`` is
    called with every frame sent (after it was accepted) and received. ``stamp`` sets each sent
    frame's ``timestamp`` to ``time.time()`` first, so a recording has the send time. ``clock``
    (monotonic seconds) and ``sleep`` are used for deadlines, retry pauses and :meth:`wait_until`;
    ``spin_s`` is how long before a deadline :meth:`wait_until` stops sleeping and spins.
    """

    def __init__(
        self,
        bus: can.BusABC,
        *,
        name: str = "bus",
        policy: SendPolicy | None = None,
        recorder: Callable[[can.Message], None] | None = None,
        stamp: bool = False,
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
        spin_s: float = DEFAULT_SPIN_S,
    ) -> None:
        if not (math.isfinite(spin_s) and spin_s >= 0.0):
            raise ValueError(f"spin_s must be a finite number >= 0, got {spin_s}")
        self.bus = bus
        self.name = name
        self.policy = policy if policy is not None else SendPolicy()
        self.recorder = recorder
        self.stamp = stamp
        self.clock = clock
        self.sleep = sleep
        self.spin_s = spin_s
        # The policy's fields as plain attributes: send() runs a few times per control cycle.
        p = self.policy
        self._attempts = p.attempts
        self._pause = p.pause_s
        self._timeout = p.timeout_s
        self._deadline_timeout = p.deadline_timeout_s
        self._refusals = p.refusals
        self._gone_raises = p.link_gone_raises
        self.sent = 0
        """Frames the bus accepted."""
        self.received = 0
        """Frames :meth:`recv` returned."""
        self.refused = 0
        """``bus.send`` calls that raised a refusal (every attempt, the last one too)."""
        self.retries = 0
        """Refused attempts that were followed by another attempt."""
        self.failures = 0
        """Frames given up on (all attempts refused, the deadline passed, or the link is gone)."""
        self.last_error = ""
        """The last refusal's message (one line; empty until one happens)."""
        self.send_s = 0.0
        """Time spent inside ``bus.send``, accumulated (on ``clock``)."""

    def send(self, msg: can.Message, deadline: float | None = None) -> bool:
        """Send ``msg``; True when the bus took it, False when it was given up on.

        Up to ``policy.attempts`` tries; a frame with a ``deadline`` (on ``clock``) is not tried
        again once the deadline has passed. Raises :class:`~dad_hil.errors.DadHilError` naming
        the bus when the link is gone (if the policy says so); any exception that is not a
        refusal propagates untouched.
        """
        if self.stamp:
            msg.timestamp = time.time()
        clock, bus = self.clock, self.bus
        timeout = self._timeout if deadline is None else self._deadline_timeout
        attempts = self._attempts
        for attempt in range(attempts):
            t0 = clock()
            try:
                bus.send(msg, timeout=timeout)
            except self._refusals as exc:
                self.send_s += clock() - t0
                self.refused += 1
                self.last_error = str(exc)
                if self._gone_raises and getattr(exc, "error_code", None) in LINK_GONE_ERRNOS:
                    self.failures += 1
                    raise DadHilError(f"{self.name}: {exc}") from exc
                if attempt + 1 == attempts or (deadline is not None and clock() >= deadline):
                    self.failures += 1
                    return False
                self.retries += 1
                if self._pause > 0.0:
                    self.sleep(self._pause)
                continue
            self.send_s += clock() - t0
            self.sent += 1
            if self.recorder is not None:
                self.recorder(msg)
            return True
        raise AssertionError("unreachable: SendPolicy.attempts >= 1")  # pragma: no cover

    def recv(self, timeout: float) -> can.Message | None:
        """The next frame within ``timeout`` seconds (a negative one only polls), or None.

        Errors of the bus propagate (the caller decides what a failed receive means).
        """
        return self._took(self.bus.recv(timeout=max(0.0, timeout)))

    def _took(self, msg: can.Message | None) -> can.Message | None:
        """Count and record a received frame (None passes through)."""
        if msg is not None:
            self.received += 1
            if self.recorder is not None:
                self.recorder(msg)
        return msg

    def wait_until(
        self,
        deadline: float,
        *,
        spin_s: float | None = None,
        max_sleep_s: float = math.inf,
        should_stop: Callable[[], bool] | None = None,
    ) -> bool:
        """Return at ``deadline`` (on ``clock``): sleep until ``spin_s`` before it, then spin.

        ``spin_s`` overrides the link's (0: sleep to the deadline, for a process whose other
        threads need the CPU and the GIL). Sleeps are at most ``max_sleep_s`` long; after each
        one that was cut to that length, ``should_stop()`` is asked, and True ends the wait
        early (returns False). True when the deadline was reached. A deadline in the past
        returns at once.
        """
        clock, sleep = self.clock, self.sleep
        spin = self.spin_s if spin_s is None else spin_s
        while True:
            left = deadline - clock()
            if left <= spin:
                break
            sleep(min(left - spin, max_sleep_s))
            if left > max_sleep_s and should_stop is not None and should_stop():
                return False
        while clock() < deadline:
            pass
        return True


class ServicedLink(Link):
    """A :class:`Link` to a peer that runs in the caller's own thread, given turns while waiting.

    ``service`` lets the peer handle what it has been sent and answer (the in-process emulator's
    ``InlineEmulator.service``). :meth:`recv` calls it, takes what it answered, and while
    nothing comes idles :data:`SERVICE_IDLE_S` and tries again until the timeout -- a peer that
    is not a thread of its own answers only when given the chance.
    """

    def __init__(self, bus: can.BusABC, service: Callable[[], None], **link: Any) -> None:
        """``link``: the keyword arguments of :class:`Link`."""
        super().__init__(bus, **link)
        self.service = service

    def recv(self, timeout: float) -> can.Message | None:
        """The peer's next frame within ``timeout`` seconds (servicing it meanwhile), or None."""
        clock, bus, service = self.clock, self.bus, self.service
        end = clock() + max(0.0, timeout)
        while True:
            service()
            msg = bus.recv(timeout=0.0)
            if msg is not None or clock() >= end:
                break
            self.sleep(SERVICE_IDLE_S)
        return self._took(msg)
