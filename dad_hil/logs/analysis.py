"""Offline analysis of recorded CAN logs: frames → named time series → the run's metrics and figures.

:func:`analyze_log` streams one log (any python-can format, by suffix) chunk by chunk through
the vectorized decoder of :mod:`dad_hil.logs.decode` and the cycle reconstruction of
:mod:`dad_hil.logs.cycles`, and returns the same metrics (:func:`dad_hil.results.metrics.compute_metrics`,
same JSON keys) that ``simulate`` and ``run`` report, plus what only a log shows: frame counts per
message, foreign / malformed / error frames, cycle timing from the SYNC timestamps (period
p50/p99/max between consecutive counters, jitter, gaps, and the longest interval between SYNC
frames with the gaps included), feedback latency, bus load over time, drive states, faults and
commands. :func:`analyze_logs` does several logs in parallel processes; :func:`analyze` is the
library side of ``dad-hil analyze`` (an :class:`AnalyzeResult`).

Reading: :func:`dad_hil.logs.frames.read_chunks`, whose one table picks the reader by suffix --
the fast numba readers for ``.log`` and ``.blf``, python-can's readers behind a line checker for
``.asc .trc .csv`` (:mod:`dad_hil.logs.text`: python-can skips lines it does not understand in ASC
and TRC without a word; here such a line, or a last line cut short, ends the read with a
:class:`~dad_hil.logs.chunk.LogFormatError` naming the line), and python-can's reader unchanged for
every other suffix it reads (``.mf4 .db``, ``*.gz``, ...).

Damage: a damaged file is read tolerantly (a :class:`~dad_hil.logs.chunk.Damage` collects it):
a damaged line of a text log is skipped and the read goes on, so the report covers both sides of
the damage; where the format cannot be resynchronised (a cut file, python-can's own readers, BLF
for now) the part before the damage is analysed. The report's ``log.damage`` counts and names the
damage, ``error`` says in one line that the metrics are of a damaged log, and the caller exits
non-zero. With ``strict`` the first damage ends the read, as the fast readers do by default. A log that does not match the CAN database (every frame of one of our messages with the
wrong length, or no SYNC at all) raises :class:`~dad_hil.errors.LogError`: there is nothing
meaningful to report.

Memory: bounded, whatever the length of the log (a log larger than RAM works). Frames are never
all in memory -- one chunk at a time (:data:`ANALYSIS_CHUNK_FRAMES`, ~40 bytes a frame plus the
decode's temporaries). What is per *cycle* -- the rebuilt rows (~92 bytes a cycle) and the float
series -- goes to ``np.memmap`` files of a private temporary directory
(:class:`~dad_hil.logs.spill.SpillDir`, under ``$DAD_HIL_SPILL_DIR`` or the system's temporary
directory), whose pages the kernel can write back and evict; the files are unlinked as soon as
they are mapped and the directory is removed when the analysis ends, also on an error.
``compute_metrics``, the cycle timing (exact percentiles by radix selection,
:mod:`dad_hil.results.orderstats`) and the drive-state counts read them block by block. Figures of a log
longer than :data:`PLOT_MAX_POINTS` cycles show every k-th cycle (plotting only: the metrics and
the series files use every cycle). Measured by ``benchmarks/bench_analyze.py --rss``.
"""

from __future__ import annotations

import concurrent.futures as cf
import math
import multiprocessing as mp
import os
import sys
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from dad_hil.config import Config
from dad_hil.control.allocations import Allocation, resolve_allocation
from dad_hil.control.reference import make_reference_params
from dad_hil.errors import LogError
from dad_hil.logs.chunk import Damage
from dad_hil.logs.cycles import BOTH_DRIVES, SERIES_BLOCK, CycleBuilder, CycleRows
from dad_hil.logs.decode import DecodedChunk, FrameDecoder, VectorDecoder
from dad_hil.logs.frames import (
    FrameChunk,
    LogFormatError,
    estimate_frames,
    read_chunks,
)
from dad_hil.logs.spill import SpillDir
from dad_hil.results.metrics import METRIC_KEYS, MetricSpec, compute_metrics
from dad_hil.results.orderstats import percentile
from dad_hil.wire.busload import CLASSICAL_MAX_PAYLOAD, frame_time_s, schedule_load_from_config
from dad_hil.wire.protocol import Command, DriveState, FaultCode, MessageKind, Protocol

__all__ = [
    "ANALYSIS_CHUNK_FRAMES",
    "BUS_LOAD_BIN_S",
    "AnalyzeResult",
    "LogAnalysis",
    "Reconstruction",
    "analyze",
    "analyze_log",
    "analyze_logs",
    "estimate_frames",
    "read_chunks",
    "reconstruct",
]

ANALYSIS_CHUNK_FRAMES: Final = 1 << 18
"""Frames decoded at a time: as fast as larger chunks, with ~4× less transient memory than 1 M."""
BUS_LOAD_BIN_S: Final = 0.1
"""Width of the bus-load-over-time bins, seconds (coarsened for very long logs)."""
_MAX_BUS_LOAD_BINS: Final = 1 << 20
"""Bins kept at most; beyond, neighbouring bins are merged (bounded memory for any log span)."""
_MAX_PAYLOAD: Final = 64
_TIME_TABLE_SHAPE: Final = (2, 2, 2, _MAX_PAYLOAD + 1)
"""Frame-time lookup: (extended, CAN FD, bit-rate switch, data bytes)."""
PLOT_MAX_POINTS: Final = 1 << 20
"""Samples per series drawn at most: a longer log's figures show every k-th cycle (the series
files and the metrics keep them all)."""
_MAX_EVENTS: Final = 200
"""Drive state transitions / commands listed per drive in a report (the rest are only counted)."""
_PROGRESS_CAP: Final = 0.99
"""An estimate can be short; the bar stops here until the read really ends."""
_PROGRESS_POLL_S: Final = 0.2

