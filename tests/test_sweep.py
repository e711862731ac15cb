"""``dad-hil sweep``: keys varied over a grid, the allocations simulated, results per point."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from dad_hil.sim.studies import HEADLINE, parse_assignment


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
    assert out["keys"] == ["rig.gear.backlash_deg"]
    assert [r["point"]["rig.gear.backlash_deg"] for r in out["rows"]] == [0, 1]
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


def _sweep(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "dad_hil", "sweep", *args], capture_output=True, text=True, timeout=300
    )


def test_sweep_grid_is_the_cartesian_product_with_truth_beside_measured(tmp_path: Path) -> None:
    res = _sweep(
        "rig.gear.backlash_deg=0.5,1",
        "rig.pendulum.mass_kg=0.15,0.3",
        "--duration",
        "4",
        "--allocation",
        "single",
        "--allocation",
        "dad-fading",
        "--json",
        "--out",
        str(tmp_path),
    )
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["keys"] == ["rig.gear.backlash_deg", "rig.pendulum.mass_kg"]
    assert out["allocations"] == ["single", "dad-fading"]
    points = [(r["point"]["rig.gear.backlash_deg"], r["point"]["rig.pendulum.mass_kg"]) for r in out["rows"]]
    assert points == [(0.5, 0.15), (0.5, 0.3), (1, 0.15), (1, 0.3)]
    for row in out["rows"]:
        assert "dad-constant" not in row
        for alloc in out["allocations"]:
            cell = row[alloc]
            assert set(HEADLINE) <= set(cell) and set(cell["truth"]) == set(HEADLINE)
    # truth and measured are different views: the floored encoder misses part of the free time
    single = [r["single"] for r in out["rows"]]
    assert all(c["truth"]["gap_open_time_s"] > c["gap_open_time_s"] for c in single)
    assert (tmp_path / "sweep.png").stat().st_size > 0  # two keys: the ratio grids


def test_sweep_markdown_table_has_a_row_per_grid_point() -> None:
    res = _sweep("rig.gear.backlash_deg=0.5,1", "control.preload_nm=0.1,0.2", "--duration", "3", "--markdown")
    assert res.returncode == 0, res.stderr
    lines = res.stdout.strip().splitlines()
    assert len(lines) == 2 + 4
    header = lines[0]
    for label in ("single drive", "D-AD (constant preload)", "D-AD (fading preload)"):
        assert f"{label}: truth settling 5 % / 2 % [s]" in header
    assert all(line.startswith("| ") and line.endswith(" |") for line in (lines[0], *lines[2:]))
    assert set(lines[1]) == set("|-:")
    assert lines[2].startswith("| 0.5 | 0.1 |")


def test_sweep_invalid_value_or_allocation_is_one_line_naming_it() -> None:
    res = _sweep("rig.gear.backlash_deg=1,-1")
    assert res.returncode != 0
    assert res.stderr.count("\n") == 1 and "rig.gear.backlash_deg" in res.stderr
    res = _sweep("rig.gear.backlash_deg=1", "--allocation", "single,triple")
    assert res.returncode != 0
    assert res.stderr.count("\n") == 1 and "triple" in res.stderr
