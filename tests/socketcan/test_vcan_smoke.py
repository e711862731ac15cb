"""Smoke tests of real SocketCAN on vcan0: the kernel, python-can and can-utils working together.

No mocks: every frame goes through the kernel's CAN stack. These tests prove that the VM recipe of
``.ci/socketcan-vm`` gives a working vcan0 and show the behaviour later tests rely on: frames keep their
order and content between sockets, candump's ``-L`` log is what ``can.LogReader`` reads, cansend is heard
by python-can, and a send that the kernel cannot queue raises ``can.CanOperationError`` (ENOBUFS)
instead of losing the frame silently. Waits are bounded (``socketcan_timeout``); nothing asserts timing.
"""

from __future__ import annotations

import errno
import signal
import socket
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import can
import pytest

if TYPE_CHECKING:
    from conftest import VcanLink

pytestmark = pytest.mark.socketcan

BusFactory = Callable[..., can.BusABC]
Key = tuple[int, bool, bool, int, bytes]

# Marker ids for the candump handshake; _varied_frames never produces them.
SYNC_ID = 0x1ABCDEF0
END_ID = 0x1ABCDEF1
SENTINEL_ID = 0x7FF


def _key(msg: can.Message) -> Key:
    """What must survive the trip: id, id kind, remote flag, DLC and payload."""
    return (msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.dlc, bytes(msg.data or b""))


def _varied_frames(count: int) -> list[can.Message]:
    """``count`` deterministic classic CAN frames: 11- and 29-bit ids, DLC 0..8, some remote frames."""
    frames = []
    for i in range(count):
        extended = i % 3 == 1
        arbitration_id = (0x1234567 + i * 0x10101) & 0x1FFFFFFF if extended else (0x010 + i * 37) % 0x7F0
        dlc = i % 9
        if i % 17 == 5:
            frames.append(
                can.Message(
                    arbitration_id=arbitration_id, is_extended_id=extended, is_remote_frame=True, dlc=dlc
                )
            )
        else:
            data = bytes((i * 7 + k * 31) & 0xFF for k in range(dlc))
            frames.append(can.Message(arbitration_id=arbitration_id, is_extended_id=extended, data=data))
    return frames


def _recv_until(
    bus: can.BusABC, done: Callable[[list[can.Message]], bool], timeout: float
) -> list[can.Message]:
    """Receive frames until ``done(received)`` or ``timeout`` seconds pass; return what arrived."""
    received: list[can.Message] = []
    deadline = time.monotonic() + timeout
    while not done(received):
        left = deadline - time.monotonic()
        if left <= 0:
            break
        msg = bus.recv(timeout=min(left, 1.0))
        if msg is not None:
            received.append(msg)
    return received


def test_two_buses_round_trip_100_frames_in_order(
    socketcan_bus: BusFactory, socketcan_timeout: float
) -> None:
    """100 varied frames sent on one socket arrive on another, in order, bit for bit."""
    tx = socketcan_bus()
    rx = socketcan_bus()
    frames = _varied_frames(100)
    for msg in frames:
        tx.send(msg)
    received = _recv_until(rx, lambda got: len(got) >= len(frames), socketcan_timeout)
    assert [_key(m) for m in received] == [_key(m) for m in frames]
    assert all(m.channel == "vcan0" and not m.is_error_frame and not m.is_fd for m in received)


def _wait_for_text(
    path: Path, text: str, proc: subprocess.Popen[bytes], timeout: float, poke: Callable[[], None]
) -> None:
    """Call ``poke`` until ``text`` shows up in ``path`` (written by ``proc``), or fail after ``timeout``."""
    deadline = time.monotonic() + timeout
    while text not in path.read_text():
        if proc.poll() is not None:
            pytest.fail(f"candump exited early with {proc.returncode}")
        if time.monotonic() > deadline:
            pytest.fail(f"candump did not record {text!r} within {timeout:.0f} s")
        poke()
        time.sleep(0.2)


def test_candump_log_reads_back_with_logreader(
    socketcan_bus: BusFactory, can_tool: Callable[[str], str], tmp_path: Path, socketcan_timeout: float
) -> None:
    """``candump -L vcan0`` records python-can's frames; ``can.LogReader`` reads the same frames back."""
    candump = can_tool("candump")
    log = tmp_path / "candump.log"
    tx = socketcan_bus()
    frames = _varied_frames(60)
    with log.open("wb") as out:
        proc = subprocess.Popen([candump, "-L", "vcan0"], stdout=out, stdin=subprocess.DEVNULL)
    try:
        # candump gives no "ready" signal: send marker frames until one is in its log, so no test frame
        # is sent before its socket is bound.
        _wait_for_text(
            log,
            f"{SYNC_ID:08X}#",
            proc,
            socketcan_timeout,
            lambda: tx.send(can.Message(arbitration_id=SYNC_ID, is_extended_id=True)),
        )
        for msg in frames:
            tx.send(msg)
        tx.send(can.Message(arbitration_id=END_ID, is_extended_id=True))
        _wait_for_text(log, f"{END_ID:08X}#", proc, socketcan_timeout, lambda: None)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=socketcan_timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    with can.LogReader(log) as reader:
        logged = [m for m in reader if m.arbitration_id not in (SYNC_ID, END_ID)]
    assert [_key(m) for m in logged] == [_key(m) for m in frames]
    assert {m.channel for m in logged} == {"vcan0"}