# --- what a log shows besides the cycles ------------------------------------------------------------


class _BusLoad:
    """Bus time per bin from every frame's length (nominal: unstuffed; worst case: maximum stuffing)."""

    def __init__(self, bitrate: int, data_bitrate: int, bin_s: float = BUS_LOAD_BIN_S) -> None:
        self.bitrate = bitrate
        self.bin_s = bin_s
        # frame time by (extended, fd, brs, bytes); classical frames carry at most 8 bytes
        self.tables: dict[str, NDArray[np.float64]] = {}
        for label, worst in (("nominal", False), ("worst_case", True)):
            table = np.zeros(_TIME_TABLE_SHAPE)
            for ext in (0, 1):
                for n in range(_MAX_PAYLOAD + 1):
                    table[ext, 0, :, n] = frame_time_s(
                        min(n, CLASSICAL_MAX_PAYLOAD), bitrate, extended=bool(ext), worst_case=worst
                    )
                    table[ext, 1, 0, n] = frame_time_s(
                        n, bitrate, fd=True, data_bitrate=bitrate, extended=bool(ext), worst_case=worst
                    )
                    table[ext, 1, 1, n] = frame_time_s(
                        n, bitrate, fd=True, data_bitrate=data_bitrate, extended=bool(ext), worst_case=worst
                    )
            self.tables[label] = table.reshape(-1)
        self.busy = {k: np.zeros(0) for k in self.tables}
        self.t0: float | None = None
        self.t_last = -math.inf

    def add(self, chunk: FrameChunk) -> None:
        if len(chunk) == 0:
            return
        if self.t0 is None:
            self.t0 = float(chunk.timestamp[0])
        self.t_last = max(self.t_last, float(chunk.timestamp.max()))
        idx = np.ravel_multi_index(
            (chunk.is_extended, chunk.is_fd, chunk.bitrate_switch, np.minimum(chunk.length, _MAX_PAYLOAD)),
            _TIME_TABLE_SHAPE,
        )
        bins = np.floor((chunk.timestamp - self.t0) / self.bin_s)
        bins = np.clip(np.nan_to_num(bins, nan=0.0), 0, None).astype(np.int64)
        while len(bins) and int(bins.max()) >= _MAX_BUS_LOAD_BINS:
            self._coarsen()
            bins //= 2
        size = int(bins.max()) + 1 if len(bins) else 0
        for label, table in self.tables.items():
            w = table[idx]
            w[chunk.is_error] = 0.0  # error frames have no length we know; not counted
            got = np.bincount(bins, weights=w, minlength=size)
            cur = self.busy[label]
            if len(got) > len(cur):
                cur = np.concatenate([cur, np.zeros(len(got) - len(cur))])
            cur[: len(got)] += got
            self.busy[label] = cur

    def _coarsen(self) -> None:
        for label, cur in self.busy.items():
            if len(cur) % 2:
                cur = np.append(cur, 0.0)
            self.busy[label] = cur[0::2] + cur[1::2]
        self.bin_s *= 2

    def series(self) -> dict[str, NDArray[np.float64]]:
        """Load fraction per bin (t = bin start relative to the first frame)."""
        n = len(self.busy["nominal"])
        return {
            "t": np.arange(n, dtype=np.float64) * self.bin_s,
            "nominal": self.busy["nominal"] / self.bin_s,
            "worst_case": self.busy["worst_case"] / self.bin_s,
        }

    def summary(self) -> dict[str, Any]:
        s = self.series()
        span = self.t_last - self.t0 if self.t0 is not None else 0.0
        out: dict[str, Any] = {"bitrate": self.bitrate, "bin_s": self.bin_s, "span_s": span}
        full = max(0, int(span // self.bin_s))  # the last, partial bin would understate the load
        for label in ("nominal", "worst_case"):
            load = s[label][:full] if full else s[label]
            total = float(self.busy[label].sum())
            out[label] = {
                "mean": total / span if span > 0 else None,
                **_pct(load),
            }
        return out


def _row_blocks(n: int) -> Iterator[tuple[int, int]]:
    """[start, end) of the blocks of ``n`` rows worked on at a time."""
    for s in range(0, n, SERIES_BLOCK):
        yield s, min(n, s + SERIES_BLOCK)


def _pct_blocks(blocks: Callable[[], Iterable[NDArray[np.float64]]]) -> dict[str, float | None]:
    """:func:`_pct` of data given block by block: exact, in bounded memory (radix selection)."""
    parts = []
    for i, b in enumerate(blocks()):
        if i:
            break
        parts.append(b)
    else:
        return _pct(parts[0] if parts else np.zeros(0))  # one block: the plain computation

    def finite() -> Iterator[NDArray[np.float64]]:
        for b in blocks():
            yield b[np.isfinite(b)]

    count, top = 0, -math.inf
    for b in finite():
        if len(b):
            count += len(b)
            top = max(top, float(b.max()))
    if count == 0:
        return {"p50": None, "p99": None, "max": None}
    p50, p99 = percentile(finite, count, (50, 99))
    return {"p50": p50, "p99": p99, "max": top}


def _pct(values: NDArray[np.float64]) -> dict[str, float | None]:
    """p50 / p99 / max (None when empty), as the real-time loop reports its timing."""
    v = values[np.isfinite(values)] if len(values) else values
    if len(v) == 0:
        return {"p50": None, "p99": None, "max": None}
    return {
        "p50": float(np.percentile(v, 50)),
        "p99": float(np.percentile(v, 99)),
        "max": float(np.max(v)),
    }


@dataclass
class _DriveEvents:
    """STATUS transitions (state, fault) and DRIVE_COMMANDs of one drive."""

    name: str
    node: int
    last: tuple[int, int] | None = None
    transitions: list[dict[str, Any]] = field(default_factory=list)
    transitions_total: int = 0
    faults: list[dict[str, Any]] = field(default_factory=list)
    faults_total: int = 0
    commands: dict[str, int] = field(default_factory=dict)
    command_events: list[dict[str, Any]] = field(default_factory=list)
    rx_errors_last: int | None = None
    status_frames: int = 0


class _Events:
    """Drive states, faults and commands over the whole log (bounded lists, full counts)."""

    def __init__(self, decoder: FrameDecoder, cfg: Config) -> None:
        self.drives = [_DriveEvents(d.name, d.node_id) for d in cfg.drives]
        self.status = {d.node: decoder.layout(MessageKind.STATUS, d.node).name for d in self.drives}
        self.command = {d.node: decoder.layout(MessageKind.COMMAND, d.node).name for d in self.drives}

    def add(self, dc: DecodedChunk) -> None:
        for d in self.drives:
            st = dc.messages.get(self.status[d.node])
            if st is not None:
                self._status(d, st.timestamp, st.raw["state"], st.raw["fault_code"], st.raw["rx_errors"])
            cmd = dc.messages.get(self.command[d.node])
            if cmd is not None:
                values, counts = np.unique(cmd.raw["command"], return_counts=True)
                for v, c in zip(values.tolist(), counts.tolist(), strict=True):
                    key = Command(v).name
                    d.commands[key] = d.commands.get(key, 0) + int(c)
                room = _MAX_EVENTS - len(d.command_events)
                for t, v in zip(
                    cmd.timestamp[:room].tolist(), cmd.raw["command"][:room].tolist(), strict=True
                ):
                    d.command_events.append({"timestamp": t, "command": Command(v).name})

    def _status(
        self,
        d: _DriveEvents,
        ts: NDArray[np.float64],
        state: NDArray[np.int64],
        fault: NDArray[np.int64],
        rx: NDArray[np.int64],
    ) -> None:
        d.status_frames += len(ts)
        d.rx_errors_last = int(rx[-1])
        prev_state = np.concatenate(([-1 if d.last is None else d.last[0]], state[:-1]))
        prev_fault = np.concatenate(([-1 if d.last is None else d.last[1]], fault[:-1]))
        changed = np.flatnonzero((state != prev_state) | (fault != prev_fault))
        d.transitions_total += len(changed)
        into_fault = changed[state[changed] == DriveState.FAULT]
        d.faults_total += len(into_fault)
        for i in changed[: max(0, _MAX_EVENTS - len(d.transitions))].tolist():
            d.transitions.append(
                {
                    "timestamp": float(ts[i]),
                    "state": DriveState(int(state[i])).name,
                    "fault": FaultCode(int(fault[i])).name,
                }
            )
        for i in into_fault[: max(0, _MAX_EVENTS - len(d.faults))].tolist():
            d.faults.append({"timestamp": float(ts[i]), "fault": FaultCode(int(fault[i])).name})
        d.last = (int(state[-1]), int(fault[-1]))

    def summary(self, rows: CycleRows, t0: float | None) -> dict[str, Any]:
        """Per drive: feedback states over the cycles, STATUS transitions and faults, commands."""

        def rel(events: list[dict[str, Any]]) -> list[dict[str, Any]]:
            # times on the series axis too: seconds since the first SYNC
            return [{**e, "t_s": e["timestamp"] - t0 if t0 is not None else None} for e in events]

        out: dict[str, Any] = {}
        for j, d in enumerate(self.drives):
            states = {}
            if j < rows.state.shape[1] and len(rows):
                # counts per int8 value, block by block (np.unique would sort the whole column)
                counts = np.zeros(256, np.int64)
                for s, e in _row_blocks(len(rows)):
                    counts += np.bincount(rows.state[s:e, j].astype(np.int64) + 128, minlength=256)
                states = {_state_name(int(v) - 128): int(counts[v]) for v in np.flatnonzero(counts)}
            out[d.name] = {
                "node_id": d.node,
                "feedback_states": states,
                "status_frames": d.status_frames,
                "status_transitions": rel(d.transitions),
                "status_transitions_total": d.transitions_total,
                "faults": rel(d.faults),
                "faults_total": d.faults_total,
                "last_state": None if d.last is None else DriveState(d.last[0]).name,
                "last_fault": None if d.last is None else FaultCode(d.last[1]).name,
                "rx_errors_last": d.rx_errors_last,
                "commands": d.commands,
                "command_events": rel(d.command_events),
            }
        return out


def _state_name(v: int) -> str:
    try:
        return DriveState(v).name
    except ValueError:
        return str(v)


# --- the pipeline ----------------------------------------------------------------------------------


@dataclass
class LogAnalysis:
    """Everything :func:`analyze_log` found in one log."""

    path: str
    report: dict[str, Any]
    """Metrics (the keys of :data:`dad_hil.results.metrics.METRIC_KEYS`) plus log, cycles, timing, bus load,
    drives, warnings and ``error`` (None, or the one-line reason the read stopped early)."""
    series: dict[str, NDArray[np.float64]]
    """Per-cycle named series (t, r, theta, i1_cmd, ..., sync_time_s, feedback_latency_s, tau*)."""
    rows: CycleRows
    bus_load: dict[str, NDArray[np.float64]]
    """Bus load over time: ``t`` (s since the first frame), ``nominal`` and ``worst_case`` fractions."""
    error: LogFormatError | None = None

    @property
    def ok(self) -> bool:
        """True when the whole file was read."""
        return self.error is None


@dataclass
class Reconstruction:
    """What :func:`reconstruct` rebuilt from one log (the shared first half of analyze and replay)."""

    decoder: FrameDecoder
    """The decoder, with the frame counts of the whole log in ``decoder.stats``."""
    builder: CycleBuilder
    """The cycle builder (its counters, and the setpoint / current signal layouts)."""
    rows: CycleRows
    """Every recorded cycle."""
    bus: _BusLoad
    events: _Events
    error: LogFormatError | None
    """The first damage, if any (strict: the read stopped there; ``rows`` holds the cycles before it)."""
    damage: Damage
    """Every damage a tolerant read skipped (empty when strict: the one damage is ``error``)."""
    profile: str = "native"
    """The drive profile the log was read as (``cia402``: :mod:`dad_hil.logs.cia402`)."""
    profile_source: str = "config"
    """``config`` (the config's drive profile), or how the log itself showed it."""


def _read_as(cfg: Config, rec: Reconstruction) -> Config:
    """``cfg`` on the profile the log was read as (a native config's CiA 402 log: cia402)."""
    if rec.profile == str(cfg.profile):
        return cfg
    from dad_hil.logs.cia402 import as_cia402

    return as_cia402(cfg)


def _decoder_for(cfg: Config, first: FrameChunk | None) -> tuple[FrameDecoder, str, str]:
    """The decoder of ``cfg``'s drive profile, or of the profile the log's first chunk shows when
    the config says native and the SYNC frames are CiA 402's (0 bytes: no counter)."""
    from dad_hil.config import DriveProfile
    from dad_hil.logs.cia402 import Cia402Decoder, as_cia402, sniff_profile

    if cfg.profile is DriveProfile.ODRIVE:
        from dad_hil.logs.odrive import OdriveDecoder

        return OdriveDecoder(cfg), "odrive", "config"
    if cfg.profile is DriveProfile.CIA402:
        return Cia402Decoder(cfg), "cia402", "config"
    if cfg.load_encoder.present:  # native + CiA 406: the load angle is in the encoder's TPDO1
        from dad_hil.logs.native_cia406 import EncoderNativeDecoder

        return EncoderNativeDecoder(cfg), "native", "config"
    if first is not None and sniff_profile(first) is DriveProfile.CIA402:
        return Cia402Decoder(as_cia402(cfg)), "cia402", "log (0-byte SYNC frames: CiA 402, no counter)"
    return VectorDecoder(Protocol.from_config(cfg)), "native", "config"


def reconstruct(
    path: str | os.PathLike[str],
    cfg: Config,
    *,
    chunk_frames: int = ANALYSIS_CHUNK_FRAMES,
    progress: Callable[[float], None] | None = None,
    spill: SpillDir | None = None,
    strict: bool = False,
) -> Reconstruction:
    """Stream a log through decode and cycle reconstruction (the shared first half of analyze and replay).

    Damage is skipped where the format allows and recorded in ``damage``, its first instance in
    ``error``; with ``strict`` the first damage stops the read (``error``, with what came before).
    Raises :class:`LogError` when the log does not match the CAN database or has no SYNC.
    With ``spill`` the rebuilt rows are memmaps in that directory (bounded memory).
    """
    p = os.fspath(path)
    bus = _BusLoad(cfg.bus.bitrate, cfg.bus.data_bitrate)
    estimate = estimate_frames(p) if progress is not None else 1
    error: LogFormatError | None = None
    damage = Damage()
    parts: list[Any] = []  # decoder, builder, events, profile, source: made on the first chunk

    def start(first: FrameChunk | None) -> None:
        decoder, profile, source = _decoder_for(cfg, first)
        parts.extend((decoder, CycleBuilder(decoder, cfg.control.period_s, spill), _Events(decoder, cfg)))
        parts.extend((profile, source))

    try:
        for chunk in read_chunks(p, chunk_frames, None if strict else damage):
            if not parts:
                start(chunk)
            dc = parts[0].decode(chunk)
            parts[1].feed(dc)
            bus.add(chunk)
            parts[2].add(dc)
            if progress is not None:
                progress(min(_PROGRESS_CAP, parts[0].stats.frames / estimate))
    except LogFormatError as exc:
        error = exc
    except (OSError, UnicodeError) as exc:
        raise LogError(f"{p}: cannot read: {exc}") from exc
    if not parts:
        start(None)
    decoder, builder, events, profile, source = parts
    tail = decoder.flush()  # a CiA 402 decoder holds the rows from the last SYNC back
    if tail is not None:
        builder.feed(tail)
        events.add(tail)
    if damage:
        error = damage.first[0]
    rows = builder.finish()
    _check_matches_dbc(p, decoder, builder, error)
    if progress is not None:
        progress(1.0)
    return Reconstruction(decoder, builder, rows, bus, events, error, damage, profile, source)


def _check_matches_dbc(
    path: str, decoder: FrameDecoder, builder: CycleBuilder, error: LogFormatError | None
) -> None:
    """Refuse a log that is not ours: a message whose every frame has the wrong length, or no SYNC."""
    st = decoder.stats
    problems = []
    for name, per in st.malformed.items():
        if per.get("length", 0) and not st.messages.get(name):
            layout = decoder.by_name[name]
            seen = ", ".join(f"{n} bytes ×{c}" for n, c in sorted(st.lengths_seen.get(name, {}).items()))
            problems.append(
                f"{name} (id 0x{layout.frame_id:03X}) has {seen}, the DBC says {layout.dlc} bytes"
            )
    if problems:
        raise LogError(
            f"{path}: the log does not match the CAN database {decoder.proto.dbc_path.name}: "
            + "; ".join(problems)
        )
    damage = f" ({error})" if error is not None else ""
    if st.frames == 0:
        raise LogError(f"{path}: no CAN frames{damage}" if error is None else str(error))
    sync = decoder.layout(MessageKind.SYNC)
    if builder.syncs == 0:
        raise LogError(
            f"{path}: no SYNC frame (id 0x{sync.frame_id:03X}) in {st.frames} frames: not a dad-hil control"
            f" log, or recorded with another CAN database{damage}"
        )


def analyze_log(
    path: str | os.PathLike[str],
    cfg: Config,
    *,
    allocation: Allocation | str | None = None,
    chunk_frames: int = ANALYSIS_CHUNK_FRAMES,
    progress: Callable[[float], None] | None = None,
    full_series: bool = True,
    strict: bool = False,
) -> LogAnalysis:
    """Decode one log into named series and compute the run's metrics (see the module docstring).

    ``cfg`` must be the rig config of the run (period, drives' node ids, reference, rig facts);
    ``allocation`` overrides its ``control.allocation``. Raises :class:`LogError` when the log is
    unusable; a damaged file gives a report of the part before the damage with ``error`` set.
    Without ``full_series`` the result holds only the series the metrics need (less memory).
    ``strict``: the first damage ends the read (default: damage is skipped where it can be).
    """
    p = os.fspath(path)
    # Every per-cycle array lives in this directory's memmaps (unlinked once mapped, so they
    # outlive it): bounded memory however long the log, and nothing left behind on an error.
    with SpillDir() as spill:
        rec = reconstruct(p, cfg, chunk_frames=chunk_frames, progress=progress, spill=spill, strict=strict)
        rows, builder, decoder = rec.rows, rec.builder, rec.decoder
        alloc = resolve_allocation(allocation, cfg.control.allocation)
        if len(rows) == 0:
            why = f" before the damage ({rec.error})" if rec.error is not None else ""
            raise LogError(f"{p}: no complete control cycle (SYNC answered by a SETPOINT){why}")
        proto = decoder.proto
        series = builder.series(
            rows,
            2.0 * math.pi / float(cfg.rig.sensors.load_encoder_cpr),
            make_reference_params(cfg.control.reference),
            full=full_series,
            spill=spill,
        )
        if full_series:
            _add_torques(series, cfg, spill)
    report: dict[str, Any] = dict(
        compute_metrics(series, MetricSpec.from_config(cfg, alloc, proto.current_lsb_a))
    )
    report["allocation"] = alloc.value  # the report is plain data (JSON)
    report.update(_log_sections(p, cfg, rec))
    report["error"] = _damage_line(rec) or _mismatch_line(p, cfg, rec, report["cycle_stats"])
    bus = rec.bus.series()
    return LogAnalysis(p, report, series, rows, bus, rec.error)


def _mismatch_line(path: str, cfg: Config, rec: Reconstruction, cycles: dict[str, Any]) -> str | None:
    """The report's ``error`` when the log does not fit the config: cycles were read, but not one
    has feedback from both drives (the metrics would be of nothing). Names the drive that never
    answered and, where the foreign frames show one, a CiA 406 encoder the config lacks."""
    if not cycles["recorded"] or cycles["law_steps"]:
        return None
    silent = [n for n, missed in cycles["missed_feedback"].items() if missed == cycles["recorded"]]
    who = ", ".join(silent) if silent else "the drives"
    line = (
        f"{path}: none of its {cycles['recorded']} cycles has feedback from both drives ({who}: none at all):"
        " the log does not fit this config (drive node ids, profile, load encoder)"
    )
    foreign = rec.decoder.stats.foreign_ids
    drives = {d.node_id for d in cfg.drives}
    encoders = [n for n in range(1, 128) if n not in drives and 0x180 + n in foreign and 0x700 + n in foreign]
    if encoders and not cfg.load_encoder.present:
        n = encoders[0]
        line += (
            f"; node {n} sends TPDO1 and heartbeats as a CiA 406 load encoder would: try"
            f" --set load_encoder.profile=cia406 --set load_encoder.node_id={n}"
        )
    return line


def _damage_line(rec: Reconstruction) -> str | None:
    """The report's one-line ``error``: the first damage, how much more, what the metrics cover."""
    if rec.error is None:
        return None
    if not rec.damage:  # strict: the read stopped at the one damage
        return str(rec.error)
    d = rec.damage
    unit = rec.error.unit
    more = f" and {d.count - 1} more damaged {unit}s" if d.count > 1 else ""
    cover = "before the damage" if d.ended_early else "around the damage (it was skipped)"
    return f"{rec.error}{more}; the metrics are of the readable part {cover}"


def _add_torques(series: dict[str, NDArray[np.float64]], cfg: Config, spill: SpillDir) -> None:
    """Commanded torques at the load, back from the setpoints (clamped and quantised, unlike the
    law's internal τ): i = τ/(N·K_t·η), so τ = i·N·K_t·η -- block by block into memmaps."""
    torque_per_a = cfg.rig.gear.ratio * cfg.rig.motor.torque_constant_nm_per_a * cfg.rig.gear.efficiency
    n = len(series["t"])
    for name in ("tau1_cmd", "tau2_cmd", "tau_d"):
        series[name] = spill.array(name, (n,))
    for s in range(0, n, SERIES_BLOCK):
        e = min(n, s + SERIES_BLOCK)
        tau1 = series["i1_cmd"][s:e] * torque_per_a
        tau2 = series["i2_cmd"][s:e] * torque_per_a
        series["tau1_cmd"][s:e] = tau1
        series["tau2_cmd"][s:e] = tau2
        series["tau_d"][s:e] = tau1 + tau2


def _timing_section(rows: CycleRows, period: float, warnings: list[str]) -> dict[str, Any]:
    """The report's cycle timing from the SYNC timestamps, block by block (the rows may be longer than
    RAM); appends to ``warnings`` when SYNC ran far faster than the period."""
    ts, k = rows.sync_time, rows.k
    n = len(rows)

    def steps() -> Iterator[tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.bool_]]]:
        for s, e in _row_blocks(n - 1):
            dt, dk = np.diff(ts[s : e + 1]), np.diff(k[s : e + 1])
            yield dt, dk, dk == 1

    def periods() -> Iterator[NDArray[np.float64]]:
        return (dt[single] for dt, _, single in steps())

    def jitter() -> Iterator[NDArray[np.float64]]:
        return (np.abs(dt[single] - period) for dt, _, single in steps())

    def schedule() -> Iterator[NDArray[np.float64]]:
        for s, e in _row_blocks(n):
            yield ts[s:e] - ts[0] - (k[s:e] - k[0]) * period

    def latency() -> Iterator[NDArray[np.float64]]:
        return (np.asarray(rows.feedback_latency[s:e]) for s, e in _row_blocks(n))

    gaps = sum(int(np.count_nonzero(dk > 1)) for _, dk, _ in steps())
    period_mins = [float(p.min()) for p in periods() if len(p)]
    # The longest interval between consecutive SYNC frames in the log, however many counter
    # steps apart: what the drives held their setpoints for (period_s leaves skips out).
    interval_max: float | None = None
    interval_steps: int | None = None
    for dt, dk, _ in steps():
        if len(dt):
            i = int(np.argmax(dt))
            if interval_max is None or dt[i] > interval_max:
                interval_max, interval_steps = float(dt[i]), int(dk[i])
    span_cycles = int(k[-1] - k[0]) if len(k) else 0
    wall = float(ts[-1] - ts[0]) if len(ts) > 1 else 0.0
    rtf = span_cycles * period / wall if wall > 0 else None
    timing = {
        "nominal_period_s": period,
        # between SYNCs of consecutive counters only (a gap's interval is not a period)
        "period_s": {**_pct_blocks(periods), "min": min(period_mins) if period_mins else None},
        "sync_interval_max_s": interval_max,
        "sync_interval_max_counter_steps": interval_steps,
        "jitter_s": _pct_blocks(jitter),
        "schedule_offset_s": _pct_blocks(schedule),
        "gaps": gaps,
        "feedback_latency_s": _pct_blocks(latency),
        "real_time_factor": rtf,
    }
    if rtf is not None and rtf > 2.0:
        warnings.append(
            f"SYNC ran {rtf:.1f}× faster than the period (a lockstep run?):"
            " timing and bus load are not those of a real-time run"
        )
    return timing


