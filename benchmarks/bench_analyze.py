"""Benchmark: ``dad-hil analyze`` (file → metrics) against python-can's LogReader + cantools doing the same job.

Generates a realistic control log of N frames (default 10 M: a 1 kHz run of ~33 min with SYNC,
2 FEEDBACK and 2 SETPOINT frames per cycle, STATUS heartbeats every 100 ms, 0.1 % overruns that
skip 1-3 cycles, 0.05 % missed feedback, µs jitter) as candump ``.log`` text and Vector ``.blf``,
synthesized with numpy and written in bulk by the byte-exact formatters of
``benchmarks/bench_log_read.py``; the payload bits come from the DBC's signal layouts. Before
timing, a 20 000-frame sample of each file is read back through python-can's ``LogReader`` and must
equal the synthesized frames, and both pipelines must give the same metrics on a 1 M-frame prefix.

Measured, each in a fresh child process (its own peak RSS, VmHWM):

* **decode stage**: chunks already in memory → named signals of every message (physical values),
  and decode + per-cycle reconstruction;
* **end to end, ours**: ``analyze_one(path, cfg)`` -- what ``dad-hil analyze LOG`` runs -- on the
  whole file: read, decode, rebuild cycles, compute the metrics;
* **end to end, python-can + cantools**: ``can.LogReader`` + ``Database.decode_message`` per frame +
  the same cycle rules in Python + ``compute_metrics``, on the 1 M-frame prefix file (its per-frame
  cost is flat, so a prefix gives its rate; it is said so in the table);
* optionally (``--parallel``) both full files at once with ``--jobs 2``;
* ``--rss N1,N2,...``: only ``analyze_one`` on ``.blf`` logs of each size, to show that the memory
  does not grow with the log: peak RSS (VmHWM, which also counts the page-cache pages of the
  memmapped series while they are mapped -- evictable, the kernel drops them under pressure) and
  the peak of the process's own anonymous memory (RssAnon, sampled every 5 ms), i.e. what the
  analysis really holds. ``--code DIR`` runs the measured child on another checkout (before/after).

Usage::

    python benchmarks/bench_analyze.py                     # 10 M frames, .log and .blf
    python benchmarks/bench_analyze.py --frames 2000000    # quicker
    python benchmarks/bench_analyze.py --rss 10000000,50000000   # memory against log length

CPU seconds are given next to wall seconds: on a shared machine the CPU time is the per-core cost.
A measurement, not a test: nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from itertools import islice
from pathlib import Path
from typing import Any

import can
import numpy as np

REPO = Path(__file__).resolve().parents[1]
SAMPLE = 20_000
PREFIX_FRAMES = 1_000_000
BATCH_CYCLES = 200_000
STATUS_EVERY = 100  # cycles between STATUS heartbeats (100 ms at 1 kHz)
P_OVERRUN = 1e-3  # probability that a cycle is followed by 1-3 skipped ones
P_MISS = 5e-4  # probability that drive 2's feedback is missing in a cycle
SLOT_OFFSET_S = (0.0, 120e-6, 150e-6, 300e-6, 330e-6, 400e-6, 420e-6)  # SYNC FB1 FB2 SP1 SP2 ST1 ST2


def _load_formatters() -> Any:
    """The byte-exact candump/BLF bulk writers of bench_log_read.py (checked there against python-can)."""
    spec = importlib.util.spec_from_file_location("bench_log_read", REPO / "benchmarks" / "bench_log_read.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    # registered under its name: numba's on-disk cache re-imports the module of a cached kernel
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


# --------------------------------------------------------------------------------------------- generator


def _encode(layout: Any, values: dict[str, np.ndarray]) -> np.ndarray:
    """Pack raw signal values into 64-bit little-endian words with the DBC's start bits and lengths."""
    word = np.zeros(len(next(iter(values.values()))), np.uint64)
    for sig in layout.signals:
        raw = values[sig.name].astype(np.int64) & ((1 << sig.length) - 1)
        word |= raw.astype(np.uint64) << np.uint64(sig.start)
    return word


