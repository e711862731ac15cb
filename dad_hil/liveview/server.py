"""The live view's web side: a page on 127.0.0.1 and a Server-Sent Events stream of the run.

:class:`LiveServer` runs in threads of its own, apart from the control loop:

* a pump thread takes the :class:`~dad_hil.liveview.feed.Chunk` s the loop's
  :class:`~dad_hil.liveview.feed.LiveFeed` queued, drops the skipped slots' empty columns,
  decimates to :data:`DISPLAY_RATE_HZ` (the lateness as the maximum of each group: a late cycle
  must not vanish in the decimation) and turns each into one JSON message kept in a short
  history (:data:`HISTORY_MESSAGES`);
* a :class:`http.server.ThreadingHTTPServer` serves the page (``index.html``, ``live.js`` and the
  vendored uPlot, MIT, in ``static/``) and ``/events``: the history, then every new message as it
  comes. A page that closes only ends its own handler thread (the write fails and it returns);
  the loop never notices.

The messages: ``{"type": "data", ...}`` per chunk (the series in SI units as the record has them,
the counters, the drives' states), ``{"type": "end"}`` when the cycles are over and
``{"type": "stop", ...}`` with the shutdown outcome (:meth:`LiveServer.finish`).
"""

from __future__ import annotations

import contextlib
import http.server
import json
import queue
import threading
from collections import deque
from importlib import resources
from typing import Any

import numpy as np

from dad_hil.errors import DadHilError
from dad_hil.liveview.feed import LIVE_NAMES, Chunk, LiveFeed

__all__ = ["DEFAULT_PORT", "DISPLAY_RATE_HZ", "HISTORY_MESSAGES", "LiveServer"]

DEFAULT_PORT = 8765
"""``--live`` without a port."""
DISPLAY_RATE_HZ = 250.0
"""Points per second and series the page gets (the 1 kHz record decimated 4:1)."""
HISTORY_MESSAGES = 150
"""Messages a page that connects late gets first (15 s at ten a second)."""
_STATIC = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/live.js": ("live.js", "text/javascript; charset=utf-8"),
    "/uPlot.iife.min.js": ("uPlot.iife.min.js", "text/javascript; charset=utf-8"),
    "/uPlot.min.css": ("uPlot.min.css", "text/css; charset=utf-8"),
    "/uPlot.LICENSE": ("uPlot.LICENSE", "text/plain; charset=utf-8"),
}


