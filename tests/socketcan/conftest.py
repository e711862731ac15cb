"""Skip rules and fixtures for tests that need a real SocketCAN ``vcan0``.

Every test in this folder is marked ``socketcan`` automatically. Such tests are skipped, with the reason
shown by ``pytest -ra``, when the kernel has no SocketCAN (``AF_CAN`` raw sockets fail, as on the dev/CI
host) or when ``vcan0`` is missing or down. On a host without CAN they run inside a VM with
``bash .ci/socketcan-vm`` (see docs/design.md §6); on your own Linux, create ``vcan0`` as the README says.

Fixtures for reuse:

* ``vcan_channel`` -- the interface name, ``"vcan0"``.
* ``socketcan_bus`` -- a factory that opens ``can.Bus(interface="socketcan", channel="vcan0", ...)``
  objects and shuts every one of them down at teardown.
* ``vcan_link`` -- changes the link (``ip link set vcan0 down/up``, ``txqueuelen``, a ``tc`` root qdisc)
  and restores the original state at teardown. Needs root (skips otherwise).
* ``can_tool`` -- the path of a can-utils program (``candump``, ``cansend``, ...), or a skip.
* ``socketcan_timeout`` -- a generous bound (seconds) for waits on frames. Inside the VM everything is
  10-50x slower, so a wait bounds a hang; it is never a timing assertion.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import pytest

VCAN_CHANNEL = "vcan0"
# Set by .ci/socketcan-vm inside the VM, so tests can tell they run under slow software emulation.
IN_VM = os.environ.get("DAD_HIL_SOCKETCAN_VM") == "1"
# Upper bound for one wait on a frame or a subprocess. Generous: under TCG emulation a Python start
# alone takes ~10 s. Reaching it means "hung", never "too slow".
WAIT_S = 60.0 if IN_VM else 20.0

_HERE = Path(__file__).resolve().parent
_IFF_UP = 0x1  # from <linux/if.h>; vcan's operstate is "unknown" even when up, so read the flags.
_unavailable_reason: str | None = None
_checked = False


def _socketcan_unavailable(channel: str = VCAN_CHANNEL) -> str | None:
    """Why SocketCAN on ``channel`` cannot be used here, or None when it can."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no socket.AF_CAN (not Linux?)"
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return (
            f"kernel has no SocketCAN (AF_CAN raw socket: {exc.strerror}); "
            "run these tests in a VM with `bash .ci/socketcan-vm`"
        )
    sock.close()
    sysfs = Path("/sys/class/net") / channel
    if not sysfs.exists():
        return (
            f"{channel} does not exist (sudo modprobe vcan; sudo ip link add dev {channel} type vcan; "
            f"sudo ip link set up {channel})"
        )
    try:
        flags = int((sysfs / "flags").read_text().strip(), 16)
    except (OSError, ValueError) as exc:
        return f"cannot read {sysfs / 'flags'}: {exc}"
    if not flags & _IFF_UP:
        return f"{channel} is down (sudo ip link set up {channel})"
    return None


def _is_in_this_folder(item: pytest.Item) -> bool:
    return _HERE in item.path.resolve().parents


# tryfirst: the marker must be on the items before pytest's own "-m socketcan" deselection runs
# (also a pytest_collection_modifyitems hook), or `pytest -m socketcan tests/socketcan` selects nothing.
@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark this folder's tests ``socketcan``; skip every ``socketcan`` test where vcan0 is unusable."""
    global _unavailable_reason, _checked
    for item in items:
        if _is_in_this_folder(item) and item.get_closest_marker("socketcan") is None:
            item.add_marker(pytest.mark.socketcan)
    if not _checked:
        _unavailable_reason = _socketcan_unavailable()
        _checked = True
    if _unavailable_reason is None:
        return
    skip = pytest.mark.skip(reason=f"socketcan: {_unavailable_reason}")
    for item in items:
        if item.get_closest_marker("socketcan") is not None:
            item.add_marker(skip)


@pytest.fixture
def vcan_channel() -> str:
    """The SocketCAN interface the tests use: ``"vcan0"``."""
    return VCAN_CHANNEL


@pytest.fixture
def socketcan_timeout() -> float:
    """Bound (s) for one wait on a frame or a subprocess; a hang guard, never an assertion."""
    return WAIT_S


