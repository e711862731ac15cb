"""What the fault tests of every drive profile share (``test_cia402_faults``, ``test_odrive_faults``).

Real lockstep runs over python-can virtual buses against the embedded rig of the config's profile
(no mocks, no timing assertions); each profile's test module keeps its own config and assertions
on what only its drives do.
"""

from __future__ import annotations

import json
from collections.abc import Collection
from typing import Any

import numpy as np
import pytest

from dad_hil import cli
from dad_hil.config import Config
from dad_hil.fault_spec import FaultKind
from dad_hil.loop.fault_matrix import FAULT_CYCLE, FaultRow, run_fault_matrix
from dad_hil.loop.run import RunOutcome, run_rig


def run_with_faults(cfg: Config, cycles: int, *faults: dict[str, Any]) -> RunOutcome:
    """A lockstep run of ``cycles`` cycles with ``faults``, each starting at FAULT_CYCLE unless it says."""
    run_cfg = cfg.with_changes(faults=[{"start_cycle": FAULT_CYCLE, **f} for f in faults])
    return run_rig(run_cfg, duration=cycles * cfg.control.period_s, lockstep=True)


def assert_a_safe_fault_matrix(
    cfg: Config, allocation: str, kinds: Collection[FaultKind], drop_one: str
) -> dict[str, FaultRow]:
    """The fault matrix of ``cfg`` with ``allocation``: no unsafe row, a row of every kind in
    ``kinds``, nothing detected without a fault and the one lost feedback ``drop_one`` ridden
    through at once, every recording complete, no current over the drive's limit, zero torques in
    each stop cycle. Returns the rows by name (for what only the profile's drives do)."""
    matrix = run_fault_matrix(cfg, allocation=allocation)
    assert [(r.name, r.problems) for r in matrix.unsafe] == []
    rows = {r.name: r for r in matrix.rows}
    assert {r.kind for r in matrix.rows} - {"none"} == {k.value for k in kinds}
    assert not rows["none"].detected and rows[drop_one].detect_cycles == 0
    assert all(r.recording_complete for r in matrix.rows)
    assert all(r.max_current_a <= cfg.rig.drive.current_limit_a for r in matrix.rows)
    for r in matrix.rows:
        if r.expected.startswith("stop"):
            assert r.zero_cycles == r.detect_cycles + 1  # zero torques in the stop cycle
    return rows


def assert_a_random_fault_is_the_same_on_every_run(cfg: Config) -> None:
    """The same seeded random drop-feedback fault, run twice: the same misses, commands and truth."""
    fault = {"kind": "drop-feedback", "probability": 0.3, "seed": 7, "duration_cycles": 60}
    a, b = (run_with_faults(cfg, 300, fault) for _ in range(2))
    assert a.result.stop_reason == b.result.stop_reason == "completed"
    missed = a.report["loop"]["missed_feedback"]
    assert 0 < sum(missed.values()) == sum(b.report["loop"]["missed_feedback"].values())
    for name in ("i1_cmd", "i2_cmd", "feedback_ok", "true_theta"):
        np.testing.assert_array_equal(a.result.series[name], b.result.series[name], err_msg=name)
    assert a.report["emulator"]["faults_injected"] == b.report["emulator"]["faults_injected"] > 0


def faults_json(config: str, capsys: pytest.CaptureFixture[str]) -> dict[str, Any]:
    """``dad-hil faults --json --allocation single`` of ``config``: it exits 0 with a safe matrix (returned)."""
    assert cli.main(["faults", "--config", config, "--json", "--allocation", "single"]) == 0
    (matrix,) = json.loads(capsys.readouterr().out)
    assert matrix["allocation"] == "single" and all(r["safe"] for r in matrix["rows"])
    return dict(matrix)
