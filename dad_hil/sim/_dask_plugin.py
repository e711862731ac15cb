"""The Dask worker plugin that warms the numba kernels up once per worker (docs/design.md §8).

A module of its own because it imports ``distributed`` at the top (Dask insists that a plugin
inherit from its ``WorkerPlugin``): :mod:`dad_hil.sim.cluster` imports it only when a cluster is
used, so a plain install without the ``sweep`` extra never needs Dask.
"""

from __future__ import annotations

import asyncio
from typing import Any

from distributed import WorkerPlugin

__all__ = ["WarmUp"]


class WarmUp(WorkerPlugin):
    """:func:`dad_hil.sim.cluster.warm_up` once per worker, when it joins (the new workers of an
    adaptive cluster too), in a thread so that the worker's event loop keeps answering the
    scheduler while numba compiles or loads its cache."""

    name = "dad-hil-warm-up"

    async def setup(self, worker: Any) -> None:
        """Run the warm-up on the worker (called by Dask)."""
        from dad_hil.sim.cluster import warm_up

        await asyncio.get_running_loop().run_in_executor(None, warm_up)