def synth(
    decoder: Any, first_k: int, n_cycles: int, t0: float, period: float, seed: int
) -> dict[str, np.ndarray]:
    """Frames of ``n_cycles`` cycles starting at cycle index ``first_k`` (a pendulum settling into a
    small limit cycle; drive and anti-drive currents; encoder counts that wrap on the wire)."""
    from dad_hil.wire.protocol import MessageKind

    rng = np.random.default_rng(seed)
    skip = np.where(rng.random(n_cycles) < P_OVERRUN, rng.integers(1, 4, n_cycles), 0)
    k = first_k + np.arange(n_cycles) + np.concatenate(([0], np.cumsum(skip)[:-1]))
    t = k * period
    theta = 0.1 * np.exp(-t / 1.5) + 0.002 * np.sin(2 * np.pi * 0.05 * t)
    load = np.round(theta * 4000 / (2 * np.pi)).astype(np.int64)
    motor1 = np.round(theta * 66 * 4096 / (2 * np.pi) + 150).astype(np.int64) + rng.integers(-2, 3, n_cycles)
    motor2 = np.round(theta * 66 * 4096 / (2 * np.pi) - 150).astype(np.int64) + rng.integers(-2, 3, n_cycles)
    i1 = np.clip(np.round(65 + 40 * np.sin(2 * np.pi * 0.05 * t) + rng.normal(0, 3, n_cycles)), 0, 3000)
    i2 = np.clip(np.round(-65 + 40 * np.sin(2 * np.pi * 0.05 * t) + rng.normal(0, 3, n_cycles)), -3000, 0)
    m1 = i1 + rng.integers(-4, 5, n_cycles)
    m2 = i2 + rng.integers(-4, 5, n_cycles)
    cyc = k & 0xF
    n1, n2 = decoder.proto.node_ids
    lay = {
        "sync": decoder.layout(MessageKind.SYNC),
        "fb1": decoder.layout(MessageKind.FEEDBACK, n1),
        "fb2": decoder.layout(MessageKind.FEEDBACK, n2),
        "sp1": decoder.layout(MessageKind.SETPOINT, n1),
        "sp2": decoder.layout(MessageKind.SETPOINT, n2),
        "st1": decoder.layout(MessageKind.STATUS, n1),
        "st2": decoder.layout(MessageKind.STATUS, n2),
    }
    enabled = np.ones(n_cycles, np.int64)
    zeros = np.zeros(n_cycles, np.int64)
    words = [
        _encode(lay["sync"], {"counter": k & 0xFF}),
        _encode(lay["fb1"], {"load_position": load, "motor_position": motor1, "current_measured": m1,
                             "cycle": cyc, "state": enabled}),
        _encode(lay["fb2"], {"load_position": load, "motor_position": motor2, "current_measured": m2,
                             "cycle": cyc, "state": enabled}),
        _encode(lay["sp1"], {"current_setpoint": i1, "cycle": cyc}),
        _encode(lay["sp2"], {"current_setpoint": i2, "cycle": cyc}),
        _encode(lay["st1"], {"state": enabled, "fault_code": zeros, "rx_errors": zeros}),
        _encode(lay["st2"], {"state": enabled, "fault_code": zeros, "rx_errors": zeros}),
    ]  # fmt: skip
    names = ("sync", "fb1", "fb2", "sp1", "sp2", "st1", "st2")
    present = np.ones((n_cycles, 7), bool)
    present[:, 2] = rng.random(n_cycles) >= P_MISS
    present[:, 5:] = (k % STATUS_EVERY == 0)[:, None]
    cyc_idx, slot = np.nonzero(present)  # row-major: cycle by cycle, slots in bus order
    ids = np.array([lay[n].frame_id for n in names], np.uint32)
    dlcs = np.array([lay[n].dlc for n in names], np.uint8)
    word = np.stack(words, axis=1)[cyc_idx, slot]
    jitter = rng.normal(0, 5e-6, len(slot))
    ts = t0 + t[cyc_idx] + np.asarray(SLOT_OFFSET_S)[slot] + np.abs(jitter)
    data = word.astype("<u8").view(np.uint8).reshape(-1, 8).copy()
    dlc = dlcs[slot]
    data[np.arange(8)[None, :] >= dlc[:, None]] = 0
    return {
        "kind": np.zeros(len(slot), np.uint8),  # bench_log_read: 0 = standard data frame
        "arb": ids[slot],
        "dlc": dlc,
        "data": data,
        "rx": np.ones(len(slot), bool),
        "ts": ts,
        "next_k": int(k[-1]) + 1 + int(skip[-1]),
    }