class _Hub:
    """The messages so far (a bounded history) and a condition the stream handlers wait on."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.history: deque[tuple[int, bytes]] = deque(maxlen=HISTORY_MESSAGES)
        self.seq = 0
        self.closed = False

    def publish(self, message: dict[str, Any]) -> None:
        """Add one message (as an SSE event) and wake the streams."""
        event = b"data: " + json.dumps(message, allow_nan=False).encode() + b"\n\n"
        with self.cond:
            self.seq += 1
            self.history.append((self.seq, event))
            self.cond.notify_all()

    def after(self, seq: int, timeout: float) -> tuple[list[tuple[int, bytes]], bool]:
        """(the messages after ``seq``, waiting up to ``timeout`` for one; whether the hub closed)."""
        with self.cond:
            if self.seq <= seq and not self.closed:
                self.cond.wait(timeout)
            return [m for m in self.history if m[0] > seq], self.closed

    def close(self) -> None:
        with self.cond:
            self.closed = True
            self.cond.notify_all()


class LiveServer:
    """The page and the stream of one run (see the module docstring); a context manager.

    ``port`` 0 lets the OS pick a free one (:attr:`port` says which). A port that cannot be
    listened on is one :class:`~dad_hil.errors.DadHilError` line naming it.
    """

    def __init__(self, feed: LiveFeed, drives: list[str], period_s: float, port: int = DEFAULT_PORT) -> None:
        self.feed, self.drives = feed, drives
        self.stride = max(1, round(1.0 / (period_s * DISPLAY_RATE_HZ)))
        self.hub = _Hub()
        self._states = dict.fromkeys(drives, "starting up")
        self._stop = threading.Event()
        self._pump_stop = threading.Event()
        try:
            self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", port), _handler(self.hub))
        except OSError as exc:
            raise DadHilError(
                f"--live {port}: cannot listen on 127.0.0.1:{port}: {exc.strerror or exc}"
            ) from None
        self.httpd.daemon_threads = True  # a page left open never keeps the process alive
        self.port: int = self.httpd.server_address[1]
        self._threads = [
            threading.Thread(
                target=self.httpd.serve_forever, args=(0.1,), name="dad-hil-live-http", daemon=True
            ),
            threading.Thread(target=self._pump, name="dad-hil-live-pump", daemon=True),
        ]

    @property
    def url(self) -> str:
        """The page's address."""
        return f"http://127.0.0.1:{self.port}/"

    def __enter__(self) -> LiveServer:
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def finish(self, stop_reason: str, shutdown: dict[str, str] | None, line: str) -> None:
        """Tell the page how the run ended: the stop reason, each drive's shutdown, the stop line.

        After the run (the loop is over, waiting is fine): the pump stops and what it left in the
        queue is published here, so the page gets the last data, then ``end``, then ``stop``."""
        self._pump_stop.set()
        if self._threads[1].is_alive():
            self._threads[1].join(timeout=2.0)
        self._drain()
        if shutdown is not None:
            self._states.update(shutdown)
        else:
            self._states = dict.fromkeys(self.drives, "shutdown sent (outcome not reported)")
        self.hub.publish({"type": "stop", "stop_reason": stop_reason, "states": self._states, "line": line})

    def close(self) -> None:
        """Stop serving (open pages see the stream end); idempotent."""
        if self._stop.is_set():
            return
        self._stop.set()
        self.hub.close()
        self.httpd.shutdown()
        self.httpd.server_close()
        for t in self._threads:
            if t.is_alive():
                t.join(timeout=2.0)

    # --- the pump thread ----------------------------------------------------------------------

    def _pump(self) -> None:
        while not (self._stop.is_set() or self._pump_stop.is_set()):
            with contextlib.suppress(queue.Empty):
                self.hub.publish(self._message(self.feed.chunks.get(timeout=0.1)))

    def _drain(self) -> None:
        """Publish what the loop queued and the pump has not taken yet (the run is over)."""
        while True:
            try:
                chunk = self.feed.chunks.get_nowait()
            except queue.Empty:
                return
            self.hub.publish(self._message(chunk))

    def _message(self, chunk: Chunk) -> dict[str, Any]:
        """One chunk as a JSON-able message: decimated series, counters, the drives' states."""
        if chunk.final:
            self._states = dict.fromkeys(self.drives, "cycles over: zero and disable")
            return {"type": "end", "cycle": chunk.cycle, "states": self._states}
        cols = chunk.cols[:, ~np.isnan(chunk.cols[0])]  # skipped slots: no cycle ran there
        starts = np.arange(0, cols.shape[1], self.stride)
        series: dict[str, list[float]] = {}
        for i, name in enumerate(LIVE_NAMES):
            row = np.nan_to_num(cols[i], nan=0.0)
            if name == "lateness_s":
                picked = np.maximum.reduceat(row, starts) if len(starts) else row[:0]
            else:
                picked = row[starts]
            series[name] = [round(float(v), 7) for v in picked]
        # The loop runs only while every drive reports ENABLED (leaving it stops the run).
        self._states = {d: f"ENABLED, missed feedback {chunk.missed.get(d, 0)}" for d in self.drives}
        return {
            "type": "data",
            "series": series,
            "cycle": chunk.cycle,
            "skipped": chunk.skipped,
            "overruns": chunk.overruns,
            "missed": chunk.missed,
            "dropped": self.feed.dropped,
            "states": self._states,
        }


def _handler(hub: _Hub) -> type[http.server.BaseHTTPRequestHandler]:
    """The request handler class of one server (bound to its hub)."""

    class Handler(http.server.BaseHTTPRequestHandler):
        """GET the page's files, or ``/events`` (the SSE stream)."""

        def do_GET(self) -> None:
            path = self.path.split("?", 1)[0]
            if path == "/events":
                self._events()
                return
            if path not in _STATIC:
                self.send_error(404, "not found")
                return
            name, kind = _STATIC[path]
            body = resources.files("dad_hil.liveview").joinpath("static", name).read_bytes()
            self.send_response(200)
            self.send_header("Content-Type", kind)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def _events(self) -> None:
            self.send_response(200)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            seq = 0
            # A closed page: the write fails and this thread ends; nothing else notices.
            with contextlib.suppress(BrokenPipeError, ConnectionResetError, TimeoutError):
                while True:
                    messages, closed = hub.after(seq, timeout=1.0)
                    for seq, event in messages:  # noqa: B007 - seq is the last one sent
                        self.wfile.write(event)
                    if not messages:
                        self.wfile.write(b": keep-alive\n\n")  # finds a closed page
                    self.wfile.flush()
                    if closed:
                        return

        def log_message(self, format: str, *args: Any) -> None:
            """Quiet: requests are not the run's output."""

    return Handler
