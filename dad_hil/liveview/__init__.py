"""The live view of a run (``dad-hil run --live [PORT]``): a page on 127.0.0.1 with the run's plots.

:class:`~dad_hil.liveview.feed.LiveFeed` is the loop's observer (a bounded queue, never
blocking); :class:`~dad_hil.liveview.server.LiveServer` serves the page and streams the run to
it from threads of its own. The page's plots are uPlot (vendored in ``static/`` with its MIT
licence, shipped as package data).
"""

from dad_hil.liveview.feed import LiveFeed
from dad_hil.liveview.server import DEFAULT_PORT, LiveServer

__all__ = ["DEFAULT_PORT", "LiveFeed", "LiveServer"]