def generate(decoder: Any, period: float, n_frames: int, log_path: Path, blf_path: Path, seed: int) -> None:
    """Write ``n_frames`` (a few more: whole cycles) to both files, batch by batch."""
    fmt = _load_formatters()
    blf = fmt.BlfFileWriter(blf_path)
    t0 = fmt.START_US / 1e6
    k = 0
    written = 0
    with open(log_path, "wb") as log:
        while written < n_frames:
            cycles = min(BATCH_CYCLES, max(1, math.ceil((n_frames - written) / 5.02)))
            f = synth(decoder, k, cycles, t0, period, seed + k)
            k = int(f["next_k"])
            us = np.round(f["ts"] * 1e6).astype(np.int64)
            log.write(fmt.candump_bytes(f, us))
            blf.add(f, us / 1e6)  # the same (µs) timestamps in both files
            written += len(us)
    blf.close()


def write_prefix(src: Path, dst: Path, n: int) -> None:
    """The first ``n`` frames of a log, written by python-can's writer for the suffix."""
    with can.LogReader(str(src)) as reader, can.Logger(str(dst)) as writer:
        for msg in islice(reader, n):
            writer.on_message_received(msg)


def verify_sample(decoder: Any, period: float, workdir: Path, seed: int) -> None:
    """Generated files must read back through python-can exactly as synthesized."""
    log, blf = workdir / "sample.log", workdir / "sample.blf"
    generate(decoder, period, SAMPLE, log, blf, seed)
    f = synth(
        decoder,
        0,
        min(BATCH_CYCLES, math.ceil(SAMPLE / 5.02)),
        _load_formatters().START_US / 1e6,
        period,
        seed,
    )
    for path in (log, blf):
        with can.LogReader(str(path)) as reader:
            msgs = list(reader)
        if len(msgs) != len(f["arb"]):
            raise SystemExit(f"{path}: python-can read {len(msgs)} frames, {len(f['arb'])} generated")
        for i, m in enumerate(msgs):
            want = bytes(f["data"][i, : f["dlc"][i]])
            if (
                m.arbitration_id != f["arb"][i]
                or bytes(m.data) != want
                or abs(m.timestamp - f["ts"][i]) > 2e-6
            ):
                raise SystemExit(f"{path}: frame {i} differs from the generated one: {m}")
    print(f"sample of {len(f['arb'])} frames reads back through python-can as generated (.log and .blf)")


# ------------------------------------------------------------------------------------- the two pipelines


def baseline(path: str, cfg: Any) -> tuple[int, dict[str, Any]]:
    """python-can LogReader + cantools decode_message per frame + the cycle rules in Python + metrics.

    Returns (frames read, metrics)."""
    from dad_hil.control.reference import make_reference_params, reference
    from dad_hil.results.metrics import MetricSpec, compute_metrics
    from dad_hil.wire.protocol import MessageKind, Protocol

    proto = Protocol.from_config(cfg)
    db = proto.database
    n1, n2 = proto.node_ids
    sync_id = proto.frame_id(MessageKind.SYNC)
    fb_ids = {proto.frame_id(MessageKind.FEEDBACK, n): j for j, n in enumerate((n1, n2))}
    sp_ids = {proto.frame_id(MessageKind.SETPOINT, n): j for j, n in enumerate((n1, n2))}
    lengths = {m.frame_id: m.length for m in db.messages}
    period = cfg.control.period_s
    q = make_reference_params(cfg.control.reference)
    rad = 2.0 * math.pi / float(cfg.rig.sensors.load_encoder_cpr)
    unw_l = [proto.load_unwrapper(), proto.load_unwrapper()]
    unw_m = [proto.motor_unwrapper(), proto.motor_unwrapper()]
    rows: list[tuple[float, ...]] = []
    state: dict[str, Any] = {"k": None}
    held: dict[str, Any] = {
        "u": [0.0, 0.0],
        "im": [0.0, 0.0],
        "motor": [0, 0],
        "law_k": -1,
        "theta": 0,
        "load0": 0,
    }

    def close(final: bool) -> None:
        if state["k"] is None:
            return
        n_sp = sum(v is not None for v in state["sp"])
        if (final and n_sp < 2) or n_sp == 0:
            return
        for j in range(2):
            fb = state["fb"][j]
            if fb is not None:
                lc = unw_l[j].update(fb["load_position"])
                held["motor"][j] = unw_m[j].update(fb["motor_position"])
                held["im"][j] = fb["current_measured"]
                if j == 0:
                    held["load0"] = lc
            if state["sp"][j] is not None:
                held["u"][j] = state["sp"][j]
        if state["fb"][0] is not None and state["fb"][1] is not None:
            held["law_k"], held["theta"] = state["k"], held["load0"]
        lk = held["law_k"]
        r = reference(q, lk * period)[0] if lk >= 0 else 0.0
        th = held["theta"] * rad if lk >= 0 else 0.0
        rows.append((state["k"] * period, r, th, *held["u"], *held["im"], *map(float, held["motor"])))

    frames = 0
    with can.LogReader(path) as reader:
        for msg in reader:
            frames += 1
            if msg.is_error_frame or msg.is_extended_id or msg.is_remote_frame:
                continue
            fid = msg.arbitration_id
            if lengths.get(fid) != len(msg.data):
                continue
            sig: Any = db.decode_message(fid, bytes(msg.data), decode_choices=False)
            if fid == sync_id:
                c = int(sig["counter"])
                if state["k"] is None:
                    k = c
                else:
                    dk = (c - state["counter"]) % 256
                    elapsed = (msg.timestamp - state["ts"]) / period
                    wraps = math.floor((elapsed - dk) / 256 + 0.5) if elapsed - dk > 128 else 0
                    if dk == 0 and wraps == 0:
                        continue
                    close(False)
                    k = state["k"] + dk + 256 * wraps
                state.update(k=k, counter=c, ts=msg.timestamp, fb=[None, None], sp=[None, None], window=True)
            elif state["k"] is None:
                continue
            elif fid in fb_ids:
                j = fb_ids[fid]
                if sig["cycle"] == state["k"] & 0xF and state["window"] and None in state["fb"]:
                    state["fb"][j] = sig
            elif fid in sp_ids:
                j = sp_ids[fid]
                if sig["cycle"] == state["k"] & 0xF:
                    if state["sp"][j] is None:
                        state["sp"][j] = sig["current_setpoint"]
                    state["window"] = False
    close(True)
    arr = np.array(rows)
    names = ("t", "r", "theta", "i1_cmd", "i2_cmd", "i1_meas", "i2_meas", "motor1_counts", "motor2_counts")
    series = {n: arr[:, i] for i, n in enumerate(names)}
    return frames, compute_metrics(series, MetricSpec.from_config(cfg, None, proto.current_lsb_a))