def _log_sections(path: str, cfg: Config, rec: Reconstruction) -> dict[str, Any]:
    rows, builder, decoder = rec.rows, rec.builder, rec.decoder
    counters = builder.counters()
    names = [d.name for d in cfg.drives]
    period = cfg.control.period_s
    warnings: list[str] = []
    st = decoder.stats
    for name, per in st.malformed.items():
        bad = ", ".join(f"{v} {k}" for k, v in per.items() if v)
        warnings.append(f"{name}: {sum(per.values())} frames rejected ({bad})")
    if counters["unanswered_cycles_dropped"]:
        warnings.append(
            "the last SYNC was not answered by a setpoint (run stopped there); that cycle is not counted"
        )
    if counters["duplicate_syncs"]:
        warnings.append(f"{counters['duplicate_syncs']} SYNC frames repeat the previous counter (ignored)")

    timing = _timing_section(rows, period, warnings)
    ts, k = rows.sync_time, rows.k
    cycles = {
        "recorded": len(rows),
        "first_k": int(k[0]),
        "last_k": int(k[-1]),
        "skipped_cycles": counters["skipped_cycles"],
        "duplicate_syncs": counters["duplicate_syncs"],
        "law_steps": sum(
            int(np.count_nonzero(rows.fb_mask[s:e] == BOTH_DRIVES)) for s, e in _row_blocks(len(rows))
        ),
        "missed_feedback": dict(zip(names, counters["missed_feedback"], strict=False)),
        "stale_feedback": counters["stale_feedback"],
        "duplicate_feedback": counters["duplicate_feedback"],
        "cycles_without_setpoint": counters["cycles_without_setpoint"],
        "setpoints_for_other_cycles": counters["setpoints_for_other_cycles"],
        "frames_before_first_sync": counters["frames_before_first_sync"],
        "unanswered_cycles_dropped": counters["unanswered_cycles_dropped"],
    }
    sched_load = schedule_load_from_config(_read_as(cfg, rec))
    bus_load = rec.bus.summary()
    bus_load["schedule_nominal"] = sched_load.nominal_load
    bus_load["schedule_worst_case"] = sched_load.worst_load
    log = {
        "path": path,
        "format": Path(path).suffix.lower().lstrip("."),
        "profile": rec.profile,
        "profile_from": rec.profile_source,
        **st.as_dict(),
        "complete": rec.error is None,
        "damage": rec.damage.as_dict() if rec.damage else None,
    }
    t0 = float(ts[0]) if len(ts) else None
    extra = getattr(decoder, "report", None)  # a CiA 402 decoder: rated torques, EMCY, NMT states
    if extra is not None and rec.profile == "odrive":  # heartbeat axis states and errors
        log["odrive"] = extra()
        warnings.extend(getattr(decoder, "warnings", list)())
    elif extra is not None:
        log["cia402"] = extra()
        for name, d in log["cia402"].items():
            if d["emcy_total"]:
                first = d["emcy"][0]
                warnings.append(
                    f"{name}: {d['emcy_total']} EMCY error(s), first {first['code']} ({first['meaning']})"
                )
    return {
        "log": log,
        "cycle_stats": cycles,
        "timing": timing,
        "bus_load": bus_load,
        "drives": rec.events.summary(rows, t0),
        "warnings": warnings,
    }


