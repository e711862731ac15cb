"""Helpers for running ``dad-hil emulate`` and ``dad-hil run`` as separate processes on vcan0.

Used by ``test_two_processes.py``. Three pieces:

* :func:`write_rig_config` -- a small, slow test rig (100 Hz, 20 physics substeps per cycle) written
  as a complete YAML file, validated the way ``dad-hil check-config`` validates it.
* :class:`DadHilProcess` / :func:`dad_hil_process` -- one ``dad-hil`` console-script process with its
  stdout and stderr in files (so a chatty process can never block on a full pipe), terminated and
  reaped whatever the test does. :func:`rig_session` starts ``dad-hil emulate`` and a *pre-started*
  ``dad-hil run`` together (see :data:`PRESTART`), so the VM pays for one process start, not two.
* :class:`FrameWatcher` -- a test-side SocketCAN socket that records every frame on vcan0 in a
  background thread, so a test can wait for "the emulator is listening" or "the run is mid-way" by
  what is on the wire instead of by sleeping.

Inside the VM (``DAD_HIL_SOCKETCAN_VM=1``) numba would compile the physics and the law from scratch
in every fresh cache (~2 min), so importing this module sets ``DAD_HIL_NO_JIT=1`` for this process and
every process it starts: the same code as plain Python, identical results, only slower.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import typing
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

IN_VM = os.environ.get("DAD_HIL_SOCKETCAN_VM") == "1"
if IN_VM:
    # Before anything imports dad_hil.jit, which reads it once. See the module docstring.
    os.environ.setdefault("DAD_HIL_NO_JIT", "1")

import can  # noqa: E402  (after the environment switch above, on purpose)
import yaml  # noqa: E402
from can.interfaces.socketcan import SocketcanBus  # noqa: E402

from dad_hil.config import Config, load_config, to_dict  # noqa: E402
from dad_hil.wire.protocol import MessageKind, Protocol  # noqa: E402

CHANNEL = "vcan0"

PROCESS_WAIT_S = 240.0 if IN_VM else 60.0
"""Hang guard for one dad-hil process to start and reach a point (boot STATUS, exit). In the VM a
bare ``dad-hil`` start takes 25-30 s (imports over 9p under software emulation), twice that when
two start at once; reaching this bound means "stuck", never "slow"."""

RIG_OVERRIDES: dict[str, Any] = {
    # 100 Hz and 20 substeps of 0.5 ms (omega*dt = 0.14, within check-config's 0.2): a lockstep
    # cycle in plain Python costs ~1 ms on a host, tens of ms in the VM.
    "control.period_s": 0.01,
    "control.velocity_filter_hz": 10.0,
    "rig.substep_s": 0.0005,
    # Generous: a stall of the VM (steal time, two processes on two vCPUs) must not look like a dead
    # drive. The tests that are about the watchdog set their own.
    "firmware.watchdog_s": 5.0,
    "realtime.stale_feedback_cycles": 50,
    # Lockstep waits max(startup_timeout_s, 1 s) for each cycle's feedback: a hang guard.
    "realtime.startup_timeout_s": 30.0,
}


def run_args(cfg_path: Path, duration: float, *extra: str) -> list[str]:
    """``dad-hil run`` against vcan0 in lockstep, JSON on stdout, ``extra`` arguments after."""
    return [
        "run",
        "--bus",
        CHANNEL,
        "--lockstep",
        "--json",
        "--config",
        str(cfg_path),
        "--duration",
        f"{duration:g}",
        *extra,
    ]


def write_rig_config(path: Path, **overrides: Any) -> Config:
    """Write the test rig (the default config + :data:`RIG_OVERRIDES` + ``overrides``) to ``path``.

    The file is complete (every section), because a dad-hil config file is never merged with the
    default. It is read back with :func:`load_config`, the same validation as ``dad-hil check-config``,
    and that result is returned, so a test compares against exactly what the processes read.
    """
    cfg = load_config().with_changes(**{**RIG_OVERRIDES, **overrides})
    path.write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False), encoding="utf-8")
    return load_config(path)


def dad_hil_argv() -> list[str]:
    """The ``dad-hil`` console script of the interpreter running the tests (``-m dad_hil`` without)."""
    script = Path(sys.executable).with_name("dad-hil")
    if script.is_file():
        return [str(script)]
    return [sys.executable, "-m", "dad_hil"]


def child_env() -> dict[str, str]:
    """Environment for the processes: ours (with DAD_HIL_NO_JIT in the VM), unbuffered output."""
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"  # stderr lines arrive when written, for the failure messages
    return env


PRESTART = """\
import sys
from dad_hil.cli import build_parser, main
build_parser()  # imports every command module: nearly all of a start's 25-30 s in the VM
sys.stdin.readline()  # the test's go: the emulator is listening now
sys.exit(main(sys.argv[1:]))
"""
"""A ``dad-hil`` process started ahead of time: ``python -c PRESTART ARGS`` does the slow imports,
waits for a line on stdin, then runs what the ``dad-hil`` console script runs
(``sys.exit(dad_hil.cli.main(ARGS))``, the entry point named in pyproject.toml). Why: the controller
may only send its ENABLE once the emulator is listening, and two process starts one after the
other cost a minute per test in the VM; with this they start together."""


class DadHilProcess:
    """One ``dad-hil`` process; its stdout and stderr go to ``<workdir>/<name>.stdout|.stderr``.

    ``prestart=True``: started as :data:`PRESTART`; it runs ``dad-hil ARGS`` once :meth:`go` is called.
    """

    def __init__(self, name: str, args: Sequence[str], workdir: Path, *, prestart: bool = False) -> None:
        self.name = name
        self.args = list(args)
        self.stdout_path = workdir / f"{name}.stdout"
        self.stderr_path = workdir / f"{name}.stderr"
        argv = [sys.executable, "-c", PRESTART, *self.args] if prestart else [*dad_hil_argv(), *self.args]
        with self.stdout_path.open("wb") as out, self.stderr_path.open("wb") as err:
            self.proc = subprocess.Popen(
                argv,
                stdin=subprocess.PIPE if prestart else subprocess.DEVNULL,
                stdout=out,
                stderr=err,
                env=child_env(),
            )

    def go(self) -> None:
        """Let a pre-started process run ``dad-hil ARGS`` (it may still be importing: it reads later)."""
        assert self.proc.stdin is not None, f"{self.name} was not pre-started"
        self.proc.stdin.write(b"go\n")
        self.proc.stdin.close()

    @property
    def running(self) -> bool:
        """True while the process has not exited."""
        return self.proc.poll() is None

    def stdout(self) -> str:
        """Everything the process wrote to stdout so far."""
        return self.stdout_path.read_text(encoding="utf-8", errors="replace")

    def stderr(self) -> str:
        """Everything the process wrote to stderr so far."""
        return self.stderr_path.read_text(encoding="utf-8", errors="replace")

    def json(self) -> dict[str, Any]:
        """stdout parsed as the one JSON document ``--json`` prints."""
        data: dict[str, Any] = json.loads(self.stdout())
        return data

    def describe(self) -> str:
        """A few lines for assertion messages: the command, its exit code, the end of its stderr."""
        rc = self.proc.poll()
        tail = "\n    ".join(self.stderr().splitlines()[-15:])
        return f"{self.name}: dad-hil {' '.join(self.args)}\n  exit {rc}; stderr:\n    {tail}"

    def wait(self, timeout: float = PROCESS_WAIT_S) -> int:
        """Wait for the exit (bounded: a hang fails the test with the process's stderr)."""
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"still running after {timeout:.0f} s\n{self.describe()}") from None

    def send_signal(self, sig: signal.Signals) -> None:
        """Send ``sig`` (nothing if it has exited already)."""
        if self.running:
            self.proc.send_signal(sig)

    def stop(self, sig: signal.Signals = signal.SIGTERM, timeout: float = PROCESS_WAIT_S) -> int:
        """Send ``sig`` and wait for the exit code."""
        self.send_signal(sig)
        return self.wait(timeout)

    def reap(self) -> None:
        """Teardown: SIGTERM, then SIGKILL if it does not go; never raises."""
        if self.running:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=30)


