"""DAD_HIL_NO_JIT: one switch (:mod:`dad_hil.jit`) decides for every jitted kernel of both packages.

Each check imports every module of ``dad_hil`` and ``firmware_model`` in a fresh interpreter (the
switch is read once, at import) and lists the module-level kernels: with the switch every one must
be a plain Python function, without it the same names must be numba dispatchers.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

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
    "dad_hil.logs.frames._parse_candump",
    "dad_hil.logs.frames._parse_blf",
    "dad_hil.logs.decode._cycle_kernel",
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