@pytest.mark.parametrize(
    ("frame", "expected"),
    [
        ("123#DEADBEEF", (0x123, False, False, 4, bytes.fromhex("DEADBEEF"))),
        ("1F334455#1122334455667788", (0x1F334455, True, False, 8, bytes.fromhex("1122334455667788"))),
        ("7FF#R", (0x7FF, False, True, 0, b"")),
    ],
)
def test_cansend_is_received_by_python_can(
    socketcan_bus: BusFactory,
    can_tool: Callable[[str], str],
    socketcan_timeout: float,
    frame: str,
    expected: Key,
) -> None:
    """A frame from can-utils' ``cansend`` arrives at a python-can bus unchanged."""
    cansend = can_tool("cansend")
    rx = socketcan_bus()  # bound before cansend runs, so the frame cannot be missed
    subprocess.run([cansend, "vcan0", frame], check=True, timeout=socketcan_timeout, stdin=subprocess.DEVNULL)
    received = _recv_until(rx, lambda got: len(got) >= 1, socketcan_timeout)
    assert [_key(m) for m in received] == [expected]


@pytest.mark.parametrize("shaping", ["txqueuelen-1", "pfifo-limit-0", "tbf-slow"])
def test_burst_frames_either_arrive_or_send_raises(
    socketcan_bus: BusFactory,
    vcan_link: VcanLink,
    socketcan_timeout: float,
    record_property: Callable[[str, object], None],
    shaping: str,
) -> None:
    """Under a short tx queue every frame of a burst either arrives or its ``send`` raises ENOBUFS.

    * ``txqueuelen-1``: what DESIGN §6 describes for real adapters. vcan keeps its ``noqueue`` qdisc and
      hands each frame over synchronously, so here nothing is expected to fail; only the invariant holds.
    * ``pfifo-limit-0``: a queue that can hold nothing and cannot be bypassed, so the kernel drops every
      frame and every ``send`` must raise ENOBUFS (python-can does not retry).
    * ``tbf-slow``: a token bucket draining at 1 kbit/s, like a slow bus: a mix of both outcomes.
    """
    vcan_link.set_txqueuelen(1)
    if shaping == "pfifo-limit-0":
        vcan_link.set_qdisc("pfifo", "limit", "0")
    elif shaping == "tbf-slow":
        vcan_link.set_qdisc("tbf", "rate", "1kbit", "burst", "160", "limit", "160")
    tx = socketcan_bus()
    rx = socketcan_bus()
    # Room for the whole burst on the receiving side (the default buffer holds ~280 frames), so a frame
    # that does not arrive can only have been refused by the sender's queue.
    rx.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)

    burst = [
        can.Message(arbitration_id=0x100 + i, is_extended_id=False, data=i.to_bytes(2, "big") * 4)
        for i in range(200)
    ]
    raised: list[int] = []
    for i, msg in enumerate(burst):
        try:
            tx.send(msg)
        except can.CanOperationError as exc:  # any other exception type fails the test
            assert exc.error_code == errno.ENOBUFS, f"frame {i}: unexpected send error {exc!r}"
            raised.append(i)
    refused = set(raised)
    accepted = [msg for i, msg in enumerate(burst) if i not in refused]
    received = _recv_until(rx, lambda got: len(got) >= len(accepted), socketcan_timeout)

    # Back to the default queue, then a sentinel: everything still in flight arrives before it, so any
    # frame that raised but was delivered anyway would show up here.
    vcan_link.restore()
    tx.send(can.Message(arbitration_id=SENTINEL_ID, is_extended_id=False, data=b"END"))
    received += _recv_until(
        rx, lambda got: bool(got) and got[-1].arbitration_id == SENTINEL_ID, socketcan_timeout
    )
    assert received and received[-1].arbitration_id == SENTINEL_ID, "sentinel frame never arrived"

    record_property("enobufs", len(raised))
    print(
        f"{shaping}: {len(raised)} of {len(burst)} sends raised ENOBUFS, {len(received) - 1} frames arrived"
    )
    assert [_key(m) for m in received[:-1]] == [_key(m) for m in accepted]
    if shaping == "pfifo-limit-0":
        assert len(raised) == len(burst)


def test_link_down_raises_enetdown_once_then_buses_recover(
    socketcan_bus: BusFactory, vcan_link: VcanLink, socketcan_timeout: float
) -> None:
    """``ip link set vcan0 down`` makes ``send`` raise ENETDOWN and leaves ENETDOWN pending on every socket.

    The kernel (net/can/raw.c) sets the error on each raw socket bound to the device when it goes down,
    so a bus that was only receiving gets one ``CanOperationError(ENETDOWN)`` from its next ``recv``,
    even after the link is up again. After that one error the same bus objects work normally: a reader
    must survive that exception rather than treat it as fatal.
    """
    tx = socketcan_bus()
    rx = socketcan_bus()
    vcan_link.down()
    assert not vcan_link.is_up
    with pytest.raises(can.CanOperationError) as sent_down:
        tx.send(can.Message(arbitration_id=0x321, is_extended_id=False, data=b"\x01"))
    assert sent_down.value.error_code == errno.ENETDOWN
    vcan_link.up()
    with pytest.raises(can.CanOperationError) as pending:
        rx.recv(timeout=socketcan_timeout)
    assert pending.value.error_code == errno.ENETDOWN
    tx.send(can.Message(arbitration_id=0x322, is_extended_id=False, data=b"\x02"))
    received = _recv_until(rx, lambda got: any(m.arbitration_id == 0x322 for m in got), socketcan_timeout)
    # The frame refused while down must not turn up later: only the one sent after "up" arrives.
    assert [_key(m) for m in received] == [(0x322, False, False, 1, b"\x02")]
