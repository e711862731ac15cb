"""Wall time of a ``dad-hil`` start that only prints: ``dad-hil --help`` and ``dad-hil --version``.

Run: ``python benchmarks/bench_cli.py [--n 20]``. Starts the console script next to this
interpreter (``python -m dad_hil`` where there is none) ``n`` times per command, each in a fresh
process with its output discarded, and prints the best and the median wall time (the best is the
least disturbed by the VM's steal time), plus which of numba, matplotlib and cantools the
``--help`` process imported. A measurement, not a test: nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

HEAVY = ("numba", "matplotlib", "cantools")

# Runs the CLI as the console script does, then reports which heavy packages got imported.
_PROBE = """\
import sys
from dad_hil.cli import main
try:
    main(sys.argv[1:])
except SystemExit:
    pass
print(",".join(m for m in {heavy!r} if m in sys.modules), file=sys.stderr)
"""


def _argv() -> list[str]:
    script = Path(sys.executable).with_name("dad-hil")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "dad_hil"]


def _times(argv: list[str], n: int) -> list[float]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
        out.append(time.perf_counter() - t0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20, help="process starts per command")
    n = ap.parse_args().n
    base = _argv()
    for extra in (["--help"], ["--version"]):
        ts = _times([*base, *extra], n)
        print(
            f"{' '.join(['dad-hil', *extra]):<18} best {min(ts) * 1e3:7.1f} ms   "
            f"median {statistics.median(ts) * 1e3:7.1f} ms   ({n} starts)"
        )
    probe = subprocess.run(
        [sys.executable, "-c", _PROBE.format(heavy=HEAVY), "--help"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        check=True,
    )
    imported = probe.stderr.strip().splitlines()[-1] if probe.stderr.strip() else ""
    print(f"dad-hil --help imports: {imported or 'none of ' + ', '.join(HEAVY)}")


if __name__ == "__main__":
    main()
