"""``dad-hil sweep``: one key varied, both allocations simulated, results per value."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from dad_hil.commands.sweep import parse_assignment


def test_parse_assignment_values_are_yaml_scalars() -> None:
    assert parse_assignment("rig.gear.backlash_deg=0.5,1,2") == ("rig.gear.backlash_deg", [0.5, 1, 2])
    assert parse_assignment("control.allocation=single") == ("control.allocation", ["single"])
    with pytest.raises(ValueError, match="KEY=V1"):
        parse_assignment("rig.gear.backlash_deg")


def test_sweep_backlash_json_and_figure(tmp_path: Path) -> None:
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "dad_hil",
            "sweep",
            "rig.gear.backlash_deg=0,1",
            "--duration",
            "30",
            "--json",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["key"] == "rig.gear.backlash_deg"
    assert [r["value"] for r in out["rows"]] == [0, 1]
    no_gap, gap = out["rows"]
    # without backlash nothing is ever free in the gap; with it the single drive is, D-AD is not
    assert no_gap["single"]["gap_open_time_s"] == 0.0
    assert gap["single"]["gap_open_time_s"] > 1.0
    assert gap["dad-constant"]["gap_open_time_s"] < 0.2
    assert gap["dad-constant"]["rms_error_steady_rad"] < gap["single"]["rms_error_steady_rad"]
    assert (tmp_path / "sweep.png").stat().st_size > 0
    assert json.loads((tmp_path / "sweep.metrics.json").read_text()) == out


def test_sweep_unknown_key_is_one_line(tmp_path: Path) -> None:
    res = subprocess.run(
        [sys.executable, "-m", "dad_hil", "sweep", "rig.gear.colour=1"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode != 0
    assert res.stderr.count("\n") == 1 and "rig.gear.colour" in res.stderr
