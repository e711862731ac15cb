"""The transport (:mod:`dad_hil.transport.link`): bounded-retry sends, the link-gone errnos, counted and
recorded receives, the sleep-then-spin wait and the serviced link of the in-process emulator.

Real python-can virtual buses throughout; the failing ones are subclasses of python-can's
``VirtualBus`` that refuse sends the way python-can's SocketCAN bus does (``CanOperationError``
with the errno). :meth:`Link.wait_until` is driven by an injected clock and sleep, so the
sleep/spin split is checked exactly and no test depends on how fast this machine is.
"""

from __future__ import annotations

import errno
from collections.abc import Iterator

import can
import pytest
from can.interfaces.virtual import VirtualBus

from dad_hil.errors import DadHilError
from dad_hil.transport.link import SERVICE_IDLE_S, Link, SendPolicy, ServicedLink


class _Refusing(VirtualBus):
    """A virtual bus whose next ``refuse`` sends raise ``CanOperationError(code)``; it keeps the
    ``timeout`` of every send call."""

    def __init__(self, channel: str, refuse: int = 0, code: int = errno.ENOBUFS) -> None:
        super().__init__(channel=channel, receive_own_messages=False)
        self.refuse = refuse
        self.code = code
        self.timeouts: list[float | None] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.timeouts.append(timeout)
        if self.refuse > 0:
            self.refuse -= 1
            # What python-can's SocketcanBus raises when sendmsg() fails with this errno.
            raise can.CanOperationError(f"Failed to transmit: {errno.errorcode[self.code]}", self.code)
        super().send(msg, timeout)


class _FakeTime:
    """A clock that moves ``tick`` seconds per reading, and a sleep that moves it by the sleep.

    Every call is kept, so a test sees exactly how a wait was split into sleeping and spinning.
    """

    def __init__(self, start: float = 0.0, tick: float = 1e-5) -> None:
        self.t = start
        self.tick = tick
        self.reads = 0
        self.sleeps: list[float] = []

    def clock(self) -> float:
        now = self.t
        self.t += self.tick
        self.reads += 1
        return now

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.t += seconds


@pytest.fixture
def pair(channel: str) -> Iterator[tuple[_Refusing, can.BusABC]]:
    """A refusing bus and a plain peer on the same virtual channel."""
    tx = _Refusing(channel)
    rx = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        yield tx, rx
    finally:
        tx.shutdown()
        rx.shutdown()


def _frame(i: int = 0) -> can.Message:
    return can.Message(arbitration_id=0x080, data=bytes([i]), is_extended_id=False)


def _arrived(rx: can.BusABC) -> list[bytes]:
    got = []
    while (m := rx.recv(0.0)) is not None:
        got.append(bytes(m.data))
    return got


# --- send: bounded retries ----------------------------------------------------------------------


def test_enobufs_is_retried_and_the_frame_goes_out_once(pair: tuple[_Refusing, can.BusABC]) -> None:
    tx, rx = pair
    fake = _FakeTime()
    link = Link(tx, policy=SendPolicy(attempts=3, pause_s=0.0001), clock=fake.clock, sleep=fake.sleep)
    tx.refuse = 2
    assert link.send(_frame(7)) is True
    assert _arrived(rx) == [b"\x07"]
    assert (link.sent, link.refused, link.retries, link.failures) == (1, 2, 2, 0)
    assert "ENOBUFS" in link.last_error
    assert fake.sleeps == [0.0001, 0.0001], "one pause before each new try"


def test_a_frame_refused_every_time_is_counted_once_and_not_sent(pair: tuple[_Refusing, can.BusABC]) -> None:
    tx, rx = pair
    link = Link(tx, policy=SendPolicy(attempts=3))
    tx.refuse = 10
    assert link.send(_frame()) is False
    assert _arrived(rx) == []
    # Three refused attempts, two of them tried again, one frame given up on.
    assert (link.sent, link.refused, link.retries, link.failures) == (0, 3, 2, 1)
    assert tx.refuse == 7, "exactly the policy's attempts"
    tx.refuse = 0
    assert link.send(_frame(1)) is True and _arrived(rx) == [b"\x01"]
    assert (link.sent, link.failures) == (1, 1)


def test_a_frame_past_its_deadline_is_not_tried_again(pair: tuple[_Refusing, can.BusABC]) -> None:
    tx, _ = pair
    fake = _FakeTime(start=10.0)
    link = Link(tx, policy=SendPolicy(attempts=3), clock=fake.clock, sleep=fake.sleep)
    tx.refuse = 10
    assert link.send(_frame(), deadline=5.0) is False
    assert (link.refused, link.retries, link.failures) == (1, 0, 1)
    assert tx.refuse == 9
    assert link.send(_frame(), deadline=1e9) is False  # a deadline far away: all attempts
    assert (link.refused, link.retries, link.failures) == (4, 2, 2)


