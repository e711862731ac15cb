"""Replaying a recorded CAN log onto a bus with its original timing (``dad-hil replay --bus``).

:func:`replay_log` re-sends the frames of a log (any python-can format, by suffix) on a python-can
bus -- to feed the emulator or a real drive with a recorded run. Pacing uses absolute deadlines:
frame i is due at ``start + (ts_i − ts_0) / speed`` (timestamps made monotonic, since a log may
hold a few out of order), reached by sleeping until shortly before it and spinning the rest
(:meth:`dad_hil.transport.link.Link.wait_until`), so delays never accumulate the way a chain of sleeps
does; frames go out through the same :class:`~dad_hil.transport.link.Link` as the controller's, with
replay's own retry values (:data:`SEND_POLICY`). The drift -- actual send time minus
scheduled -- is kept in a 1 µs histogram (bounded memory for any log) and reported as
p50/p99/max. Error frames are bus events, not data: they are counted and never re-sent.

The other use of a recorded log, through the control law instead of onto a bus, is
:mod:`dad_hil.logs.controller_check`.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, Final

import can
import numpy as np
from numpy.typing import NDArray

from dad_hil.errors import DadHilError
from dad_hil.logs.frames import FrameChunk, LogFormatError, estimate_frames, read_chunks
from dad_hil.transport.link import DEFAULT_SPIN_S, Link, SendPolicy

__all__ = ["IdFilter", "ReplayResult", "replay_log"]

SPIN_S: Final = DEFAULT_SPIN_S
"""Sleep until this long before a deadline, then spin (docs/design.md §5)."""
MAX_SLEEP_S: Final = 0.1
"""Longest single sleep, so that a stop request is seen promptly during long gaps in a log."""
START_DELAY_S: Final = 0.005
"""The first frame is due this long after the replay starts (time to enter the loop)."""
SEND_RETRIES: Final = 3
"""Attempts per frame before it counts as a send failure (SocketCAN ENOBUFS is transient)."""
RETRY_PAUSE_S: Final = 0.0005
SEND_POLICY: Final = SendPolicy(attempts=SEND_RETRIES, pause_s=RETRY_PAUSE_S, link_gone_raises=False)
"""Replay's sends: a frame refused (``CanOperationError``) :data:`SEND_RETRIES` times is counted in
``tx_failures`` and the replay goes on (a link that is down is counted the same way, frame by
frame); python-can's own send timeout."""
REPLAY_CHUNK_FRAMES: Final = 4096
"""Frames read at a time: memory stays bounded, and reading the next chunk (a few ms) is the only
pause in the pacing."""
PROGRESS_EVERY: Final = 1024
"""Frames between progress updates and stop checks."""

_DRIFT_BIN_S: Final = 1e-6
_DRIFT_BINS: Final = 1_000_000
"""Histogram range of the drift: 1 µs bins up to 1 s; later frames land in the last bin (max kept exactly)."""
_EXT_ID_MASK: Final = 0x1FFFFFFF
"""All 29 bits of an extended id: a bare ``--filter`` id must match exactly."""


# --- id filter ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class IdFilter:
    """Which arbitration ids to replay: ``(id & mask) == (rule_id & mask)`` for any rule."""

    rules: tuple[tuple[int, int], ...]

    @classmethod
    def parse(cls, text: str) -> IdFilter:
        """Parse ``--filter``: comma-separated ids, each ``ID`` or ``ID/MASK`` (``ID:MASK`` too).

        Numbers are Python literals: ``0x181`` is hex, ``385`` decimal. A bare id matches exactly.
        """
        rules = []
        for item in text.split(","):
            item = item.strip()
            if not item:
                continue
            head, sep, tail = item.replace(":", "/").partition("/")
            try:
                fid = int(head, 0)
                mask = int(tail, 0) if sep else _EXT_ID_MASK
            except ValueError:
                raise DadHilError(
                    f"--filter: {item!r} is not an id (hex 0x181 or decimal 385, optionally /MASK)"
                ) from None
            if not 0 <= fid <= _EXT_ID_MASK or not 0 <= mask <= _EXT_ID_MASK:
                raise DadHilError(f"--filter: {item!r} is outside the 29-bit id range")
            rules.append((fid, mask))
        if not rules:
            raise DadHilError("--filter: no ids given (e.g. --filter 0x080,0x181/0x7F0)")
        return cls(tuple(rules))

    def matches(self, ids: NDArray[np.uint32]) -> NDArray[np.bool_]:
        """Which of ``ids`` pass the filter."""
        ok = np.zeros(len(ids), np.bool_)
        for fid, mask in self.rules:
            m = np.uint32(mask)
            ok |= (ids & m) == np.uint32(fid & mask)
        return ok