@contextlib.contextmanager
def dad_hil_process(
    name: str, args: Sequence[str], workdir: Path, *, prestart: bool = False
) -> Iterator[DadHilProcess]:
    """Start ``dad-hil ARGS``; whatever happens in the block, the process is gone afterwards."""
    proc = DadHilProcess(name, args, workdir, prestart=prestart)
    try:
        yield proc
    finally:
        proc.reap()


class LinkControl(typing.Protocol):
    """What the tests use of the ``vcan_link`` fixture (``conftest.VcanLink``)."""

    def down(self) -> None: ...
    def up(self) -> None: ...
    def set_txqueuelen(self, length: int) -> None: ...
    def set_qdisc(self, *spec: str) -> None: ...
    def restore(self) -> None: ...


Predicate = Callable[[list[can.Message]], bool]


class FrameWatcher:
    """Records every frame on vcan0 from its own socket, in a thread; tests wait on the record.

    ``recv`` errors (``ip link set vcan0 down`` leaves one ENETDOWN on every socket) are kept in
    :attr:`errors` and the watcher goes on, like a robust reader must. The receive buffer is made
    large so that nothing is dropped while the test thread is busy elsewhere.
    """

    def __init__(self, channel: str = CHANNEL) -> None:
        self.bus = SocketcanBus(channel=channel, receive_own_messages=False)
        self.bus.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.frames: list[can.Message] = []
        self.errors: list[can.CanOperationError] = []
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="frame-watcher", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=0.2)
            except can.CanOperationError as exc:
                with self._cond:
                    self.errors.append(exc)
                    self._cond.notify_all()
                continue
            except (OSError, ValueError):  # the socket was closed by close()
                return
            if msg is not None:
                with self._cond:
                    self.frames.append(msg)
                    self._cond.notify_all()

    def snapshot(self) -> list[can.Message]:
        """A copy of the frames recorded so far, in wire order."""
        with self._cond:
            return list(self.frames)

    def wait_for(
        self,
        done: Predicate,
        what: str,
        timeout: float,
        alive: Sequence[DadHilProcess] = (),
    ) -> list[can.Message]:
        """Wait until ``done(frames)``; fail naming ``what`` after ``timeout`` s, or as soon as one
        of the ``alive`` processes exits (with its stderr). Returns the frames at that moment."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                if done(self.frames):
                    return list(self.frames)
                for proc in alive:
                    if not proc.running:
                        raise AssertionError(
                            f"{proc.name} exited while waiting for {what}\n{proc.describe()}"
                        )
                left = deadline - time.monotonic()
                if left <= 0:
                    details = "\n".join(p.describe() for p in alive)
                    raise AssertionError(
                        f"no {what} within {timeout:.0f} s ({len(self.frames)} frames seen)\n{details}"
                    )
                # Woken by every frame; the timeout also re-checks the processes.
                self._cond.wait(timeout=min(left, 0.5))

    def close(self) -> None:
        """Stop the thread and close the socket."""
        self._stop.set()
        self._thread.join(timeout=5)
        self.bus.shutdown()


@contextlib.contextmanager
def frame_watcher() -> Iterator[FrameWatcher]:
    """A :class:`FrameWatcher` for the block."""
    watcher = FrameWatcher()
    try:
        yield watcher
    finally:
        watcher.close()


# --- predicates on the recorded frames ---------------------------------------------------------


def count_kind(proto: Protocol, frames: Sequence[can.Message], kind: MessageKind) -> int:
    """How many well-formed-looking frames of ``kind`` (any node) are in ``frames``."""
    n = 0
    for msg in frames:
        owner = proto.kind_of(msg.arbitration_id)
        if owner is not None and owner[0] == kind and not msg.is_extended_id:
            n += 1
    return n


def boot_status_seen(proto: Protocol) -> Predicate:
    """Predicate: a STATUS from every drive (the emulator sends one per drive when it starts)."""
    wanted = {proto.frame_id(MessageKind.STATUS, n) for n in proto.node_ids}

    def done(frames: list[can.Message]) -> bool:
        return wanted <= {m.arbitration_id for m in frames if not m.is_extended_id}

    return done


def setpoints_seen(proto: Protocol, count: int) -> Predicate:
    """Predicate: at least ``count`` SETPOINT frames on the wire (the run is under way)."""
    return lambda frames: count_kind(proto, frames, MessageKind.SETPOINT) >= count


def emulate_args(cfg_path: Path) -> list[str]:
    """``dad-hil emulate`` on vcan0 in lockstep, counters as JSON on stdout at the end."""
    return ["emulate", "--bus", CHANNEL, "--lockstep", "--json", "--config", str(cfg_path)]


@contextlib.contextmanager
def rig_session(
    cfg_path: Path, workdir: Path, watcher: FrameWatcher, proto: Protocol, controller_args: Sequence[str]
) -> Iterator[tuple[DadHilProcess, DadHilProcess]]:
    """``dad-hil emulate`` and ``dad-hil`` with ``controller_args`` (see :func:`run_args`), the run started once the emulator listens.

    Both processes start at once, the controller pre-started (:data:`PRESTART`). "Listening" is the
    emulator's boot STATUS on the wire: it opened and bound its socket before sending it, so the
    controller's ENABLE, sent after the go, reaches it. Yields (emulator, controller).
    """
    with (
        dad_hil_process("emulator", emulate_args(cfg_path), workdir) as emu,
        dad_hil_process("controller", controller_args, workdir, prestart=True) as ctl,
    ):
        watcher.wait_for(boot_status_seen(proto), "boot STATUS from the emulator", PROCESS_WAIT_S, [emu, ctl])
        ctl.go()
        yield emu, ctl
