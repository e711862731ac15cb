"""The wheel ships every package of the tree.

``pyproject.toml`` lists the packages by name (the top-level ``config/`` folder is mapped in as
``dad_hil.data``). A sub-package missing from the list is missing from ``pip install .`` only: the
tests import the source tree, so they pass, while an installed ``dad-hil emulate`` with an ODrive
config died with ``No module named 'firmware_model.odrive'`` and ``dad-hil identify`` could not
import at all (found by the VM tests, which run the installed console script).
"""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_of_the_tree_is_in_the_wheel() -> None:
    listed = set(
        tomllib.loads((ROOT / "pyproject.toml").read_text("utf-8"))["tool"]["setuptools"]["packages"]
    )
    tree = {
        ".".join(init.parent.relative_to(ROOT).parts)
        for top in ("dad_hil", "firmware_model")
        for init in (ROOT / top).rglob("__init__.py")
    }
    assert tree - listed == set(), f"packages missing from pyproject.toml: {sorted(tree - listed)}"
    # config/, mapped in by package-dir, and the live view's page: data-only packages.
    assert listed - tree == {"dad_hil.data", "dad_hil.liveview.static"}


def test_every_file_of_the_live_view_page_is_shipped() -> None:
    """A new file in ``dad_hil/liveview/static/`` that no package-data pattern names is left out of the
    wheel, and the installed live view answers 404 for it."""
    patterns = tomllib.loads((ROOT / "pyproject.toml").read_text("utf-8"))["tool"]["setuptools"][
        "package-data"
    ]["dad_hil.liveview.static"]
    files = sorted(p for p in (ROOT / "dad_hil" / "liveview" / "static").iterdir() if p.is_file())
    assert files, "the live view's static folder is empty"
    unshipped = [p.name for p in files if not any(p.match(pat) for pat in patterns)]
    assert unshipped == [], f"not named by package-data: {unshipped}"
