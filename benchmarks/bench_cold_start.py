"""Cold vs warm start of ``dad-hil run``, ``simulate`` and ``analyze``: what the first command after
an install costs (every numba kernel compiled) against the same command with the kernel cache warm.

Run: ``.venv/bin/python benchmarks/bench_cold_start.py [--n 1] [--seconds 2]``. For each repeat a
fresh, empty cache folder (``XDG_CACHE_HOME`` pointing at a new temporary folder, ``NUMBA_CACHE_DIR``
unset, so :mod:`dad_hil.jit` caches there) per command: it runs once cold, then once warm in the
same folder; each in a fresh process, wall time from start to exit. ``run`` is a real-time run against
the embedded emulator, ``simulate`` an offline run, ``analyze`` the decode of a ``.blf`` recorded
once beforehand. Also says whether the cold start printed the "compiling numeric kernels" line.
Prints a table of best and median seconds and the cold/warm ratio. A measurement, not a test:
nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _argv() -> list[str]:
    script = Path(sys.executable).with_name("dad-hil")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "dad_hil"]


def _env(cache: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "DAD_HIL_NO_JIT")}
    env["XDG_CACHE_HOME"] = str(cache)
    return env


def _timed(args: list[str], env: dict[str, str], cwd: Path) -> tuple[float, str]:
    """Wall seconds of one command and its stderr; a failing command stops the benchmark."""
    t0 = time.perf_counter()
    out = subprocess.run([*_argv(), *args], env=env, cwd=cwd, capture_output=True, text=True, timeout=1200)
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        sys.exit(f"bench_cold_start: {' '.join(args)} failed ({out.returncode}): {out.stderr.strip()[-400:]}")
    return wall, out.stderr


def _commands(seconds: float, log: Path) -> dict[str, list[str]]:
    return {
        "run": ["run", "--duration", f"{seconds:g}", "--json", "--quiet"],
        "simulate": ["simulate", "--duration", f"{seconds:g}", "--no-plots", "--json", "--out", "sim"],
        "analyze": ["analyze", str(log), "--json"],
    }


def main() -> None:
    """Measure and print."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--n", type=int, default=1, help="repeats, each with a fresh empty cache (default: 1)")
    ap.add_argument("--seconds", type=float, default=2.0, help="rig seconds per run/simulate (default: 2)")
    args = ap.parse_args()
    times: dict[str, dict[str, list[float]]] = {}
    said: dict[str, bool] = {}
    with tempfile.TemporaryDirectory(prefix="dad-hil-bench-cold-") as tmp:
        root = Path(tmp)
        log = root / "rec.blf"
        # The log to analyze, recorded with a cache of its own (not timed).
        _timed(["run", "--lockstep", "--duration", f"{args.seconds:g}", "--log", str(log), "--json"],
               _env(root / "cache-log"), root)  # fmt: skip
        for i in range(args.n):
            for name, cmd in _commands(args.seconds, log).items():
                env = _env(root / f"cache-{i}-{name}")  # each command cold on its own
                work = root / f"work-{i}-{name}"
                work.mkdir()
                cold, err = _timed(cmd, env, work)
                said[name] = said.get(name, True) and "compiling numeric kernels" in err
                warm, _ = _timed(cmd, env, work)
                times.setdefault(name, {"cold": [], "warm": []})
                times[name]["cold"].append(cold)
                times[name]["warm"].append(warm)
    print(f"cold vs warm start, {args.n} repeat(s), {args.seconds:g} s runs; wall seconds (best / median)")
    print(f"{'command':<10}{'cold':>18}{'warm':>18}{'cold/warm':>11}  compiling line on cold start")
    for name, t in times.items():
        cb, cm = min(t["cold"]), statistics.median(t["cold"])
        wb, wm = min(t["warm"]), statistics.median(t["warm"])
        print(
            f"{name:<10}{cb:>8.2f} / {cm:<7.2f}{wb:>8.2f} / {wm:<7.2f}{cm / wm:>10.1f}x  {'yes' if said[name] else 'no'}"
        )


if __name__ == "__main__":
    main()
