"""Compiled-kernel cache on a machine where home and cache folders cannot be written.

A container with a read-only root, a systemd unit with ``ProtectHome=`` or a VM that mounts the
host read-only has no writable ``~/.cache``; numba then failed every command with "cannot cache
function ...: no locator available". :mod:`dad_hil.jit` must fall back to the temporary folder,
and with no writable folder at all compile without a cache after one warning. Each case runs a
real command in a fresh interpreter (the cache folder is chosen once, at import), from a copy of
the packages whose ``__pycache__`` folders cannot be made (numba's own fallback is the package
folder). An unwritable folder is made the way that holds even for root (CI runs as root): a path
below a regular file, or a regular file where the folder should be.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# In the child: optionally point the temporary folder somewhere unwritable before dad_hil is
# imported, report the chosen cache folder, then run a short simulation through the real CLI.
_CHILD = r"""
import json, sys, tempfile
if sys.argv[1] != "-":
    tempfile.tempdir = sys.argv[1]
import dad_hil.jit as jit
from dad_hil.cli import main
code = main(["simulate", "--duration", "0.2", "--json", "--no-plots", "--out", sys.argv[2]])
print(json.dumps({"cache": jit.CACHE_DIR, "code": code, "from": jit.__file__}), file=sys.stderr)
"""


def _read_only_packages(tmp_path: Path) -> Path:
    """A copy of both packages (and the shipped config) where no ``__pycache__`` can be made."""
    root = tmp_path / "site"
    for name in ("dad_hil", "firmware_model", "config"):
        shutil.copytree(ROOT / name, root / name, ignore=shutil.ignore_patterns("__pycache__"))
    for package in (root / "dad_hil", root / "firmware_model"):
        for folder in [package, *(p for p in package.rglob("*") if p.is_dir())]:
            (folder / "__pycache__").write_text("a file where numba and Python want a folder\n")
    return root


def _run(tmp_path: Path, home: Path, tempdir: str) -> tuple[dict[str, object], str]:
    drop = ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME", "DAD_HIL_NO_JIT", "PYTHONPATH")
    env = {k: v for k, v in os.environ.items() if k not in drop}
    env["HOME"] = str(home)
    env["PYTHONPATH"] = str(_read_only_packages(tmp_path))
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, tempdir, str(tmp_path / "out")],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    lines = out.stderr.strip().splitlines()
    assert lines, out.stdout
    report = json.loads(lines[-1])
    assert report["code"] == 0, out.stderr
    assert str(report["from"]).startswith(str(tmp_path / "site"))  # the copy, not the checkout
    assert "Traceback" not in out.stderr
    json.loads(out.stdout)  # the metrics, complete
    return report, "\n".join(lines[:-1])


def _blocked(tmp_path: Path) -> Path:
    """A folder path nobody (root included) can create: it lies below a regular file."""
    plain = tmp_path / "a-file"
    plain.write_text("not a folder\n")
    return plain / "home"


def test_an_unwritable_home_falls_back_to_the_temporary_folder(tmp_path: Path) -> None:
    writable_tmp = tmp_path / "tmp"
    writable_tmp.mkdir()
    report, warnings = _run(tmp_path, _blocked(tmp_path), str(writable_tmp))
    assert str(report["cache"]).startswith(str(writable_tmp))
    assert any(Path(str(report["cache"])).iterdir())  # the kernels were cached there
    assert "warning" not in warnings


def test_no_writable_folder_at_all_compiles_without_a_cache_after_one_warning(tmp_path: Path) -> None:
    blocked = _blocked(tmp_path)
    report, warnings = _run(tmp_path, blocked, str(blocked.parent / "tmp"))
    assert report["cache"] is None
    assert warnings.count("warning") == 1
    assert "no writable folder for the compiled-kernel cache" in warnings
    assert str(blocked) in warnings  # names where it looked
