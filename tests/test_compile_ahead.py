"""Cold start: the law compiled ahead in a child process, and a kernel cache that survives a reinstall.

On an empty kernel cache ``dad-hil run`` and ``simulate`` start ``python -m dad_hil.compile_ahead``
for the control law while they compile the physics themselves (:mod:`dad_hil.compile_ahead`).
Checked here, each in fresh interpreters with an empty cache folder of its own (the folder is
chosen once, at import): the child really compiled the law and this process loaded it from the
cache instead of compiling it (numba's own per-signature hit/miss counters); a warm cache starts
no child; a failing child leaves the kernel to compile here; results are bit for bit those of
the same command with the child turned off (``DAD_HIL_NO_COMPILE_AHEAD=1``); and a copy of the
packages in another place (a reinstall) loads what the first copy compiled.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent

# In the child: optionally start the compile-ahead (or one with the given warm-ups), join it,
# then warm the law up here and report numba's cache counters for control_step.
_PROBE = r"""
import json, sys
from dad_hil import compile_ahead
from dad_hil.control import law
mode = sys.argv[1]
ahead = None
if mode == "law":
    ahead = compile_ahead.start_law()
elif mode != "none":
    ahead = compile_ahead.start([mode], [law.control_step])
ok = ahead.wait() if ahead is not None else None
law.warm_up()
stats = law.control_step.stats
print(json.dumps({"started": ahead.started if ahead is not None else None, "ok": ok,
                  "hits": len(stats.cache_hits), "misses": len(stats.cache_misses),
                  "from": law.__file__}))
