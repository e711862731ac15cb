"""Compile numba kernels ahead of their first use, in a child process, on a cold kernel cache.

The first command after an install compiles every kernel it touches, one after the other: for
``dad-hil run`` the emulator's physics, then the control law, then the metrics -- seconds each.
numba compiles under one process-wide lock, so a thread would not overlap them, but a second
process can: :func:`start` launches ``python -m dad_hil.compile_ahead MODULE:FUNCTION ...``,
whose warm-up functions compile their kernels into the same disk cache
(:data:`dad_hil.jit.CACHE_DIR`, passed on in ``NUMBA_CACHE_DIR``) while this process compiles
what it needs first. Before it needs the child's kernels it calls :meth:`Ahead.wait`; its own
first call of them then loads them from the cache (milliseconds) instead of compiling.

Nothing changes what is compiled -- the same kernels, signatures and options, only in which
process -- so the results are identical. numba writes its cache files atomically (a temporary
file renamed into place), so the two processes may share the folder, and a child stopped half
way leaves no half-written entry. On a warm cache (every given kernel has a cache index) no
child is started, nor with ``DAD_HIL_NO_COMPILE_AHEAD=1``. If the child fails, this process
simply compiles the kernels itself.
"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
from collections.abc import Callable, Sequence
from typing import Any

from dad_hil import jit

__all__ = ["LAW_WARM_UP", "Ahead", "cached", "start", "start_law"]

LAW_WARM_UP = "dad_hil.control.law:warm_up"
"""The control law's warm-up: what a run compiles ahead (its biggest kernel, needed after the
emulator's physics)."""
OFF = os.environ.get("DAD_HIL_NO_COMPILE_AHEAD", "") not in ("", "0")
"""``DAD_HIL_NO_COMPILE_AHEAD=1``: never start a child (everything compiles in the command's own
process, one kernel after the other, as before; for comparisons and debugging)."""
WAIT_LIMIT_S = 600.0
"""The longest :meth:`Ahead.wait` waits for the child before compiling here instead."""


def cached(kernel: Any) -> bool:
    """Whether numba's disk cache holds an index for ``kernel`` (a jitted dispatcher).

    An index exists once any signature of the kernel was compiled into this cache folder (which
    :mod:`dad_hil.jit` keys by the sources' digest, so a changed source is a new, empty folder).
    Anything that is not a caching dispatcher counts as cached: nothing to compile ahead.
    """
    index = getattr(getattr(getattr(kernel, "_cache", None), "_cache_file", None), "_index_path", None)
    return index is None or os.path.exists(index)


class Ahead:
    """The child compiling ahead (or none: warm cache, no JIT, no cache folder)."""

    def __init__(self, proc: subprocess.Popen[bytes] | None) -> None:
        self._proc = proc
        self.started = proc is not None
        """Whether a child was started (the cache was cold for the given kernels)."""

    def wait(self) -> bool:
        """Wait until the child has finished (at most :data:`WAIT_LIMIT_S`); whether it succeeded.

        After a failure or the time limit this process compiles the kernels at their first call,
        as without a child: slower, never wrong.
        """
        if self._proc is None:
            return False
        try:
            ok = self._proc.wait(timeout=WAIT_LIMIT_S) == 0
        except subprocess.TimeoutExpired:
            ok = False
        self.close()
        return ok

    def join(self, meanwhile: Sequence[Callable[[], None]] = ()) -> None:
        """If a child was started: run the ``meanwhile`` warm-ups here (kernels the child does not
        compile and this process needs later), then :meth:`wait`. Without a child: nothing (the
        kernels load from the cache, or compile, at their first call as always)."""
        if self._proc is not None:
            for warm_up in meanwhile:
                warm_up()
            self.wait()

    def close(self) -> None:
        """Stop the child if it still runs (the command ended early) and reap it."""
        if self._proc is not None:
            if self._proc.poll() is None:
                self._proc.terminate()
            self._proc.wait()
            self._proc = None


def start(warm_ups: Sequence[str], kernels: Sequence[Any]) -> Ahead:
    """Run the ``"module:function"`` ``warm_ups`` in a child process if any of ``kernels`` is not
    :func:`cached`; the caller :meth:`~Ahead.wait`\\ s before its first call of them.

    Says once that kernels are being compiled (:data:`dad_hil.jit.COMPILE_NOTICE`): the child
    itself is silent, and this process may have nothing of its own to compile.
    """
    if OFF or not jit.JIT_ENABLED or jit.CACHE_DIR is None or all(cached(k) for k in kernels):
        return Ahead(None)
    if jit.COMPILE_NOTICE is not None:
        jit.COMPILE_NOTICE.on_start(None)
    env = {**os.environ, "NUMBA_CACHE_DIR": jit.CACHE_DIR}
    # Its own session: a Ctrl-C at the terminal reaches the command, which stops the child.
    proc = subprocess.Popen(
        [sys.executable, "-m", "dad_hil.compile_ahead", *warm_ups],
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    return Ahead(proc)


def start_law() -> Ahead:
    """:func:`start` for the control law (``dad-hil run`` and :func:`dad_hil.loop.run.run_rig`)."""
    from dad_hil.control.law import control_step

    return start([LAW_WARM_UP], [control_step])


def _main(argv: Sequence[str]) -> int:
    """The child: call each ``module:function`` warm-up (its kernels compile into the cache)."""
    if jit.COMPILE_NOTICE is not None:
        jit.COMPILE_NOTICE.said = True  # the parent said it
    for target in argv:
        module, _, function = target.partition(":")
        getattr(importlib.import_module(module), function)()
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
