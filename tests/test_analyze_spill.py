"""Log analysis keeps its per-cycle arrays on disk (memmaps) and in blocks, changing no number.

The rows, series and torques of a log go to memmaps of a private temporary directory that is
removed afterwards, also when the analysis fails; the timing percentiles, drive-state counts and
series are computed block by block. With tiny blocks every report value must equal the one from
in-memory arrays and a single block.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dad_hil.config import Config, load_config
from dad_hil.control.reference import make_reference_params
from dad_hil.errors import LogError
from dad_hil.logs import analysis
from dad_hil.logs.analysis import analyze_log, reconstruct
from dad_hil.logs.spill import SPILL_DIR_ENV, SpillDir
from dad_hil.loop.run import run_rig


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config()


@pytest.fixture(scope="module")
def log(cfg: Config, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("spill") / "run.blf"
    result = run_rig(cfg, lockstep=True, duration=1.0, log=str(path)).result
    assert result.error is None
    return path


def same(a: Any, b: Any) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a):
        return math.isnan(b)
    return bool(a == b) if not isinstance(a, float) else a == pytest.approx(b, rel=1e-12, abs=0)


def test_series_are_memmaps_and_the_spill_directory_is_removed(
    cfg: Config, log: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    spill = tmp_path / "spill"
    spill.mkdir()
    monkeypatch.setenv(SPILL_DIR_ENV, str(spill))
    a = analyze_log(log, cfg)
    assert list(spill.iterdir()) == []  # nothing left behind, yet the arrays stay readable
    assert isinstance(a.series["t"], np.memmap) and isinstance(a.rows.k, np.memmap)
    assert len(a.series["t"]) == a.report["cycles"] and float(a.series["tau_d"][-1]) == pytest.approx(
        float(a.series["tau1_cmd"][-1] + a.series["tau2_cmd"][-1])
    )
    junk = tmp_path / "junk.log"
    junk.write_text("not a candump line\n")
    with pytest.raises(LogError):
        analyze_log(junk, cfg)
    assert list(spill.iterdir()) == []  # also after an error

    def fail(self: Any) -> None:
        raise RuntimeError("boom")

    monkeypatch.setattr(analysis.CycleBuilder, "finish", fail)
    with pytest.raises(RuntimeError):
        analyze_log(log, cfg)  # the row columns are open files at that point
    assert list(spill.iterdir()) == []


def test_tiny_blocks_give_the_same_report_and_series(
    cfg: Config, log: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    want = analyze_log(log, cfg)
    monkeypatch.setattr(analysis, "SERIES_BLOCK", 7)
    got = analyze_log(log, cfg)
    assert same(got.report, want.report)
    for name, values in want.series.items():
        np.testing.assert_array_equal(got.series[name], values, err_msg=name)


def test_spilled_series_equal_the_in_memory_ones(cfg: Config, log: Path) -> None:
    mem = reconstruct(log, cfg)
    q = make_reference_params(cfg.control.reference)
    rad = 2.0 * math.pi / cfg.rig.sensors.load_encoder_cpr
    want = mem.builder.series(mem.rows, rad, q)
    with SpillDir() as spill:
        rec = reconstruct(log, cfg, spill=spill)
        for name in rec.rows.__dataclass_fields__:
            np.testing.assert_array_equal(getattr(rec.rows, name), getattr(mem.rows, name), err_msg=name)
        got = rec.builder.series(rec.rows, rad, q, spill=spill, block=7)
    assert got.keys() == want.keys()
    for name, values in want.items():
        np.testing.assert_array_equal(got[name], values, err_msg=name)


def test_block_percentiles_equal_numpys() -> None:
    rng = np.random.default_rng(2)
    x = np.concatenate([rng.normal(size=5000), [np.nan, np.inf, -np.inf]])
    rng.shuffle(x)
    got = analysis._pct_blocks(lambda: (x[s : s + 7] for s in range(0, len(x), 7)))
    assert got == analysis._pct(x)