def test_each_send_gets_the_policys_timeout_for_frames_with_and_without_a_deadline(
    pair: tuple[_Refusing, can.BusABC],
) -> None:
    tx, _ = pair
    link = Link(tx, policy=SendPolicy(timeout_s=0.05, deadline_timeout_s=0.0005))
    link.send(_frame())
    link.send(_frame(), deadline=1e18)
    assert tx.timeouts == [0.05, 0.0005]


def test_only_the_policys_refusals_are_caught(pair: tuple[_Refusing, can.BusABC]) -> None:
    """The controller counts only ``CanOperationError``; the emulator counts every ``CanError``."""
    tx, _ = pair

    class _TimesOut(_Refusing):
        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            raise can.CanTimeoutError("Failed to transmit: timed out")

    bus = _TimesOut(tx.channel_id)
    try:
        with pytest.raises(can.CanTimeoutError):
            Link(bus, policy=SendPolicy(refusals=can.CanOperationError)).send(_frame())
        counted = Link(bus, policy=SendPolicy(attempts=2, refusals=can.CanError))
        assert counted.send(_frame()) is False
        assert (counted.refused, counted.failures, counted.last_error) == (
            2,
            1,
            "Failed to transmit: timed out",
        )
    finally:
        bus.shutdown()


# --- send: the link is gone -------------------------------------------------------------------


@pytest.mark.parametrize("code", [errno.ENETDOWN, errno.ENODEV, errno.ENXIO])
def test_a_gone_link_raises_at_once_naming_the_bus(pair: tuple[_Refusing, can.BusABC], code: int) -> None:
    tx, rx = pair
    link = Link(tx, name="test bus", policy=SendPolicy(attempts=3))
    tx.refuse, tx.code = 10, code
    with pytest.raises(DadHilError, match=f"^test bus: Failed to transmit: {errno.errorcode[code]} "):
        link.send(_frame())
    assert tx.refuse == 9, "no retry of a link that is gone"
    assert (link.sent, link.refused, link.retries, link.failures) == (0, 1, 0, 1)
    assert _arrived(rx) == []


def test_a_gone_link_is_only_counted_when_the_policy_says_so(pair: tuple[_Refusing, can.BusABC]) -> None:
    """The emulator and replay outlive a downed link: its refusals count like any other."""
    tx, _ = pair
    link = Link(tx, policy=SendPolicy(attempts=3, link_gone_raises=False))
    tx.refuse, tx.code = 10, errno.ENETDOWN
    assert link.send(_frame()) is False
    assert (link.refused, link.retries, link.failures) == (3, 2, 1)
    assert "ENETDOWN" in link.last_error


def test_policy_values_are_checked() -> None:
    with pytest.raises(ValueError, match="attempts"):
        SendPolicy(attempts=0)
    with pytest.raises(ValueError, match="pause_s"):
        SendPolicy(pause_s=-1.0)


# --- recording and receiving ----------------------------------------------------------------------


def test_the_recorder_sees_every_frame_sent_and_received_and_sends_are_stamped(
    pair: tuple[_Refusing, can.BusABC],
) -> None:
    tx, rx = pair
    seen: list[can.Message] = []
    link = Link(tx, recorder=seen.append, stamp=True)
    out = _frame(3)
    out.timestamp = 0.0
    tx.refuse = 1
    assert link.send(out)
    assert len(seen) == 1 and seen[0] is out and out.timestamp > 0.0, (
        "recorded once, after it went out, with its send time"
    )
    rx.send(_frame(4))
    got = link.recv(1.0)
    assert got is not None and bytes(got.data) == b"\x04"
    assert seen[1] is got and link.received == 1
    assert link.recv(0.0) is None and link.recv(-1.0) is None, (
        "nothing waiting: None, a negative timeout polls"
    )
    assert link.received == 1 and len(seen) == 2
    tx.refuse = 10
    link.send(_frame(5))
    assert len(seen) == 2, "a refused frame is not recorded"


def test_time_inside_bus_send_is_accumulated_on_the_links_clock(pair: tuple[_Refusing, can.BusABC]) -> None:
    tx, _ = pair
    fake = _FakeTime(tick=0.25)
    link = Link(tx, policy=SendPolicy(attempts=2), clock=fake.clock, sleep=fake.sleep)
    link.send(_frame())  # one attempt: two clock readings around bus.send
    assert link.send_s == 0.25
    tx.refuse = 1
    link.send(_frame())  # a refused attempt and a good one, each timed
    assert link.send_s == 0.75


