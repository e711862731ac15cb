"""Benchmark: reading CAN logs into numpy chunks (dad_hil.logs.frames) against python-can's LogReader.

Generates a log of N classic CAN frames (candump ``.log`` and/or Vector ``.blf``), then measures, in
separate child processes so that each peak-memory figure is its own:

* ours: ``iter_chunks(path)`` over the whole file (frames/s wall and CPU, peak RSS);
* python-can: ``can.LogReader(path)`` over a prefix of the same file (``--ref-frames``, default 1 M;
  its per-frame cost is flat, so a prefix gives its rate without waiting minutes);
* a child that only imports both libraries, whose RSS is the baseline the readers add to.

The files are written by a numba formatter rather than by python-can's writers (10 M frames through
``can.Logger`` take minutes). Before anything is timed, the formatter's output for a 20 000-frame
sample is checked to be byte-identical to what python-can's ``CanutilsLogWriter`` / ``BLFWriter``
write for the same frames; the run aborts otherwise.

Usage::

    python benchmarks/bench_log_read.py                        # 10 M frames, both formats
    python benchmarks/bench_log_read.py --frames 2000000 --format blf

The file has just been written, so it is read from the page cache: the figures are for parsing, not for
the disk. The numba kernels are loaded (or compiled) on a small warm-up file before timing.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
import zlib
from itertools import islice
from pathlib import Path

import can
import numba
import numpy as np
from can.io.blf import (
    FILE_HEADER_SIZE,
    FILE_HEADER_STRUCT,
    LOG_CONTAINER,
    LOG_CONTAINER_STRUCT,
    OBJ_HEADER_BASE_STRUCT,
    ZLIB_DEFLATE,
    timestamp_to_systemtime,
)

SAMPLE_FRAMES = 20_000
BATCH = 1_000_000
BLF_CONTAINER = 128 * 1024  # python-can's BLFWriter.max_container_size
START_US = 1_700_000_000_000_000

# frame kinds of the mix: a rig's traffic is mostly standard data frames
STD, EXT, REMOTE, ERROR = 0, 1, 2, 3


def make_frames(n: int, seed: int) -> dict[str, np.ndarray]:
    """A seeded classic-CAN mix: 94 % standard data frames, 4 % extended, 1.5 % remote, 0.5 % error."""
    rng = np.random.default_rng(seed)
    kind = rng.choice(4, size=n, p=[0.94, 0.04, 0.015, 0.005]).astype(np.uint8)
    std_ids = rng.choice(0x800, 64, replace=False).astype(np.uint32)
    ext_ids = rng.integers(0, 1 << 29, 16, dtype=np.uint32)
    arb = np.where(kind == EXT, ext_ids[rng.integers(0, 16, n)], std_ids[rng.integers(0, 64, n)])
    arb[kind == ERROR] = 0
    dlc = np.where(rng.random(n) < 0.7, 8, rng.integers(0, 9, n)).astype(np.uint8)
    dlc[kind == ERROR] = 0
    data = rng.integers(0, 256, (n, 8), dtype=np.uint8)
    data[np.arange(8)[None, :] >= dlc[:, None]] = 0
    data[kind == REMOTE] = 0
    rx = rng.random(n) < 0.9
    rx[kind == ERROR] = True
    dt_us = rng.integers(1, 200, n)  # 1..199 µs apart: ~10 kframes/s
    return {"kind": kind, "arb": arb.astype(np.uint32), "dlc": dlc, "data": data, "rx": rx, "dt_us": dt_us}


# ------------------------------------------------------------------------------------------- candump .log


@numba.njit(cache=True)
def _put_uint(out: np.ndarray, p: int, value: int) -> int:
    digits = 1
    v = value
    while v >= 10:
        v //= 10
        digits += 1
    for k in range(digits - 1, -1, -1):
        out[p + k] = 48 + value % 10
        value //= 10
    return p + digits


@numba.njit(cache=True)
def _put_hex(out: np.ndarray, p: int, value: int, width: int) -> int:
    for k in range(width - 1, -1, -1):
        d = value & 15
        out[p + k] = 48 + d if d < 10 else 55 + d
        value >>= 4
    return p + width


@numba.njit(cache=True)
def _format_candump(us, kind, arb, dlc, data, rx, out):  # type: ignore[no-untyped-def]
    """Lines exactly as python-can's CanutilsLogWriter writes them for channel "vcan0"."""
    p = 0
    for i in range(len(us)):
        out[p] = 40  # (
        p = _put_uint(out, p + 1, us[i] // 1_000_000)
        out[p] = 46  # .
        frac = us[i] % 1_000_000
        for k in range(5, -1, -1):
            out[p + 1 + k] = 48 + frac % 10
            frac //= 10
        p += 7
        for c in (41, 32, 118, 99, 97, 110, 48, 32):  # ") vcan0 "
            out[p] = c
            p += 1
        if kind[i] == 3:
            p = _put_hex(out, p, 0x20000080, 8)
            out[p] = 35
            out[p + 1] = 10
            p += 2
            continue
        p = _put_hex(out, p, arb[i], 8 if kind[i] == 1 else 3)
        out[p] = 35  # #
        p += 1
        if kind[i] == 2:
            out[p] = 82  # R
            p += 1
        else:
            for j in range(dlc[i]):
                p = _put_hex(out, p, data[i, j], 2)
        out[p] = 32
        out[p + 1] = 82 if rx[i] else 84
        out[p + 2] = 10
        p += 3
    return p


def candump_bytes(frames: dict[str, np.ndarray], us: np.ndarray) -> bytes:
    out = np.empty(len(us) * 64, np.uint8)
    n = _format_candump(us, frames["kind"], frames["arb"], frames["dlc"], frames["data"], frames["rx"], out)
    return out[:n].tobytes()


def write_candump(path: Path, n: int, seed: int) -> None:
    last = START_US
    with open(path, "wb") as f:
        for start in range(0, n, BATCH):
            frames = make_frames(min(BATCH, n - start), seed + start)
            us = last + np.cumsum(frames["dt_us"])
            last = int(us[-1])
            f.write(candump_bytes(frames, us))


# --------------------------------------------------------------------------------------------------- BLF


@numba.njit(cache=True)
def _put(out: np.ndarray, p: int, value: int, size: int) -> None:
    for k in range(size):
        out[p + k] = (value >> (8 * k)) & 0xFF


@numba.njit(cache=True)
def _format_blf_objects(ns, kind, arb, dlc, data, rx, out):  # type: ignore[no-untyped-def]
    """Objects exactly as python-can's BLFWriter writes them (v1 headers, 1 ns clock, channel 0 -> 1)."""
    p = 0
    for i in range(len(ns)):
        err = kind[i] == 3
        size = 64 if err else 48
        for k, c in enumerate((76, 79, 66, 74)):  # LOBJ
            out[p + k] = c
        _put(out, p + 4, 32, 2)
        _put(out, p + 6, 1, 2)
        _put(out, p + 8, size, 4)
        _put(out, p + 12, 73 if err else 1, 4)
        _put(out, p + 16, 2, 4)  # TIME_ONE_NANS
        _put(out, p + 20, 0, 4)
        _put(out, p + 24, ns[i], 8)
        q = p + 32
        arb_raw = arb[i] | (0x80000000 if kind[i] == 1 else 0)
        if err:  # CAN_ERROR_EXT: channel, length, flags, ecc, position, dlc, x, frame length, id, ...
            _put(out, q, 1, 2)
            for k in range(2, 32):
                out[q + k] = 0
            out[q + 10] = dlc[i]
            _put(out, q + 16, arb_raw, 4)
            for k in range(8):
                out[q + 24 + k] = data[i, k]
        else:  # CAN_MESSAGE: channel, flags, dlc, id, data
            _put(out, q, 1, 2)
            out[q + 2] = (0x80 if kind[i] == 2 else 0) | (0 if rx[i] else 1)
            out[q + 3] = dlc[i]
            _put(out, q + 4, arb_raw, 4)
            for k in range(8):
                out[q + 8 + k] = data[i, k]
        p += size
    return p


class BlfFileWriter:
    """Streams objects into 128 KiB zlib containers and writes the header as BLFWriter.stop() does."""

    def __init__(self, path: Path) -> None:
        self.f = open(path, "wb")  # noqa: SIM115 (closed in close())
        self.f.write(bytes(FILE_HEADER_SIZE))
        self.pending = b""
        self.uncompressed = FILE_HEADER_SIZE
        self.count = 0
        self.start_ts: float | None = None
        self.stop_ts = 0.0

    def add(self, frames: dict[str, np.ndarray], ts: np.ndarray) -> None:
        if self.start_ts is None:
            self.start_ts = int(ts[0] * 1000) / 1000  # BLFWriter truncates the start to milliseconds
        ns = np.maximum(((ts - self.start_ts) * 1e9).astype(np.int64), 0)  # int((t - start) * 1e9)
        out = np.empty(len(ts) * 64, np.uint8)
        n = _format_blf_objects(
            ns, frames["kind"], frames["arb"], frames["dlc"], frames["data"], frames["rx"], out
        )
        self.pending += out[:n].tobytes()
        self.count += len(ts)
        self.stop_ts = float(ts[-1])
        cut = len(self.pending) - len(self.pending) % BLF_CONTAINER
        for k in range(0, cut, BLF_CONTAINER):
            self._container(self.pending[k : k + BLF_CONTAINER])
        self.pending = self.pending[cut:]

    def _container(self, raw: bytes) -> None:
        packed = zlib.compress(raw, -1)
        size = 32 + len(packed)
        self.f.write(
            OBJ_HEADER_BASE_STRUCT.pack(b"LOBJ", OBJ_HEADER_BASE_STRUCT.size, 1, size, LOG_CONTAINER)
            + LOG_CONTAINER_STRUCT.pack(ZLIB_DEFLATE, len(raw))
        )
        self.f.write(packed + bytes(size % 4))
        self.uncompressed += 32 + len(raw)

    def close(self) -> None:
        if self.pending:
            self._container(self.pending)
        size = self.f.tell()
        header = [b"LOGG", FILE_HEADER_SIZE, 5, 0, 0, 0, 2, 6, 8, 1, size, self.uncompressed, self.count, 0]
        header += [*timestamp_to_systemtime(self.start_ts), *timestamp_to_systemtime(self.stop_ts)]
        self.f.seek(0)
        self.f.write(FILE_HEADER_STRUCT.pack(*header).ljust(FILE_HEADER_SIZE, b"\0"))
        self.f.close()


def blf_timestamps(frames: dict[str, np.ndarray], last: float) -> np.ndarray:
    return last + np.cumsum(frames["dt_us"]) * 1e-6


def write_blf(path: Path, n: int, seed: int) -> None:
    writer = BlfFileWriter(path)
    last = START_US / 1e6
    for start in range(0, n, BATCH):
        frames = make_frames(min(BATCH, n - start), seed + start)
        ts = blf_timestamps(frames, last)
        last = float(ts[-1])
        writer.add(frames, ts)
    writer.close()


# ------------------------------------------------------------------------------ byte-identity verification


def messages(frames: dict[str, np.ndarray], ts: np.ndarray) -> list[can.Message]:
    out = []
    for i in range(len(ts)):
        kind = int(frames["kind"][i])
        n = int(frames["dlc"][i])
        out.append(
            can.Message(
                timestamp=float(ts[i]),
                arbitration_id=int(frames["arb"][i]),
                is_extended_id=kind == EXT,
                is_remote_frame=kind == REMOTE,
                is_error_frame=kind == ERROR,
                dlc=n,
                data=None if kind == REMOTE else bytes(frames["data"][i, :n]),
                is_rx=bool(frames["rx"][i]),
                channel="vcan0",
            )
        )
    return out


def verify_generators(workdir: Path, seed: int) -> tuple[Path, Path]:
    """Check the fast writers against python-can's on a sample; return the sample files (for warm-up)."""
    frames = make_frames(SAMPLE_FRAMES, seed)
    ours_log, ref_log = workdir / "sample.log", workdir / "sample-python-can.log"
    us = START_US + np.cumsum(frames["dt_us"])
    ours_log.write_bytes(candump_bytes(frames, us))
    with can.CanutilsLogWriter(ref_log) as w:  # timestamps as python-can reads them from our text
        for msg in messages(frames, np.array([float(f"{u // 10**6}.{u % 10**6:06d}") for u in us])):
            w.on_message_received(msg)
    if ours_log.read_bytes() != ref_log.read_bytes():
        raise SystemExit("generated .log differs from python-can's CanutilsLogWriter output")
    ours_blf, ref_blf = workdir / "sample.blf", workdir / "sample-python-can.blf"
    ts = blf_timestamps(frames, START_US / 1e6)
    writer = BlfFileWriter(ours_blf)
    writer.add(frames, ts)
    writer.close()
    with can.BLFWriter(ref_blf) as w:
        for msg in messages(frames, ts):
            msg.channel = 0  # BLF channels are numbers (python-can writes channel + 1)
            w.on_message_received(msg)
    if ours_blf.read_bytes() != ref_blf.read_bytes():
        raise SystemExit("generated .blf differs from python-can's BLFWriter output")
    return ours_log, ours_blf


# ------------------------------------------------------------------------------------------- measurement


def child(mode: str, path: str, limit: int, warmup: str) -> None:
    """Run one measurement in this (fresh) process and print it as JSON."""
    from dad_hil.logs.frames import iter_chunks

    if mode == "ours":
        for _ in iter_chunks(warmup):  # load the numba kernels from the cache (or compile them)
            pass
    before = reset_peak_rss()
    wall, cpu = time.perf_counter(), time.process_time()
    frames = 0
    if mode == "ours":
        for chunk in iter_chunks(path):
            frames += len(chunk)
    elif mode == "python-can":
        for _ in islice(can.LogReader(path), limit):
            frames += 1
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    print(json.dumps({"frames": frames, "wall": wall, "cpu": cpu, "before": before, "peak": peak_rss()}))


def _status(field: str) -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def reset_peak_rss() -> int:
    """Current RSS in bytes; on Linux also resets the peak to it, so peak_rss() covers what follows."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # "5": reset the peak RSS (VmHWM) to the current RSS
    except OSError:
        pass
    return _status("VmRSS") or peak_rss()


def peak_rss() -> int:
    """Peak resident memory of this process in bytes.

    VmHWM (Linux) is the high-water mark of this process's own address space. getrusage's ru_maxrss
    would do, but Linux carries the parent's figure across fork+exec, so a child started by a parent
    that has just generated a large log would report the parent's peak; nor can it be reset.
    """
    return _status("VmHWM") or resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # KiB on Linux


def measure(mode: str, path: Path, limit: int, warmup: Path) -> dict[str, float]:
    args = [sys.executable, __file__, "--child", mode, str(path), str(limit), str(warmup)]
    repo = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [repo, os.environ.get("PYTHONPATH")])))
    done = subprocess.run(args, capture_output=True, text=True, env=env)
    if done.returncode:
        raise SystemExit(f"{mode} measurement failed:\n{done.stderr}")
    return dict(json.loads(done.stdout.strip().splitlines()[-1]))


def bench(fmt: str, n: int, ref_frames: int, workdir: Path, warmup: Path, seed: int) -> None:
    path = workdir / f"bench.{fmt}"
    t0 = time.perf_counter()
    (write_candump if fmt == "log" else write_blf)(path, n, seed)
    size = path.stat().st_size
    took = time.perf_counter() - t0
    print(f"\n.{fmt}: {n:,} frames, {size / 2**20:,.0f} MiB, written in {took:.1f} s ({path})")
    base = measure("import-only", path, 0, warmup)
    ours = measure("ours", path, 0, warmup)
    ref = measure("python-can", path, ref_frames, warmup)
    if ours["frames"] != n:
        raise SystemExit(f"iter_chunks read {ours['frames']} frames, expected {n}")
    rate = {k: r["frames"] / r["wall"] for k, r in (("ours", ours), ("ref", ref))}
    mib = 2**20
    print(
        f"{'reader':<34}{'frames':>12}{'wall s':>8}{'cpu s':>8}{'M fr/s':>8}{'RSS MiB before':>16}{'peak':>6}"
    )
    for name, r in (
        ("(imports only)", base),
        ("dad_hil iter_chunks (whole file)", ours),
        ("python-can LogReader (prefix)", ref),
    ):
        speed = f"{r['frames'] / r['wall'] / 1e6:>8.2f}" if r["frames"] else f"{'':>8}"
        print(
            f"{name:<34}{r['frames']:>12,}{r['wall']:>8.2f}{r['cpu']:>8.2f}{speed}"
            f"{r['before'] / mib:>16.0f}{r['peak'] / mib:>6.0f}"
        )
    print(f"memory added by the read: ours {(ours['peak'] - ours['before']) / mib:.0f} MiB, "
          f"python-can {(ref['peak'] - ref['before']) / mib:.0f} MiB")  # fmt: skip
    cpu_ratio = (ours["frames"] / ours["cpu"]) / (ref["frames"] / ref["cpu"])
    print(f"speed-up: {rate['ours'] / rate['ref']:.1f}x wall, {cpu_ratio:.1f}x CPU time per frame")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=10_000_000, help="frames in the generated log")
    parser.add_argument("--format", choices=["log", "blf", "both"], default="both")
    parser.add_argument("--ref-frames", type=int, default=1_000_000, help="prefix python-can reads")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--dir", type=Path, default=None, help="where to write the logs (default: a temp dir)"
    )
    parser.add_argument("--keep", action="store_true", help="keep the generated logs")
    parser.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        mode, path, limit, warmup = args.child
        child(mode, path, int(limit), warmup)
        return
    workdir = Path(tempfile.mkdtemp(prefix="bench_log_read_", dir=args.dir))
    try:
        versions = f"python-can {can.__version__}, numpy {np.__version__}, numba {numba.__version__}"
        load = os.getloadavg()[0]
        print(f"python {sys.version.split()[0]}, {versions}, {os.cpu_count()} CPUs, load {load:.2f}")
        sample_log, sample_blf = verify_generators(workdir, args.seed)
        print(f"generated files are byte-identical to python-can's writers' ({SAMPLE_FRAMES:,}-frame sample)")
        for fmt in ("log", "blf") if args.format == "both" else (args.format,):
            bench(
                fmt,
                args.frames,
                min(args.ref_frames, args.frames),
                workdir,
                sample_log if fmt == "log" else sample_blf,
                args.seed,
            )
    finally:
        if not args.keep:
            shutil.rmtree(workdir, ignore_errors=True)


if __name__ == "__main__":
    main()