def child(mode: str, path: str, extra: str) -> None:
    """One measurement in this fresh process, printed as JSON."""
    from dad_hil.config import load_config
    from dad_hil.logs.analysis import analyze_logs, analyze_one
    from dad_hil.logs.cycles import CycleBuilder
    from dad_hil.logs.decode import VectorDecoder
    from dad_hil.logs.frames import iter_chunks
    from dad_hil.wire.protocol import Protocol

    fmt = _load_formatters()
    cfg = load_config()
    for sample in (Path(extra).with_suffix(".log"), Path(extra).with_suffix(".blf")):
        analyze_one(str(sample), cfg)  # load the numba kernels from their cache (or compile them)
    chunks = list(iter_chunks(path)) if mode in ("decode", "decode+cycles") else []
    anon = _AnonSampler()
    before = fmt.reset_peak_rss()
    anon.start()
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    wall, cpu = time.perf_counter(), time.process_time()
    frames = 0
    result: Any = None
    if mode == "decode":
        dec = VectorDecoder(Protocol.from_config(cfg))
        for c in chunks:
            for dm in dec.decode(c).messages.values():
                dm.named_signals()
            frames += len(c)
    elif mode == "decode+cycles":
        dec = VectorDecoder(Protocol.from_config(cfg))
        builder = CycleBuilder(dec, cfg.control.period_s)
        for c in chunks:
            builder.feed(dec.decode(c))
            frames += len(c)
        builder.finish()
    elif mode == "ours":
        result = analyze_one(path, cfg)
        frames = result["log"]["frames"]
    elif mode == "baseline":
        frames, result = baseline(path, cfg)
    elif mode == "parallel":
        paths = path.split(os.pathsep)
        result = analyze_logs(paths, cfg, jobs=len(paths))
        frames = sum(r["log"]["frames"] for r in result)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    peak = fmt.peak_rss()
    anon_before, anon_peak = anon.stop()
    if mode == "parallel":  # the work ran in worker processes: their CPU time, the largest one's peak
        done = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu += (done.ru_utime + done.ru_stime) - (kids.ru_utime + kids.ru_stime)
        peak = max(peak, done.ru_maxrss * 1024)
    metrics = None
    if isinstance(result, dict):
        from dad_hil.results.metrics import METRIC_KEYS

        metrics = {k: result[k] for k in METRIC_KEYS}
    print(json.dumps({"frames": frames, "wall": wall, "cpu": cpu, "before": before, "peak": peak,
                      "anon_before": anon_before, "anon_peak": anon_peak, "metrics": metrics}))  # fmt: skip