# --- paced replay ----------------------------------------------------------------------------------


class _Drift:
    """Histogram of send drift (bounded memory); exact maximum."""

    def __init__(self) -> None:
        self.hist = np.zeros(_DRIFT_BINS, np.int64)
        self.n = 0
        self.max = -math.inf

    def add(self, d: float) -> None:
        self.n += 1
        self.max = max(self.max, d)
        self.hist[min(_DRIFT_BINS - 1, max(0, int(d / _DRIFT_BIN_S)))] += 1

    def percentiles(self) -> dict[str, float | None]:
        if self.n == 0:
            return {"p50": None, "p99": None, "max": None}
        cum = np.cumsum(self.hist)

        def pct(p: float) -> float:
            i = int(np.searchsorted(cum, math.ceil(p / 100.0 * self.n)))
            # bin centre, but never beyond the exact maximum
            return min((i + 0.5) * _DRIFT_BIN_S, self.max)

        return {"p50": pct(50), "p99": pct(99), "max": self.max}


@dataclass
class ReplayResult:
    """What a replay did (JSON-able through :meth:`as_dict`)."""

    path: str
    frames_sent: int = 0
    frames_filtered: int = 0
    error_frames_skipped: int = 0
    tx_failures: int = 0
    passes: int = 0
    """Complete passes over the log (``--loop`` repeats it)."""
    log_span_s: float = 0.0
    """Time from the first to the last replayed frame in the log (one pass)."""
    wall_s: float = 0.0
    paced: bool = True
    speed: float = 1.0
    drift_s: dict[str, float | None] | None = None
    """Actual minus scheduled send time p50/p99/max (None without pacing)."""
    stopped: bool = False
    error: str | None = None

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["rate_frames_per_s"] = self.frames_sent / self.wall_s if self.wall_s > 0 else None
        return d


class _Frames:
    """The selected rows of a chunk, turned into messages one at a time (just before each is due).

    Building them all up front would delay the first frames of every chunk by the whole chunk's
    construction time; one message costs a few µs, well inside a frame gap.
    """

    def __init__(self, chunk: FrameChunk, rows: NDArray[np.int64]) -> None:
        self.ids = chunk.arbitration_id[rows].tolist()
        self.flags = np.stack(
            [chunk.is_extended[rows], chunk.is_remote[rows], chunk.is_fd[rows], chunk.bitrate_switch[rows],
             chunk.error_state_indicator[rows]],
            axis=1,
        ).tolist()  # fmt: skip
        self.dlc = chunk.dlc[rows].tolist()
        self.length = chunk.length[rows].tolist()
        self.data = chunk.data[rows]

    def __len__(self) -> int:
        return len(self.ids)

    def message(self, i: int) -> can.Message:
        """Row ``i`` as a message with no channel (the bus it is sent on decides)."""
        ext, rem, fd, brs, esi = self.flags[i]
        return can.Message(
            arbitration_id=self.ids[i],
            is_extended_id=ext,
            is_remote_frame=rem,
            is_fd=fd,
            bitrate_switch=brs,
            error_state_indicator=esi,
            dlc=self.dlc[i],
            data=self.data[i, : self.length[i]].tobytes(),
            check=False,
        )