"""


def _env(cache: Path, **extra: str) -> dict[str, str]:
    drop = ("NUMBA_CACHE_DIR", "DAD_HIL_NO_JIT", "DAD_HIL_NO_COMPILE_AHEAD")
    env = {k: v for k, v in os.environ.items() if k not in drop}
    env["XDG_CACHE_HOME"] = str(cache)
    env.update(extra)
    return env


def _child(argv: list[str], cache: Path, cwd: Path, **extra: str) -> subprocess.CompletedProcess[str]:
    """``python ARGV`` in ``cwd`` with the kernel cache in ``cache``; it must succeed."""
    cwd.mkdir(parents=True, exist_ok=True)
    out = subprocess.run(
        [sys.executable, *argv],
        cwd=cwd,
        env=_env(cache, **extra),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr
    return out


def _probe(mode: str, cache: Path, cwd: Path, **extra: str) -> dict[str, Any]:
    out = _child(["-c", _PROBE, mode], cache, cwd, **extra)
    assert "Traceback" not in out.stderr, out.stderr
    report: dict[str, Any] = json.loads(out.stdout)
    report["stderr"] = out.stderr
    return report


def test_a_cold_cache_compiles_the_law_in_the_child_and_this_process_loads_it(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    cold = _probe("law", cache, tmp_path)
    assert cold["started"] is True and cold["ok"] is True
    assert (cold["hits"], cold["misses"]) == (1, 0)  # loaded from what the child compiled
    # Said once, by this process (the child is silent).
    assert cold["stderr"].count("compiling numeric kernels") == 1, cold["stderr"]
    warm = _probe("law", cache, tmp_path)
    assert warm["started"] is False and warm["ok"] is False  # warm: no child at all
    assert (warm["hits"], warm["misses"]) == (1, 0)
    assert "compiling numeric kernels" not in warm["stderr"]


def test_a_failing_child_leaves_the_law_to_compile_here(tmp_path: Path) -> None:
    failed = _probe("dad_hil.no_such_module:warm_up", tmp_path / "cache", tmp_path)
    assert failed["started"] is True and failed["ok"] is False
    assert (failed["hits"], failed["misses"]) == (0, 1)  # compiled here, and it worked


def test_no_compile_ahead_switch_starts_no_child(tmp_path: Path) -> None:
    off = _probe("law", tmp_path / "cache", tmp_path, DAD_HIL_NO_COMPILE_AHEAD="1")
    assert off["started"] is False
    assert (off["hits"], off["misses"]) == (0, 1)


def _command(args: list[str], cache: Path, cwd: Path, **extra: str) -> dict[str, Any]:
    out = _child(["-m", "dad_hil", *args], cache, cwd, **extra)
    assert out.stderr.count("compiling numeric kernels") == 1, out.stderr  # both cold, said once
    result: dict[str, Any] = json.loads(out.stdout)
    return result


def test_a_cold_lockstep_run_gives_the_same_numbers_with_and_without_the_child(tmp_path: Path) -> None:
    args = ["run", "--lockstep", "--duration", "0.5", "--json"]
    ahead = _command(args, tmp_path / "cache-a", tmp_path / "a")
    alone = _command(args, tmp_path / "cache-b", tmp_path / "b", DAD_HIL_NO_COMPILE_AHEAD="1")
    # The loop section holds wall-clock timing; everything computed from the series is exact.
    assert ahead["loop"]["stop_reason"] == alone["loop"]["stop_reason"] == "completed"
    assert ahead["loop"]["cycles"] == alone["loop"]["cycles"] > 0
    computed = sorted(set(ahead) - {"loop", "emulator"})
    assert "truth" in computed and computed == sorted(set(alone) - {"loop", "emulator"})
    assert {k: ahead[k] for k in computed} == {k: alone[k] for k in computed}


def test_a_cold_simulate_gives_the_same_numbers_with_and_without_the_child(tmp_path: Path) -> None:
    args = ["simulate", "--duration", "0.5", "--no-plots", "--json", "--out", "sim"]
    ahead = _command(args, tmp_path / "cache-a", tmp_path / "a")
    alone = _command(args, tmp_path / "cache-b", tmp_path / "b", DAD_HIL_NO_COMPILE_AHEAD="1")
    assert ahead == alone and ahead


def test_the_kernel_cache_survives_a_reinstall_to_another_place(tmp_path: Path) -> None:
    """Two copies of the packages (as two installs of one version): what the first compiled,
    the second loads, though its files are elsewhere and newer (numba alone compiled anew)."""
    for site in ("site-a", "site-b"):
        for name in ("dad_hil", "firmware_model", "config"):
            shutil.copytree(ROOT / name, tmp_path / site / name, ignore=shutil.ignore_patterns("__pycache__"))
    for path in (tmp_path / "site-b").rglob("*.py"):
        os.utime(path)  # fresh modification times, as a reinstall writes them
    cache = tmp_path / "cache"
    first = _probe("none", cache, tmp_path, PYTHONPATH=str(tmp_path / "site-a"))
    second = _probe("none", cache, tmp_path, PYTHONPATH=str(tmp_path / "site-b"))
    assert first["from"].startswith(str(tmp_path / "site-a"))
    assert second["from"].startswith(str(tmp_path / "site-b"))
    assert (first["hits"], first["misses"]) == (0, 1)
    assert (second["hits"], second["misses"]) == (1, 0)
    assert "compiling numeric kernels" not in second["stderr"]
    # Filed by package path, not by a hash of the install's folder.
    assert any((cache / "dad-hil").glob("numba-*/dad_hil/control/law.control_step-*.nbi"))


# In the child: start the compile-ahead on a cold cache and close it at once (a command that ends
# early, e.g. on a bad config); the compiling process must be gone, not left behind.
_CLOSE = r"""
import json, os
from dad_hil import compile_ahead
ahead = compile_ahead.start_law()
proc = ahead._proc
ahead.close()
try:
    os.kill(proc.pid, 0)
    alive = True
except ProcessLookupError:
    alive = False
print(json.dumps({"started": ahead.started, "reaped": proc.returncode is not None, "alive": alive}))
"""


def test_closing_early_stops_and_reaps_the_child(tmp_path: Path) -> None:
    out = _child(["-c", _CLOSE], tmp_path / "cache", tmp_path)
    assert json.loads(out.stdout) == {"started": True, "reaped": True, "alive": False}
