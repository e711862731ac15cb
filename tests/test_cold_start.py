"""The first run after installing -- every kernel compiled from nothing -- completes.

The README's first command is a real-time run against the embedded emulator on a fresh machine,
where numba's cache is empty. A kernel compiled inside the loop (the emulator's truth recorder
compiled its mesh-torque kernel at the first SYNC latch) takes longer than the drives' 100 ms
watchdog, so every first run ended in a WATCHDOG safety stop after one cycle, while every later
run (cache warm) passed. This runs that first run in a child with an empty cache folder.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path


def test_a_real_time_run_with_an_empty_kernel_cache_completes(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "DAD_HIL_NO_JIT")}
    env["XDG_CACHE_HOME"] = str(tmp_path / "empty-cache")
    out = subprocess.run(
        [sys.executable, "-m", "dad_hil", "run", "--duration", "1", "--json"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["loop"]["stop_reason"] == "completed", report["loop"]
    assert report["loop"]["error"] is None
    assert any((tmp_path / "empty-cache").rglob("*.nbi"))  # it really compiled into that cache
    # It said so, once, while it compiled; a warm start says nothing of the kind.
    notes = [line for line in out.stderr.splitlines() if "compiling numeric kernels" in line]
    assert len(notes) == 1 and notes[0].startswith(
        f"dad-hil: compiling numeric kernels (first run only; cached in {tmp_path / 'empty-cache'}"
    ), out.stderr
    warm = subprocess.run(
        [sys.executable, "-m", "dad_hil", "run", "--duration", "0.2", "--json"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert warm.returncode == 0, warm.stderr
    assert "compiling numeric kernels" not in warm.stderr