# --- outputs and several logs -------------------------------------------------------------------


def plot_bus(analysis: LogAnalysis, path: Path, title: str) -> Path:
    """Bus load over time and the SYNC-to-SYNC interval (cycle timing) of one log
    (:func:`dad_hil.results.plots.bus_load_figure`)."""
    from dad_hil.results.plots import bus_load_figure, save_figure

    s = analysis.series
    sync = None
    if len(s["t"]) > 1:
        step = _plot_step(len(s["t"]))  # every step-th interval only (plotting; never the metrics)
        times = analysis.rows.sync_time
        sync = (np.asarray(s["t"][1::step]), np.asarray(times[1::step]) - np.asarray(times[:-1:step]))
    bus = analysis.report["bus_load"]
    period = analysis.report["timing"]["nominal_period_s"]
    fig = bus_load_figure(analysis.bus_load, bus["bin_s"], bus["span_s"], sync, period, title)
    save_figure(fig, path, dpi=110)
    return path


def _plot_step(n: int) -> int:
    """Stride that keeps at most :data:`PLOT_MAX_POINTS` of ``n`` samples in a figure."""
    return max(1, -(-n // PLOT_MAX_POINTS))


def _for_plot(series: dict[str, NDArray[np.float64]]) -> dict[str, NDArray[np.float64]]:
    """The series decimated for the figures of a huge log (every k-th sample); metrics never are."""
    step = _plot_step(len(series["t"]))
    return series if step == 1 else {k: np.asarray(v[::step]) for k, v in series.items()}


@dataclass(frozen=True)
class OutputOptions:
    """Where :func:`analyze_one` writes figures (``plot_dir``) and series + metrics (``out_dir``)."""

    plot_dir: Path | None = None
    out_dir: Path | None = None
    series_format: str = "npz"
    prefix: str | None = None


def analyze_one(
    path: str,
    cfg: Config,
    allocation: Allocation | str | None = None,
    outputs: OutputOptions = OutputOptions(),
    progress: Callable[[float], None] | None = None,
    strict: bool = False,
) -> dict[str, Any]:
    """Analyse one log and write its outputs; always returns a JSON-able report.

    An unusable log gives ``{"log": {"path": ...}, "error": "...", "fatal": True}`` instead of raising,
    so that one bad file among several does not hide the others' results.
    """
    from dad_hil.results.output import write_run

    wanted = outputs.plot_dir is not None or outputs.out_dir is not None
    try:
        a = analyze_log(
            path, cfg, allocation=allocation, progress=progress, full_series=wanted, strict=strict
        )
    except LogError as exc:
        return {"log": {"path": path}, "error": str(exc), "fatal": True}
    prefix = outputs.prefix or _prefix(path)
    title = f"dad-hil analyze: {Path(path).name} ({a.report['allocation']})"
    written = [
        str(x)
        for x in write_run(
            prefix,
            a.series,
            a.report,
            out_dir=outputs.out_dir,
            series_format=outputs.series_format,
            extra_series={"busload": a.bus_load},
            plot_dir=outputs.plot_dir,
            title=title,
            plot_series=_for_plot(a.series) if outputs.plot_dir is not None else None,
        )
    ]
    if outputs.plot_dir is not None:
        written.append(str(plot_bus(a, outputs.plot_dir / f"{prefix}.bus.png", title)))
    if written:
        a.report["written"] = written
    return a.report


# Shared progress of the worker processes: one fraction per log (set by the initializer).
_SHARED_PROGRESS: Any = None


def _init_worker(shared: Any) -> None:
    global _SHARED_PROGRESS
    _SHARED_PROGRESS = shared


def _worker(
    index: int,
    path: str,
    cfg: Config,
    allocation: Allocation | str | None,
    outputs: OutputOptions,
    strict: bool,
) -> dict[str, Any]:
    shared = _SHARED_PROGRESS

    def progress(frac: float) -> None:
        if shared is not None:
            shared[index] = frac

    return analyze_one(path, cfg, allocation, outputs, progress, strict)


def _prefix(path: str) -> str:
    """Output name prefix of a log: its stem, without dots (output writers add their own suffix)."""
    return Path(path).stem.replace(".", "_")


def _prefixes(paths: Sequence[str]) -> list[str]:
    """Output name prefixes, unique even when two logs share a file name."""
    seen: dict[str, int] = {}
    out = []
    for p in paths:
        stem = _prefix(p)
        n = seen.get(stem, 0)
        seen[stem] = n + 1
        out.append(stem if n == 0 else f"{stem}-{n + 1}")
    return out


def analyze_logs(
    paths: Sequence[str | os.PathLike[str]],
    cfg: Config,
    *,
    jobs: int = 1,
    allocation: Allocation | str | None = None,
    plot_dir: Path | None = None,
    out_dir: Path | None = None,
    series_format: str = "npz",
    progress: Callable[[float], None] | None = None,
    strict: bool = False,
) -> list[dict[str, Any]]:
    """Analyse several logs, ``jobs`` at a time in separate processes; reports in the order given.

    ``progress`` receives the overall fraction done (of all logs). Each report is what
    :func:`analyze_one` returns.
    """
    names = [os.fspath(p) for p in paths]
    prefixes = _prefixes(names)
    opts = [OutputOptions(plot_dir, out_dir, series_format, prefix) for prefix in prefixes]
    if jobs <= 1 or len(names) <= 1:
        reports = []
        for i, (path, o) in enumerate(zip(names, opts, strict=True)):

            def part(frac: float, i: int = i) -> None:
                if progress is not None:
                    progress((i + frac) / len(names))

            reports.append(
                analyze_one(path, cfg, allocation, o, part if progress is not None else None, strict)
            )
        return reports
    shared = mp.Array("d", len(names), lock=False)
    workers = min(jobs, len(names))
    with cf.ProcessPoolExecutor(max_workers=workers, initializer=_init_worker, initargs=(shared,)) as pool:
        futures = [
            pool.submit(_worker, i, path, cfg, allocation, o, strict)
            for i, (path, o) in enumerate(zip(names, opts, strict=True))
        ]
        pending = set(futures)
        while pending:
            done, pending = cf.wait(pending, timeout=_PROGRESS_POLL_S)
            for f in done:
                shared[futures.index(f)] = 1.0
            if progress is not None:
                # 1.0 only once, when every log is done (a bar ends its line there)
                progress(min(_PROGRESS_CAP, sum(shared) / len(names)) if pending else 1.0)
        return [f.result() for f in futures]


@dataclass(frozen=True)
class AnalyzeResult:
    """Result of :func:`analyze`: one report per log, in the order given."""

    reports: list[dict[str, Any]]
    """What :func:`analyze_one` returns for each log: the metrics (measured; a log holds no plant
    truth) beside the log, cycle, timing, bus-load, drive and warning sections, ``written`` (the
    files written), and ``error`` when the log was damaged (``fatal`` when it was unusable)."""

    @property
    def usable(self) -> list[dict[str, Any]]:
        """The reports of the logs that could be analysed (damaged ones up to the damage included)."""
        return [r for r in self.reports if not r.get("fatal")]

    @property
    def failed(self) -> list[dict[str, Any]]:
        """The reports with an ``error``: a damaged or unusable log (the command exits non-zero)."""
        return [r for r in self.reports if r.get("error")]

    def report(self) -> dict[str, Any] | list[dict[str, Any]]:
        """The JSON of ``dad-hil analyze``: the one report of a single log, else the list."""
        return self.reports[0] if len(self.reports) == 1 else self.reports


def analyze(
    paths: Sequence[str | os.PathLike[str]],
    cfg: Config,
    *,
    jobs: int | None = None,
    allocation: Allocation | str | None = None,
    plot_dir: Path | None = None,
    out_dir: Path | None = None,
    series_format: str = "npz",
    progress: Callable[[float], None] | None = None,
    strict: bool = False,
) -> AnalyzeResult:
    """Analyse recorded logs with the config of their run, writing the figures to ``plot_dir`` and
    the series and metrics to ``out_dir`` when given (folders that exist).

    ``jobs`` logs at a time (default: one per core, at most one per log); ``progress`` receives
    the overall fraction done. An unusable log does not raise: its report says why. A damaged
    one is read past the damage where the format allows, unless ``strict``.
    """
    n_jobs = jobs or min(len(paths), os.cpu_count() or 1)
    reports = analyze_logs(
        paths,
        cfg,
        jobs=n_jobs,
        allocation=allocation,
        plot_dir=plot_dir,
        out_dir=out_dir,
        series_format=series_format,
        progress=progress,
        strict=strict,
    )
    return AnalyzeResult(reports)


def summary_lines(report: dict[str, Any]) -> list[str]:
    """A few human lines about one analysed log (besides the metrics table)."""
    log, cyc, tim, bus = report["log"], report["cycle_stats"], report["timing"], report["bus_load"]

    def ms(v: float | None) -> str:
        return "—" if v is None else f"{v * 1e3:.3f} ms"

    def pc(v: float | None) -> str:
        return "—" if v is None else f"{v * 100:.1f} %"

    per = tim["period_s"]
    lines = [
        f"{log['path']}: {log['frames']} frames, {cyc['recorded']} cycles ({cyc['law_steps']} with feedback from"
        f" both drives), skipped {cyc['skipped_cycles']}, missed feedback {cyc['missed_feedback']},"
        f" stale {cyc['stale_feedback']}",
        f"  frames: foreign {log['foreign_frames']}, malformed {log['malformed_frames']},"
        f" error frames {log['error_frames']}",
        f"  SYNC period (consecutive counters) p50/p99/max {ms(per['p50'])} / {ms(per['p99'])} / {ms(per['max'])},"
        f" jitter p99 {ms(tim['jitter_s']['p99'])}, gaps {tim['gaps']},"
        f" feedback latency p99 {ms(tim['feedback_latency_s']['p99'])}",
        f"  longest SYNC interval (gaps included) {ms(tim['sync_interval_max_s'])}"
        f" ({tim['sync_interval_max_counter_steps'] or '—'} counter steps)",
        f"  bus load (nominal) mean {pc(bus['nominal']['mean'])}, max {pc(bus['nominal']['max'])}"
        f" per {bus['bin_s']:g} s; schedule {pc(bus['schedule_nominal'])}"
        f" ({pc(bus['schedule_worst_case'])} worst case, heartbeats included)",
    ]
    if log.get("profile", "native") != "native":
        lines.insert(1, f"  read as {log['profile']} (profile from the {log['profile_from']})")
    for name, d in report["drives"].items():
        if d["faults_total"]:
            first = d["faults"][0]
            lines.append(
                f"  {name}: {d['faults_total']} fault(s), first {first['fault']} at t={first['t_s']:.3f} s"
            )
    lines += [f"  warning: {w}" for w in report["warnings"]]
    return lines


def metric_columns(reports: Sequence[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Metrics of several reports keyed by a short column name (for a side-by-side table)."""
    cols: dict[str, dict[str, Any]] = {}
    for r in reports:
        name = Path(r["log"]["path"]).name
        while name in cols:
            name += "'"
        cols[name] = {k: r.get(k) for k in METRIC_KEYS}
    return cols


def stderr_progress(label: str) -> Callable[[float], None] | None:
    """The terminal progress bar (stderr, only when it is a TTY)."""
    from dad_hil.sim.offline import progress_bar

    return progress_bar(label, sys.stderr)