class _AnonSampler:
    """Peak of this process's anonymous resident memory (RssAnon), sampled from a thread.

    VmHWM counts file-backed pages too (a memmap's page cache while it is mapped); RssAnon is what
    the process itself holds, but Linux keeps no high-water mark of it, hence the sampling.
    """

    def __init__(self, every_s: float = 0.005) -> None:
        import threading

        self.every_s = every_s
        self.first = self.peak = _rss_anon()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.every_s):
            self.peak = max(self.peak, _rss_anon())

    def start(self) -> None:
        self.first = self.peak = _rss_anon()
        self._thread.start()

    def stop(self) -> tuple[int, int]:
        self._stop.set()
        self._thread.join()
        return self.first, max(self.peak, _rss_anon())


def _rss_anon() -> int:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("RssAnon:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


CODE = REPO
"""The checkout whose dad_hil the measured child imports (``--code``)."""


def measure(mode: str, path: Path | str, extra: Path) -> dict[str, Any]:
    args = [sys.executable, __file__, "--child", mode, str(path), str(extra)]
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(CODE), os.environ.get("PYTHONPATH")]))
    )
    done = subprocess.run(args, capture_output=True, text=True, env=env)
    if done.returncode:
        raise SystemExit(f"{mode} measurement failed:\n{done.stderr}")
    return dict(json.loads(done.stdout.strip().splitlines()[-1]))


def same_metrics(a: dict[str, Any], b: dict[str, Any]) -> bool:
    for k, v in a.items():
        w = b[k]
        if isinstance(v, list):
            if not all(math.isclose(x, y, rel_tol=1e-9, abs_tol=1e-12) for x, y in zip(v, w, strict=True)):
                return False
        elif isinstance(v, float) and isinstance(w, float):
            if not math.isclose(v, w, rel_tol=1e-9, abs_tol=1e-12):
                return False
        elif v != w:
            return False
    return True


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10_000_000, help="frames in the generated log")
    ap.add_argument("--format", choices=("log", "blf", "both"), default="both")
    ap.add_argument("--parallel", action="store_true", help="also analyse both files at once with --jobs 2")
    ap.add_argument("--keep", metavar="DIR", help="write the files here and keep them")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument(
        "--rss", metavar="N1,N2", help="only peak memory of analyze_one on .blf logs of these sizes"
    )
    ap.add_argument("--code", metavar="DIR", help="checkout the measured child imports dad_hil from")
    ap.add_argument("--child", nargs=3, metavar=("MODE", "PATH", "EXTRA"), help=argparse.SUPPRESS)
    global CODE
    args = ap.parse_args()
    if args.child:
        child(*args.child)
        return
    if args.code:
        CODE = Path(args.code).resolve()
    if args.rss:
        rss_table([int(x) for x in args.rss.split(",")], args.seed, args.keep)
        return

    from dad_hil.config import load_config
    from dad_hil.logs.decode import VectorDecoder
    from dad_hil.wire.protocol import Protocol

    cfg = load_config()
    decoder = VectorDecoder(Protocol.from_config(cfg))
    period = cfg.control.period_s
    workdir = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="dad-hil-bench-"))
    workdir.mkdir(parents=True, exist_ok=True)
    try:
        verify_sample(decoder, period, workdir, args.seed)
        log, blf = workdir / "bench.log", workdir / "bench.blf"
        t0 = time.perf_counter()
        generate(decoder, period, args.frames, log, blf, args.seed)
        print(
            f"generated {args.frames:,}+ frames in {time.perf_counter() - t0:.1f} s: .log {log.stat().st_size / 2**20:,.0f}"
            f" MiB, .blf {blf.stat().st_size / 2**20:,.0f} MiB ({workdir})"
        )
        warm = workdir / "sample.log"
        base = measure("imports", warm, warm)
        mib = 2**20
        rows: list[tuple[str, dict[str, Any]]] = [("(imports only)", base)]
        fmts = ("log", "blf") if args.format == "both" else (args.format,)
        speed: dict[str, dict[str, float]] = {}
        for fmt in fmts:
            path = log if fmt == "log" else blf
            prefix = workdir / f"prefix.{fmt}"
            write_prefix(path, prefix, min(PREFIX_FRAMES, args.frames))
            ours_prefix = measure("ours", prefix, warm)
            ref = measure("baseline", prefix, warm)
            agree = same_metrics(ours_prefix["metrics"], ref["metrics"])
            print(f".{fmt}: metrics of the 1 M-frame prefix, ours vs python-can + cantools: "
                  f"{'identical' if agree else 'DIFFERENT'}")  # fmt: skip
            if fmt == "log":
                rows.append(("decode stage: in memory → named signals", measure("decode", path, warm)))
                rows.append(("decode + cycle reconstruction", measure("decode+cycles", path, warm)))
            ours = measure("ours", path, warm)
            rows.append((f"ours .{fmt}: file → metrics (whole file)", ours))
            rows.append((f"ours .{fmt}: file → metrics (1 M prefix)", ours_prefix))
            rows.append((f"python-can+cantools .{fmt} (1 M prefix)", ref))
            speed[fmt] = {"ours": ours["frames"] / ours["wall"], "ref": ref["frames"] / ref["wall"],
                          "ours_cpu": ours["frames"] / ours["cpu"], "ref_cpu": ref["frames"] / ref["cpu"]}  # fmt: skip
        if args.parallel and len(fmts) == 2:
            rows.append(
                (
                    "ours .log + .blf, --jobs 2 (peak: 1 worker)",
                    measure("parallel", f"{log}{os.pathsep}{blf}", warm),
                )
            )
        print(f"\n{'stage':<44}{'frames':>12}{'wall s':>8}{'cpu s':>8}{'M fr/s':>8}{'M fr/cpu-s':>11}"
              f"{'RSS MiB':>9}{'peak':>7}{'added':>7}")  # fmt: skip
        for name, r in rows:
            rate = f"{r['frames'] / r['wall'] / 1e6:>8.2f}" if r["frames"] else f"{'':>8}"
            crate = f"{r['frames'] / r['cpu'] / 1e6:>11.2f}" if r["frames"] and r["cpu"] > 0 else f"{'':>11}"
            print(f"{name:<44}{r['frames']:>12,}{r['wall']:>8.2f}{r['cpu']:>8.2f}{rate}{crate}"
                  f"{r['before'] / mib:>9.0f}{r['peak'] / mib:>7.0f}{(r['peak'] - r['before']) / mib:>7.0f}")  # fmt: skip
        for fmt, s in speed.items():
            print(f".{fmt}: end to end {s['ours'] / 1e6:.2f} M frames/s wall ({s['ours_cpu'] / 1e6:.2f} per CPU-s),"
                  f" {s['ours'] / s['ref']:.1f}× python-can + cantools ({s['ours_cpu'] / s['ref_cpu']:.1f}× in CPU time)")  # fmt: skip
        print(
            "'added' = peak RSS minus the RSS before the timed part (decode rows: the chunks are in memory before)."
        )
    finally:
        if not args.keep:
            shutil.rmtree(workdir, ignore_errors=True)


