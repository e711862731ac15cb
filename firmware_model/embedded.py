"""The emulated rig inside the controller's own process, on a python-can ``virtual`` bus.

This is what ``dad-hil run`` uses when the config says ``bus.interface: embedded`` (the
default): no hardware, no kernel modules. :class:`EmbeddedEmulator` opens its own virtual bus
on ``channel`` and runs an :class:`~firmware_model.emulator.Emulator` in a daemon thread; the
controller opens a second virtual bus on the same channel and talks to it as to real drives::

    with EmbeddedEmulator(cfg, "dad-hil", lockstep=True) as emu:
        bus = can.Bus(interface="virtual", channel="dad-hil", receive_own_messages=False)
        ...                      # run the controller; emu.check() raises if the emulator died
        bus.shutdown()
    # here the thread has stopped, the drives are off and the emulator's bus is closed

The emulator's bus is opened in ``__enter__`` (in the caller's thread), before it returns, so
no frame the controller sends afterwards is lost. On exit the thread is stopped and joined, the
bus is closed, and an exception the thread died with is re-raised in the caller's thread (when
the ``with`` body itself raised, that error wins and the emulator's is attached as a note).
The physics kernels are numba ``nogil``, so the controller thread runs while the plant integrates.
"""

from __future__ import annotations

import threading
import time
from types import TracebackType
from typing import Final

import can

from dad_hil.config import Config
from firmware_model.emulator import Emulator, EmulatorStats

__all__ = ["EmbeddedEmulator", "EmulatorThreadError", "InlineEmulator"]

JOIN_TIMEOUT_S: Final = 5.0
"""How long ``__exit__`` waits for the thread; its receive loop wakes at least every 50 ms."""


class EmulatorThreadError(RuntimeError):
    """The emulator thread did not stop when asked (it is a daemon and dies with the process)."""


class EmbeddedEmulator:
    """Context manager: the emulated rig on virtual bus ``channel``, in a daemon thread."""

    def __init__(self, cfg: Config, channel: str, *, lockstep: bool) -> None:
        self.cfg: Config = cfg
        self.channel: str = channel
        self.lockstep: bool = lockstep
        self._stop = threading.Event()
        self._bus: can.BusABC | None = None
        self._emulator: Emulator | None = None
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._closed = False

    # --- context manager ---------------------------------------------------------------------

    def __enter__(self) -> EmbeddedEmulator:
        if self._thread is not None or self._closed:
            raise RuntimeError("an EmbeddedEmulator can be entered only once")
        bus = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        try:
            self._emulator = Emulator(self.cfg, bus, lockstep=self.lockstep)
            self._bus = bus
            self._thread = threading.Thread(
                target=self._main, name=f"dad-hil-emulator[{self.channel}]", daemon=True
            )
            self._thread.start()
        except BaseException:
            bus.shutdown()
            self._bus = None
            raise
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        problem = self._stop_and_close()
        if problem is None:
            return
        if exc is not None:
            # Keep the body's error (usually the more direct symptom) and say what else failed.
            exc.add_note(f"meanwhile the emulator thread failed: {type(problem).__name__}: {problem}")
            return
        raise problem

    # --- while running -----------------------------------------------------------------------

    @property
    def emulator(self) -> Emulator:
        """The running emulator (only touch its thread-safe parts: ``stats``)."""
        if self._emulator is None:
            raise RuntimeError("EmbeddedEmulator is not entered")
        return self._emulator

    @property
    def stats(self) -> EmulatorStats:
        """The emulator's counters (safe to read from any thread)."""
        return self.emulator.stats

    @property
    def alive(self) -> bool:
        """True while the emulator thread runs."""
        return self._thread is not None and self._thread.is_alive()

    @property
    def error(self) -> BaseException | None:
        """The exception the emulator thread died with, if it did."""
        return self._error

    def check(self) -> None:
        """Raise the emulator thread's exception now if it has died with one."""
        if self._error is not None:
            raise self._error

    # --- internals ---------------------------------------------------------------------------

    def _main(self) -> None:
        assert self._emulator is not None
        try:
            self._emulator.run(self._stop)
        except BaseException as exc:  # handed to the caller's thread by __exit__ / check()
            self._error = exc

    def _stop_and_close(self) -> BaseException | None:
        """Stop and join the thread, close the bus; return the error to report, if any."""
        if self._closed:
            return None
        self._closed = True
        self._stop.set()
        stuck = False
        if self._thread is not None:
            self._thread.join(JOIN_TIMEOUT_S)
            stuck = self._thread.is_alive()
        if self._bus is not None:
            self._bus.shutdown()
        if self._error is not None:
            return self._error
        if stuck:
            return EmulatorThreadError(
                f"emulator thread on channel {self.channel!r} did not stop within {JOIN_TIMEOUT_S} s"
            )
        return None


class InlineEmulator:
    """The emulated rig in the controller's own thread, on a python-can ``virtual`` bus.

    Same emulator, same bus traffic as :class:`EmbeddedEmulator`, but instead of a thread of
    its own it is *serviced*: :meth:`service` handles every frame waiting on its bus (and the
    watchdogs and heartbeats), and the controller's transport calls it whenever it waits for
    frames (:class:`dad_hil.transport.link.ServicedLink`, built by ``dad_hil.loop.controller.loop_link(service=...)``). Why: in one Python process a second thread competes with the control loop for the
    GIL and, on a small shared VM, for a CPU, so an emulator thread answers a SYNC anywhere
    between 0.1 and 10 ms later and real-time runs stop on missing feedback. Serviced inline it
    answers as soon as the controller waits, so the default ``dad-hil run`` works on any
    machine. The plant still follows the wall clock (physics catches up to the arrival time of
    each frame), and the controller still only sees frames.
    """

    def __init__(self, cfg: Config, channel: str, *, lockstep: bool) -> None:
        self.cfg: Config = cfg
        self.channel: str = channel
        self.lockstep: bool = lockstep
        self._bus: can.BusABC | None = None
        self._emulator: Emulator | None = None
        self._next_poll = 0.0

    def __enter__(self) -> InlineEmulator:
        bus = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        try:
            self._emulator = Emulator(self.cfg, bus, lockstep=self.lockstep)
        except BaseException:
            bus.shutdown()
            raise
        self._bus = bus
        self._emulator.poll(time.perf_counter())  # boot-up STATUS, like the threaded one
        return self

    def __exit__(self, *exc: object) -> None:
        if self._bus is None:
            return
        assert self._emulator is not None
        self.service()
        self._emulator.shutdown(time.perf_counter())
        self._bus.shutdown()
        self._bus = None

    @property
    def emulator(self) -> Emulator:
        """The emulator being serviced."""
        if self._emulator is None:
            raise RuntimeError("InlineEmulator is not entered")
        return self._emulator

    @property
    def stats(self) -> EmulatorStats:
        """The emulator's counters."""
        return self.emulator.stats

    def service(self) -> None:
        """Handle every frame waiting on the emulator's bus, then its periodic housekeeping."""
        emu, bus = self._emulator, self._bus
        if emu is None or bus is None:
            return
        while True:
            msg = bus.recv(0.0)
            if msg is None:
                break
            emu.handle(msg, time.perf_counter())
        now = time.perf_counter()
        if now >= self._next_poll:
            emu.poll(now)
            self._next_poll = now + emu.poll_interval_s
