"""DAD_HIL_NO_JIT: one switch (:mod:`dad_hil.jit`) decides for every jitted kernel of both packages.

The switch is read once, at import, so each check runs a fresh interpreter: importing every module
of ``dad_hil`` and ``firmware_model``, every module-level kernel must be a numba dispatcher without
the switch and a plain Python function with it; and a log analysed by the plain functions must give
the compiled ones' report.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from dad_hil.config import Config
from dad_hil.logs.analysis import analyze_log
from dad_hil.loop.run import run_rig

ROOT = Path(__file__).resolve().parent.parent

# Runs in the child: import everything, then name each module-level object defined there that is
# a numba dispatcher (it has ``py_func``; checked without importing numba) or a plain function.
_PROBE = r"""
import importlib, inspect, json, pkgutil, sys
import dad_hil, firmware_model

dispatchers, functions = [], []
for pkg in (dad_hil, firmware_model):
    for info in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
        if info.name.endswith(".__main__"):
            continue  # runs the CLI when imported
        module = importlib.import_module(info.name)
        for name, obj in vars(module).items():
            fn = getattr(obj, "py_func", obj)
            if getattr(fn, "__module__", None) != module.__name__:
                continue  # imported from elsewhere: listed where it is defined
            if hasattr(obj, "py_func"):
                dispatchers.append(f"{module.__name__}.{name}")
            elif inspect.isfunction(obj):
                functions.append(f"{module.__name__}.{name}")
if "numba" in sys.modules:
    from numba.core.registry import CPUDispatcher
    for qual in dispatchers:
        mod, _, name = qual.rpartition(".")
        assert isinstance(getattr(sys.modules[mod], name), CPUDispatcher), qual
print(json.dumps({"dispatchers": dispatchers, "functions": functions, "numba": "numba" in sys.modules}))
"""


def _probe(no_jit: bool) -> tuple[set[str], set[str], bool]:
    """(kernels that are dispatchers, plain functions, whether numba was imported) in a child."""
    env = {k: v for k, v in os.environ.items() if k != "DAD_HIL_NO_JIT"}
    if no_jit:
        env["DAD_HIL_NO_JIT"] = "1"
    out = subprocess.run([sys.executable, "-c", _PROBE], cwd=ROOT, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    return set(result["dispatchers"]), set(result["functions"]), bool(result["numba"])


# Kernels that must be among the jitted ones (the log readers once bypassed the switch).
_EXPECTED = {
    "dad_hil.logs.candump._parse_candump",
    "dad_hil.logs.blf._parse_blf",
    "dad_hil.logs.cycles._cycle_kernel",
    "dad_hil.control.law.control_step",
    "firmware_model.physics.advance",
}


def test_no_jit_leaves_every_kernel_plain_python() -> None:
    kernels, _, numba_imported = _probe(no_jit=False)
    assert numba_imported
    assert kernels >= _EXPECTED, _EXPECTED - kernels
    dispatchers, functions, numba_imported = _probe(no_jit=True)
    assert dispatchers == set(), sorted(dispatchers)
    assert kernels <= functions, sorted(kernels - functions)
    # Nothing is compiled, so nothing needs numba at all.
    assert not numba_imported


def _flatten(report: object, prefix: str = "") -> dict[str, object]:
    if isinstance(report, dict):
        flat: dict[str, object] = {}
        for key, value in report.items():
            flat.update(_flatten(value, f"{prefix}{key}."))
        return flat
    if isinstance(report, list | tuple):
        return _flatten(dict(enumerate(report)), prefix)
    return {prefix.rstrip("."): report}


@pytest.mark.parametrize("suffix", [".log", ".blf"])
def test_plain_python_kernels_analyze_a_log_as_the_compiled_ones(
    default_cfg: Config, tmp_path: Path, suffix: str
) -> None:
    """The same log analysed with DAD_HIL_NO_JIT=1 (reader, cycle reconstruction, metrics in plain
    Python) gives the compiled run's report: numpy's integer and boolean types do not widen as
    numba's do, so a kernel can be right compiled and wrong without the JIT."""
    path = tmp_path / f"run{suffix}"
    result = run_rig(default_cfg, lockstep=True, duration=0.5, log=str(path)).result
    assert result.error is None
    compiled = analyze_log(path, default_cfg).report
    code = (
        "import json, sys\n"
        "from dad_hil.config import load_config\n"
        "from dad_hil.logs.analysis import analyze_log\n"
        "print(json.dumps(analyze_log(sys.argv[1], load_config()).report, default=float))\n"
    )
    env = {**os.environ, "DAD_HIL_NO_JIT": "1"}
    out = subprocess.run(
        [sys.executable, "-c", code, str(path)], cwd=ROOT, env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    plain = _flatten(json.loads(out.stdout.strip().splitlines()[-1]))
    want = _flatten(json.loads(json.dumps(compiled, default=float)))
    assert plain.keys() == want.keys()
    for key, value in want.items():
        if isinstance(value, float):
            assert plain[key] == pytest.approx(value, rel=1e-9, nan_ok=True), key
        else:
            assert plain[key] == value, key
