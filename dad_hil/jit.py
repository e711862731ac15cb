"""One place that decides how hot numeric kernels are compiled.

The physics substeps, the control law, the log readers and decoders and the metrics kernels are
written as plain scalar Python and compiled with numba's ``njit`` (cached on disk), which is what
lets the offline simulator run hundreds of times faster than real time, keeps one control cycle
in the microsecond range and reads logs at millions of frames a second. Every kernel of
``dad_hil`` and ``firmware_model`` is decorated with :func:`njit` from here, never with numba's
own, so one switch covers them all: the environment variable ``DAD_HIL_NO_JIT=1`` (or lacking
numba) runs the same code as plain Python -- identical results, only slower, useful for debugging
and coverage -- and then numba is not even imported. The switch is read once, at import.
"""

from __future__ import annotations

import functools
import hashlib
import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

__all__ = ["CACHE_DIR", "COMPILE_NOTICE", "JIT_ENABLED", "njit"]

F = TypeVar("F", bound=Callable[..., Any])

JIT_ENABLED = os.environ.get("DAD_HIL_NO_JIT", "") in ("", "0")
"""Whether :func:`njit` compiles (numba available and ``DAD_HIL_NO_JIT`` unset or ``0``)."""


_ROOT = Path(__file__).resolve().parent.parent
_PACKAGES = ("dad_hil", "firmware_model")


