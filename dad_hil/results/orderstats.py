"""Exact order statistics (median, percentiles) of data too long to hold in memory.

The metrics' median step and a log's timing percentiles are order statistics of arrays as long
as the run (86 M values for a 24 h log at 1 kHz). A sort needs them all in memory; a histogram
is only exact for values it assumes. Here the k-th smallest value is found by **radix
selection** on order-preserving 64-bit integer keys of the floats: four passes over the data,
each counting one 16-bit digit of the keys that match the digits already fixed (65 536
counters). That pins the k-th value exactly, whatever the values, in bounded memory; the data
are given as a function returning a fresh iterator of blocks, so they can be recomputed block by
block (from a memmap) on each pass. :func:`percentile` then combines the two neighbouring order
statistics with numpy's own ``linear`` formula, so the result is ``np.percentile``'s.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import Final

import numpy as np
import numpy.typing as npt

from dad_hil.jit import njit

__all__ = ["percentile", "select"]

Array = npt.NDArray[np.float64]
Blocks = Callable[[], Iterable[Array]]
"""A function returning the data, block by block, in the same order each time it is called."""

_DIGIT_BITS: Final = 16
_DIGITS: Final = 4
_WIDTH: Final = 1 << _DIGIT_BITS
_SIGN_BIT: Final = np.uint64(1 << 63)


def _value(key: int) -> float:
    k = np.uint64(key)
    u = k & ~_SIGN_BIT if (k & _SIGN_BIT) != 0 else ~k
    return float(np.array([u], dtype=np.uint64).view(np.float64)[0])


@njit(cache=True)
def _count_digits(
    bits: npt.NDArray[np.uint64],
    shift: int,
    first: bool,
    prefixes: npt.NDArray[np.uint64],
    counts: npt.NDArray[np.int64],
) -> None:
    """Add to ``counts[i]`` the digit at ``shift`` of each key whose higher digits are ``prefixes[i]``.

    ``bits`` are the floats' bit patterns; the order-preserving key is made on the fly (one fused
    loop instead of numpy temporaries). ``first``: the top digit, no prefix to match.
    """
    sign = np.uint64(1) << np.uint64(63)
    mask = np.uint64(_WIDTH - 1)
    lo = np.uint64(shift)
    hi = np.uint64(shift + _DIGIT_BITS)
    for v in bits:
        key = ~v if (v & sign) != np.uint64(0) else v | sign
        d = (key >> lo) & mask
        if first:
            for i in range(len(prefixes)):
                counts[i, d] += 1
        else:
            high = key >> hi
            for i in range(len(prefixes)):
                if high == prefixes[i]:
                    counts[i, d] += 1


def select(blocks: Blocks, ranks: Sequence[int]) -> list[float]:
    """The values of 0-based ``ranks`` in the sorted data (NaN-free; every rank < the count)."""
    prefixes = np.zeros(len(ranks), np.uint64)
    remaining = list(ranks)
    for digit in range(_DIGITS):
        shift = _DIGIT_BITS * (_DIGITS - 1 - digit)
        counts = np.zeros((len(ranks), _WIDTH), np.int64)
        for block in blocks():
            bits = np.ascontiguousarray(block, dtype=np.float64).view(np.uint64)
            _count_digits(bits, shift, digit == 0, prefixes, counts)
        for i in range(len(ranks)):
            cum = np.cumsum(counts[i])
            d = int(np.searchsorted(cum, remaining[i], side="right"))
            remaining[i] -= int(cum[d - 1]) if d > 0 else 0
            prefixes[i] = (int(prefixes[i]) << _DIGIT_BITS) | d
    return [_value(int(p)) for p in prefixes]


def percentile(blocks: Blocks, n: int, qs: Sequence[float]) -> list[float]:
    """``np.percentile(data, q)`` (method ``linear``) for each q of ``qs`` over ``n`` NaN-free values."""
    if n <= 0:
        raise ValueError("percentile of no values")
    plan = []
    for q in qs:
        virtual = (n - 1) * (np.float64(q) / 100.0)
        lo = int(np.floor(virtual))
        if virtual >= n - 1:
            lo = hi = n - 1
        else:
            hi = lo + 1
        plan.append((lo, hi, float(virtual - lo)))
    ranks = sorted({r for lo, hi, _ in plan for r in (lo, hi)})
    value = dict(zip(ranks, select(blocks, ranks), strict=True))
    out = []
    for lo, hi, gamma in plan:
        a, b = np.float64(value[lo]), np.float64(value[hi])
        diff = b - a  # numpy's _lerp: from the nearer end
        out.append(float(b - diff * (1.0 - gamma) if gamma >= 0.5 else a + diff * gamma))
    return out