def replay_log(
    path: str | os.PathLike[str],
    bus: can.BusABC,
    *,
    speed: float = 1.0,
    paced: bool = True,
    loop: bool = False,
    id_filter: IdFilter | None = None,
    should_stop: Callable[[], bool] = lambda: False,
    progress: Callable[[float], None] | None = None,
    clock: Callable[[], float] = time.perf_counter,
) -> ReplayResult:
    """Send the frames of a log on ``bus`` with their original timing (scaled by ``speed``).

    ``paced=False`` sends as fast as the bus takes them. ``loop`` repeats the log until
    ``should_stop()``; each pass starts one mean frame interval after the previous one ended.
    A damaged log is replayed up to the damage; the result's ``error`` then says where it is.
    """
    p = os.fspath(path)
    if not speed > 0 or not math.isfinite(speed):
        raise DadHilError(f"--speed must be a positive number, got {speed}")
    res = ReplayResult(p, paced=paced, speed=speed)
    link = Link(bus, policy=SEND_POLICY, clock=clock, spin_s=SPIN_S)
    drift = _Drift()
    estimate = estimate_frames(p) if progress is not None else 1
    t_start: float | None = None  # set when the first frame is ready, so opening the log costs no drift
    t_begin = clock()
    offset = 0.0  # schedule time of the current pass's first frame, relative to t_start
    while True:
        t_first: float | None = None
        t_mono = -math.inf
        span = 0.0
        sent_before = res.frames_sent
        try:
            for chunk in read_chunks(p, REPLAY_CHUNK_FRAMES):
                keep = ~chunk.is_error
                res.error_frames_skipped += int(np.count_nonzero(chunk.is_error))
                if id_filter is not None:
                    passed = id_filter.matches(chunk.arbitration_id)
                    res.frames_filtered += int(np.count_nonzero(keep & ~passed))
                    keep &= passed
                rows = np.flatnonzero(keep)
                if len(rows) == 0:
                    continue
                # A log may hold frames slightly out of order; never schedule one earlier than the last.
                ts = np.maximum.accumulate(np.concatenate(([t_mono], chunk.timestamp[rows])))[1:]
                t_mono = float(ts[-1])
                if t_first is None:
                    t_first = float(ts[0])
                if t_start is None:
                    t_start = clock() + START_DELAY_S
                due = t_start + offset + (ts - t_first) / speed
                span = (t_mono - t_first) / speed
                if not _send_all(link, _Frames(chunk, rows), due, paced, res, drift, should_stop):
                    res.stopped = True
                    break
                if progress is not None:
                    progress(min(0.99, (res.frames_sent - sent_before) / estimate))
        except LogFormatError as exc:
            res.error = str(exc)
        if res.passes == 0:
            res.log_span_s = span * speed
        if res.error is None and not res.stopped:
            res.passes += 1
        n_pass = res.frames_sent - sent_before
        if not loop or res.stopped or res.error is not None or n_pass == 0 or should_stop():
            res.stopped = res.stopped or (loop and should_stop())
            break
        offset += span + (span / (n_pass - 1) if n_pass > 1 else 0.0)
    res.wall_s = max(0.0, clock() - (t_start if t_start is not None else t_begin))
    res.drift_s = drift.percentiles() if paced else None
    if progress is not None:
        progress(1.0)
    return res


def _send_all(
    link: Link,
    frames: _Frames,
    due: NDArray[np.float64],
    paced: bool,
    res: ReplayResult,
    drift: _Drift,
    should_stop: Callable[[], bool],
) -> bool:
    """Send one chunk's frames at their deadlines; False when asked to stop."""
    clock = link.clock
    for i in range(len(frames)):
        if i % PROGRESS_EVERY == 0 and should_stop():
            return False
        msg = frames.message(i)
        target = float(due[i])
        # Long gaps in a log are slept in MAX_SLEEP_S pieces, so a stop request is seen promptly.
        if paced and not link.wait_until(target, max_sleep_s=MAX_SLEEP_S, should_stop=should_stop):
            return False
        t_send = clock()
        if link.send(msg):
            res.frames_sent += 1
        else:
            res.tx_failures += 1
        if paced:
            drift.add(t_send - target)
    return True
