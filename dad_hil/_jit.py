"""One place that decides how hot numeric kernels are compiled.

The physics substeps and the control law are written as plain scalar Python and compiled with
numba's ``njit`` (cached on disk), which is what lets the offline simulator run hundreds of
times faster than real time and keeps one control cycle in the microsecond range. Setting the
environment variable ``DAD_HIL_NO_JIT=1`` (or lacking numba) runs the same code as plain
Python: identical results, only slower -- useful for debugging and coverage.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

JIT_ENABLED = os.environ.get("DAD_HIL_NO_JIT", "") in ("", "0")

if JIT_ENABLED:
    try:
        import numba as _numba
    except ImportError:  # pragma: no cover - numba is a declared dependency
        JIT_ENABLED = False


def njit(*, cache: bool = True) -> Callable[[F], F]:
    """Decorator: ``numba.njit(cache=..., nogil=True)`` when available, else identity."""

    def wrap(fn: F) -> F:
        if not JIT_ENABLED:
            return fn
        return _numba.njit(cache=cache, nogil=True)(fn)  # type: ignore[no-any-return]

    return wrap