@functools.cache
def _source_digest() -> str:
    """Hash of every source file of both packages.

    numba's on-disk cache only notices changes to the file that defines a jitted function,
    not to the jitted functions it calls from other modules (the simulator loop calls the law
    and the physics), so a stale cache could silently run old code. Keying the cache folder
    by this digest makes any source change recompile everything.
    """
    h = hashlib.sha1()
    for pkg in _PACKAGES:
        for path in sorted((_ROOT / pkg).rglob("*.py")):
            h.update(path.name.encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


def _writable(folder: str) -> bool:
    """Whether ``folder`` exists or can be made, and a file can be created in it.

    A test write, not ``os.access``: a read-only mount, a path below a regular file or a
    ``ProtectHome=`` unit all fail here, whatever the permission bits say (and for root too).
    """
    try:
        os.makedirs(folder, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder):
            pass
    except OSError:
        return False
    return True


def _cache_candidates() -> list[str]:
    """Where the compiled kernels may be cached, first choice first.

    The user's cache folder (``$XDG_CACHE_HOME`` or ``~/.cache``), then the temporary folder
    (per user, so two users of one machine do not share compiled code). numba itself would also
    try the package folder, but only without ``NUMBA_CACHE_DIR``, which we always set.
    """
    digest = f"numba-{_source_digest()}"
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    user = getattr(os, "getuid", lambda: 0)()
    return [
        os.path.join(base, "dad-hil", digest),
        os.path.join(tempfile.gettempdir(), f"dad-hil-{user}", digest),
    ]


def _choose_cache_dir() -> str | None:
    """The first writable cache folder, or ``None`` (then kernels compile in every process).

    A ``NUMBA_CACHE_DIR`` the user set is kept as it is when writable. Without any writable
    folder numba would fail every command with "cannot cache function ...: no locator
    available" (a read-only home and package folder); compiling without a cache is slower to
    start but correct, and one warning says why.
    """
    chosen = os.environ.get("NUMBA_CACHE_DIR")
    candidates = [chosen] if chosen else []
    for folder in [*candidates, *_cache_candidates()]:
        if _writable(folder):
            return folder
    tried = ", ".join([*candidates, *_cache_candidates()])
    print(
        f"dad-hil: warning: no writable folder for the compiled-kernel cache (tried {tried}); "
        "compiling without a cache (set NUMBA_CACHE_DIR to a writable folder to keep it)",
        file=sys.stderr,
    )
    return None


def _cache_by_package_path() -> None:
    """Key our kernels' cache entries by what they are, not by where the package is installed.

    numba files a kernel under a hash of its source folder's absolute path and stamps the entry
    with its source file (numba 0.60: modification time and size; later: a content hash), so a
    reinstall of the same version -- a new virtual environment, another prefix, fresh file times
    -- compiled everything again into the same :data:`CACHE_DIR`. For a file of our packages this
    locator takes the folder relative to the packages' root (``dad_hil/control``) and as stamp the
    digest of all our sources (:func:`_source_digest`, which also names the cache folder): every
    entry is fresh exactly while no source changed. The CPU and numba's version stay in numba's
    key, so another machine or numba release still compiles anew. Anything else, and a numba
    without these (private) hooks, keeps numba's own locators.
    """
    from numba.core import caching

    impl = getattr(caching, "CacheImpl", None) or getattr(caching, "_CacheImpl", None)
    base = getattr(caching, "UserProvidedCacheLocator", None) or getattr(
        caching, "_UserProvidedCacheLocator", None
    )
    if impl is None or base is None or not isinstance(getattr(impl, "_locator_classes", None), list):
        return

    class _PackageLocator(base):  # type: ignore[misc,valid-type]
        """numba's locator for ``NUMBA_CACHE_DIR``, keyed by package path and source digest."""

        def __init__(self, py_func: Any, py_file: str) -> None:
            super().__init__(py_func, py_file)
            folder = Path(py_file).resolve().parent.relative_to(_ROOT)
            self._cache_path = os.path.join(_numba_config.CACHE_DIR, *folder.parts)  # type: ignore[attr-defined]

        def get_source_stamp(self) -> str:
            return _source_digest()

        @classmethod
        def from_function(cls, py_func: Any, py_file: str) -> Any:
            path = Path(py_file).resolve()
            if not any(path.is_relative_to(_ROOT / pkg) for pkg in _PACKAGES):
                return None
            return super().from_function(py_func, py_file)

    impl._locator_classes.insert(0, _PackageLocator)


CACHE_DIR: str | None = None
"""The folder numba caches compiled kernels in, or ``None`` when none is writable."""
COMPILE_NOTICE: Any = None
"""The listener that prints the one first-compile line (``None`` without numba); its ``said``
is true once it printed, or once a host (the test suite, which checks stderr exactly in-process)
set it so."""

if JIT_ENABLED:
    CACHE_DIR = _choose_cache_dir()
    if CACHE_DIR is not None:
        os.environ["NUMBA_CACHE_DIR"] = CACHE_DIR
    try:
        import numba as _numba
        import numba.core.config as _numba_config
    except ImportError:  # pragma: no cover - numba is a declared dependency
        JIT_ENABLED = False
    else:
        if CACHE_DIR is not None:
            # numba may have been imported (and read its environment) before us.
            _numba_config.CACHE_DIR = CACHE_DIR  # type: ignore[attr-defined]
        _cache_by_package_path()
        from numba.core import event as _numba_event

        class _FirstCompileNotice(_numba_event.Listener):
            """One line on stderr at the first kernel numba compiles in this process.

            numba raises "numba:compile" only on a cache miss (a kernel loaded from the cache
            raises none), so a warm start prints nothing and the first run after an install or
            a source change says why it is slow, once, before the seconds of compiling.
            """

            said = False

            def on_start(self, event: Any) -> None:
                if not self.said:
                    self.said = True
                    where = f"first run only; cached in {CACHE_DIR}" if CACHE_DIR else "no cache: every run"
                    print(f"dad-hil: compiling numeric kernels ({where})...", file=sys.stderr, flush=True)

            def on_end(self, event: Any) -> None:
                pass

        COMPILE_NOTICE = _FirstCompileNotice()
        _numba_event.register("numba:compile", COMPILE_NOTICE)


def njit(*, cache: bool = True, inline: bool = False, refcount: bool = True) -> Callable[[F], F]:
    """Decorator: ``numba.njit(cache=..., nogil=True)`` when :data:`JIT_ENABLED`, else identity.

    ``nogil`` always: a running kernel never holds up the other Python threads (the embedded
    emulator's thread integrates the physics while the control thread runs).

    ``inline=True`` (numba's ``inline="always"``) splices the function into every jitted caller: for
    the small per-state steps of a parser, called once or more per frame.

    ``refcount=False`` compiles without numba's reference counting (its ``_nrt=False``): for a kernel
    that only reads and writes arrays it is given and allocates none (numba refuses to compile one
    that allocates, so this cannot go wrong silently). Why: numba counts a reference each time an
    array is handed to a step or read from a tuple of arrays, and cannot prune those counts across
    a parser's branches -- the log parsers split into their states ran 2.5x slower with them.
    """

    def wrap(fn: F) -> F:
        if not JIT_ENABLED:
            return fn
        options: dict[str, Any] = {"cache": cache and CACHE_DIR is not None, "nogil": True}
        if inline:
            options["inline"] = "always"
        if not refcount:
            options["_nrt"] = False
        compiled: Any = _numba.njit(**options)(fn)
        return compiled

    return wrap