def rss_table(sizes: list[int], seed: int, keep: str | None) -> None:
    """Peak memory of ``analyze_one`` against the log's length (each in a fresh process)."""
    from dad_hil.config import load_config
    from dad_hil.logs.decode import VectorDecoder
    from dad_hil.wire.protocol import Protocol

    cfg = load_config()
    decoder = VectorDecoder(Protocol.from_config(cfg))
    period = cfg.control.period_s
    workdir = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="dad-hil-bench-"))
    workdir.mkdir(parents=True, exist_ok=True)
    mib = 2**20
    try:
        verify_sample(decoder, period, workdir, seed)
        warm = workdir / "sample.log"
        print(f"code: {CODE}")
        print(
            f"{'frames':>12}{'cycles':>12}{'wall s':>8}{'VmHWM MiB':>11}{'added':>7}{'RssAnon peak':>14}{'added':>7}"
        )
        for n in sizes:
            log, blf = workdir / f"rss{n}.log", workdir / f"rss{n}.blf"
            if not blf.exists():
                generate(decoder, period, n, log, blf, seed)
                log.unlink()  # only the .blf is measured
            r = measure("ours", blf, warm)
            cycles = r["metrics"]["cycles"] if r["metrics"] else 0
            print(f"{r['frames']:>12,}{cycles:>12,}{r['wall']:>8.1f}{r['peak'] / mib:>11.0f}"
                  f"{(r['peak'] - r['before']) / mib:>7.0f}{r['anon_peak'] / mib:>14.0f}"
                  f"{(r['anon_peak'] - r['anon_before']) / mib:>7.0f}")  # fmt: skip
            if not keep:
                blf.unlink()
    finally:
        if not keep:
            shutil.rmtree(workdir, ignore_errors=True)


if __name__ == "__main__":
    main()
