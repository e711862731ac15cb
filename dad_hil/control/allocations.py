"""The torque allocations dad-hil knows, by one name each: what the CLI, the JSON and the figures use.

The values are the config strings (``control.allocation``), so ``Allocation(cfg.control.allocation)``
works and an ``Allocation`` compares equal to its string. The allocation laws themselves live in
:mod:`dad_hil.control.law`; this module only names them (and imports nothing heavy, so the CLI can
list the choices without compiling anything).
"""

from __future__ import annotations

import enum
from collections.abc import Iterable

from dad_hil.errors import UsageError

__all__ = ["ALLOCATIONS", "Allocation", "parse_allocations", "resolve_allocation"]


class Allocation(enum.StrEnum):
    """One torque allocation; the value is the config string."""

    SINGLE = "single"
    """One motor drives, the other is disengaged."""
    DAD_CONSTANT = "dad-constant"
    """Drive / anti-drive, the two motors always opposed by the preload τ_g."""
    DAD_FADING = "dad-fading"
    """Drive / anti-drive with a preload that fades as the demand grows (both push the same way)."""

    @property
    def label(self) -> str:
        """Human name for legends and tables."""
        return _LABELS[self]

    @property
    def short(self) -> str:
        """A short column header (at most 11 characters)."""
        return _SHORT[self]

    @property
    def is_dad(self) -> bool:
        """Whether both motors are engaged (needs a preload > 0)."""
        return self is not Allocation.SINGLE


_LABELS = {
    Allocation.SINGLE: "single drive",
    Allocation.DAD_CONSTANT: "D-AD (constant preload)",
    Allocation.DAD_FADING: "D-AD (fading preload)",
}
_SHORT = {
    Allocation.SINGLE: "single",
    Allocation.DAD_CONSTANT: "D-AD const",
    Allocation.DAD_FADING: "D-AD fading",
}

ALLOCATIONS: tuple[Allocation, ...] = tuple(Allocation)
"""Every allocation, in the order tables and figures show them."""


def resolve_allocation(override: str | None, configured: str) -> Allocation:
    """The allocation a run uses: ``override`` when given, else ``configured`` (the config's).

    Either may be an :class:`Allocation` or its name. Raises
    :class:`~dad_hil.errors.UsageError` (a ``ValueError``) naming an unknown name and the choices.
    """
    name = override or configured
    try:
        return Allocation(name)
    except ValueError:
        raise UsageError(f"unknown allocation {name!r} ({' | '.join(ALLOCATIONS)})") from None


def parse_allocations(items: Iterable[str]) -> tuple[Allocation, ...]:
    """Names, each possibly comma-separated (``["single,dad-fading"]``) → allocations in canonical order.

    Raises :class:`~dad_hil.errors.UsageError` (a ``ValueError``) naming the first unknown name.
    """
    chosen: set[Allocation] = set()
    for item in items:
        for name in item.split(","):
            name = name.strip()
            if not name:
                continue
            try:
                chosen.add(Allocation(name))
            except ValueError:
                raise UsageError(
                    f"--allocation: unknown allocation {name!r} (choose from {', '.join(ALLOCATIONS)})"
                ) from None
    return tuple(a for a in ALLOCATIONS if a in chosen)