@pytest.fixture
def socketcan_bus(vcan_channel: str) -> Iterator[Callable[..., can.BusABC]]:
    """Factory: ``socketcan_bus(**kwargs)`` opens a SocketCAN bus on vcan0; all are shut down at teardown.

    Keyword arguments go to ``can.Bus`` (e.g. ``receive_own_messages=True``, ``can_filters=[...]``,
    ``fd=True``). Each bus is its own raw socket, so two buses in one process hear each other's frames
    through the kernel exactly as two processes would.
    """
    opened: list[can.BusABC] = []

    def open_bus(**kwargs: Any) -> can.BusABC:
        bus = can.Bus(interface="socketcan", channel=vcan_channel, **kwargs)
        opened.append(bus)
        return bus

    yield open_bus
    for bus in reversed(opened):
        bus.shutdown()


@pytest.fixture
def can_tool() -> Callable[[str], str]:
    """Factory: ``can_tool("candump")`` gives the program's path, or skips the test if it is missing."""

    def find(name: str) -> str:
        path = shutil.which(name)
        if path is None:
            pytest.skip(f"{name} not found (apt-get install can-utils)")
        return path

    return find


class VcanLink:
    """Changes a CAN link with ``ip``/``tc`` and remembers what to undo.

    The fixture ``vcan_link`` calls :meth:`restore` at teardown, which puts back the original
    up/down state, txqueuelen and root qdisc, whatever the test did (or failed to do) in between.
    """

    def __init__(self, channel: str) -> None:
        self.channel = channel
        self._sysfs = Path("/sys/class/net") / channel
        self._ip = shutil.which("ip") or "/sbin/ip"
        self._tc = shutil.which("tc") or "/sbin/tc"
        self.original_up = self.is_up
        self.original_txqueuelen = self.txqueuelen
        self._qdisc_changed = False

    @property
    def is_up(self) -> bool:
        """Whether the interface is administratively up (IFF_UP)."""
        return bool(int((self._sysfs / "flags").read_text().strip(), 16) & _IFF_UP)

    @property
    def txqueuelen(self) -> int:
        """The interface's tx_queue_len as the kernel reports it."""
        return int((self._sysfs / "tx_queue_len").read_text().strip())

    def _run(self, *argv: str) -> None:
        proc = subprocess.run(argv, capture_output=True, text=True, timeout=WAIT_S, check=False)
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(argv)} failed ({proc.returncode}): {proc.stderr.strip()}")

    def down(self) -> None:
        """``ip link set <channel> down``: open sockets then get ENETDOWN on send."""
        self._run(self._ip, "link", "set", self.channel, "down")

    def up(self) -> None:
        """``ip link set <channel> up``."""
        self._run(self._ip, "link", "set", self.channel, "up")

    def set_txqueuelen(self, length: int) -> None:
        """``ip link set <channel> txqueuelen N``.

        Note: vcan is created with the ``noqueue`` qdisc, which ignores txqueuelen (vcan delivers each
        frame synchronously), so on vcan this alone never makes ``send`` fail; combine it with
        :meth:`set_qdisc` (e.g. ``"pfifo_fast"``) to get a queue whose length is txqueuelen.
        """
        self._run(self._ip, "link", "set", self.channel, "txqueuelen", str(length))

    def set_qdisc(self, *spec: str) -> None:
        """``tc qdisc replace dev <channel> root SPEC...``, e.g. ``set_qdisc("pfifo", "limit", "0")``.

        A queue that overflows makes the kernel drop the frame and ``send`` raise ENOBUFS, as a real
        adapter does when its bus cannot keep up.
        """
        self._qdisc_changed = True
        self._run(self._tc, "qdisc", "replace", "dev", self.channel, "root", *spec)

    def restore(self) -> None:
        """Put back the root qdisc, txqueuelen and up/down state found when the fixture started."""
        errors: list[str] = []
        if self._qdisc_changed:
            # Deleting the root qdisc returns the device to its default (noqueue for vcan).
            try:
                self._run(self._tc, "qdisc", "del", "dev", self.channel, "root")
                self._qdisc_changed = False
            except RuntimeError as exc:
                errors.append(str(exc))
        if self.txqueuelen != self.original_txqueuelen:
            try:
                self.set_txqueuelen(self.original_txqueuelen)
            except RuntimeError as exc:
                errors.append(str(exc))
        if self.is_up != self.original_up:
            try:
                self.up() if self.original_up else self.down()
            except RuntimeError as exc:
                errors.append(str(exc))
        if errors:
            raise RuntimeError(f"could not restore {self.channel}: " + "; ".join(errors))


@pytest.fixture
def vcan_link(vcan_channel: str) -> Iterator[VcanLink]:
    """A :class:`VcanLink` for vcan0 whose changes are undone at teardown. Skips unless root."""
    if os.geteuid() != 0:
        pytest.skip("changing vcan0 (ip link / tc) needs root")
    link = VcanLink(vcan_channel)
    try:
        yield link
    finally:
        link.restore()