# --- wait_until: sleep, then spin -------------------------------------------------------------


@pytest.fixture
def idle(channel: str) -> Iterator[can.BusABC]:
    """A bus for the waits, which never touch it."""
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        yield bus
    finally:
        bus.shutdown()


def test_wait_until_sleeps_to_spin_s_before_the_deadline_then_spins_to_it(idle: can.BusABC) -> None:
    fake = _FakeTime(start=0.0, tick=1e-5)
    link = Link(idle, clock=fake.clock, sleep=fake.sleep, spin_s=0.0002)
    assert link.wait_until(1.0) is True
    # One sleep, to 0.2 ms before the deadline (read at t = 0)...
    assert fake.sleeps == [pytest.approx(0.9998, abs=1e-12)]
    # ...then the clock is read until it reaches the deadline: one reading after the sleep
    # (t = 0.99981, inside the spin window), then the spin's ~19 readings, the last one >= 1.0.
    assert 18 <= fake.reads - 2 <= 21
    assert fake.t - fake.tick >= 1.0 > fake.t - 2 * fake.tick


def test_wait_until_with_spin_zero_only_sleeps(idle: can.BusABC) -> None:
    fake = _FakeTime(start=2.0, tick=1e-6)
    link = Link(idle, clock=fake.clock, sleep=fake.sleep, spin_s=0.0002)
    assert link.wait_until(2.5, spin_s=0.0) is True
    assert fake.sleeps == [pytest.approx(0.5, abs=1e-12)]
    assert fake.reads == 3, "the reading before the sleep, the one after it, one of the spin"


def test_wait_until_a_deadline_in_the_past_returns_at_once(idle: can.BusABC) -> None:
    fake = _FakeTime(start=5.0)
    link = Link(idle, clock=fake.clock, sleep=fake.sleep)
    assert link.wait_until(4.0) is True
    assert fake.sleeps == [] and fake.reads == 2


def test_wait_until_sleeps_long_gaps_in_pieces_and_stops_when_asked(idle: can.BusABC) -> None:
    fake = _FakeTime(start=0.0, tick=1e-6)
    link = Link(idle, clock=fake.clock, sleep=fake.sleep, spin_s=0.0)
    asked: list[float] = []

    def never() -> bool:
        asked.append(fake.t)
        return False

    assert link.wait_until(0.35, max_sleep_s=0.1, should_stop=never) is True
    assert fake.sleeps[:3] == [0.1, 0.1, 0.1] and len(fake.sleeps) == 4
    assert fake.sleeps[3] == pytest.approx(0.05, abs=1e-5)
    assert len(asked) == 3, "asked after each sleep that was cut to max_sleep_s, not after the last"

    fake2 = _FakeTime(tick=1e-6)
    link2 = Link(idle, clock=fake2.clock, sleep=fake2.sleep)
    calls = iter([False, True])
    assert link2.wait_until(10.0, max_sleep_s=0.1, should_stop=lambda: next(calls)) is False
    assert fake2.sleeps == [0.1, 0.1], "stopped after the second piece"


# --- the serviced link (in-process emulator) ----------------------------------------------------


class _Peer:
    """A peer in the caller's thread: on its ``answer_on``-th turn it sends one frame."""

    def __init__(self, channel: str, answer_on: int) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.answer_on = answer_on
        self.turns = 0

    def service(self) -> None:
        self.turns += 1
        if self.turns == self.answer_on:
            self.bus.send(_frame(9))


def test_a_serviced_link_gives_the_peer_turns_while_it_waits(channel: str) -> None:
    peer = _Peer(channel, answer_on=3)
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        fake = _FakeTime(tick=1e-6)
        seen: list[can.Message] = []
        link = ServicedLink(bus, peer.service, recorder=seen.append, clock=fake.clock, sleep=fake.sleep)
        got = link.recv(1.0)
        assert got is not None and bytes(got.data) == b"\x09"
        assert peer.turns == 3 and fake.sleeps == [SERVICE_IDLE_S, SERVICE_IDLE_S]
        assert link.received == 1 and len(seen) == 1 and seen[0] is got
        # A peer with nothing to say: turns until the timeout, then None.
        fake.sleeps.clear()
        assert link.recv(10 * SERVICE_IDLE_S) is None
        assert 9 <= len(fake.sleeps) <= 10 and peer.turns == 3 + len(fake.sleeps) + 1
        assert link.received == 1
    finally:
        bus.shutdown()
        peer.bus.shutdown()
