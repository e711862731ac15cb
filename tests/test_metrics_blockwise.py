"""compute_metrics reads its series in blocks: the block size must not change any metric.

Every metric carries its state across blocks (sums, extremes, the settling search, the open gap
run, the velocity filter, the limit cycle's hysteresis state, the median step of the last
sample); these tests run the same series with tiny blocks (so every boundary case -- a run, a
crossing or the settling instant straddling a block edge -- happens many times) and with one
block, and also read the series from ``np.memmap`` files as log analysis passes them.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dad_hil.config import Config
from dad_hil.results.metrics import METRIC_KEYS, MetricSpec, _median_step, compute_metrics
from dad_hil.results.orderstats import percentile
from dad_hil.sim.offline import simulate
from dad_hil.wire.protocol import CURRENT_LSB_A

ONE_BLOCK = 1 << 40
BLOCKS = (7, 1000)


def assert_same(got: dict[str, Any], want: dict[str, Any]) -> None:
    """Integers, None and bools exactly; floats to 1e-12 relative (sums are added in another order)."""
    assert set(got) == set(want) == set(METRIC_KEYS)
    for key in METRIC_KEYS:
        g, w = got[key], want[key]
        if w is None or isinstance(w, bool | int):
            assert type(g) is type(w) and g == w, key
        elif isinstance(w, list):
            assert g == pytest.approx(w, rel=1e-12, abs=0), key
        else:
            assert g == pytest.approx(w, rel=1e-12, abs=0), key


def check_blocks(series: dict[str, np.ndarray], spec: MetricSpec) -> dict[str, Any]:
    want = compute_metrics(series, spec, block_samples=ONE_BLOCK)
    for block in BLOCKS:
        assert_same(compute_metrics(series, spec, block_samples=block), want)
    return want


def synthetic(
    cfg: Config, n: int, seed: int, *, skips: bool, reference: str
) -> tuple[dict[str, np.ndarray], MetricSpec]:
    """A real-time-like series: skipped cycles (dt of 2-4 periods), jitter, a limit cycle, gaps."""
    rng = np.random.default_rng(seed)
    period = cfg.control.period_s
    k = np.arange(n, dtype=np.int64)
    if skips:
        k = np.cumsum(1 + (rng.random(n) < 0.02) * rng.integers(1, 4, n)) - 1
    t = k * period
    if skips:
        t = t + rng.normal(0.0, 20e-6, n)  # wall-clock-like stamps: many distinct steps
        t.sort()
    if reference == "step":
        r = np.where(t >= cfg.control.reference.step_time_s, 0.5, 0.0)
    else:
        r = 0.5 * np.sin(2 * math.pi * 0.7 * t)
    count = 2 * math.pi / cfg.rig.sensors.load_encoder_cpr
    # a settling transient, then a 6 Hz limit cycle of a few counts
    theta = r + 0.3 * np.exp(-t / 0.2) * np.cos(9 * t) + 4 * count * np.sin(2 * math.pi * 6 * t)
    theta = np.round(theta / count) * count
    ratio = cfg.rig.gear.ratio
    motor_rad = 2 * math.pi / cfg.rig.sensors.motor_encoder_cpr
    gap = cfg.rig.gear.half_gap_rad
    mesh = np.where(rng.random(n) < 0.97, 1.0, 0.0) * gap * 1.01  # in contact, except a few samples
    mesh = np.where(np.sin(2 * math.pi * 3 * t) > 0.9, 0.0, mesh)  # regular open-gap runs
    m1 = np.round((theta + mesh) * ratio / motor_rad)
    m2 = np.round((theta - mesh) * ratio / motor_rad)
    limit = cfg.rig.drive.current_limit_a
    i1 = np.clip(rng.normal(0.0, 0.4 * limit, n), -limit, limit)
    i2 = np.clip(rng.normal(0.0, 0.4 * limit, n), -limit, limit)
    series = {
        "t": t,
        "r": r,
        "theta": theta,
        "i1_cmd": i1,
        "i2_cmd": i2,
        "i1_meas": i1 + rng.normal(0, 0.01, n),
        "i2_meas": i2 + rng.normal(0, 0.01, n),
        "motor1_counts": m1,
        "motor2_counts": m2,
    }
    spec = MetricSpec.from_config(cfg, "dad-constant", CURRENT_LSB_A)
    return series, spec


@pytest.mark.parametrize("allocation", ["single", "dad-constant"])
def test_blocks_give_the_same_metrics_on_a_simulated_run(cfg_with, allocation: str) -> None:  # type: ignore[no-untyped-def]
    cfg = cfg_with(**{"control.duration_s": 4.0})
    series = simulate(cfg, allocation=allocation).as_dict()
    check_blocks(series, MetricSpec.from_config(cfg, allocation, CURRENT_LSB_A))


@pytest.mark.parametrize("reference", ["step", "sine"])
def test_blocks_give_the_same_metrics_with_skips_and_uneven_steps(cfg_with, reference: str) -> None:  # type: ignore[no-untyped-def]
    ref = (
        {"type": "sine", "amplitude_rad": 0.5, "frequency_hz": 0.7}
        if reference == "sine"
        else {"type": "step", "initial_rad": 0.0, "final_rad": 0.5, "step_time_s": 0.1}
    )
    cfg = cfg_with(**{"control.reference": ref})
    series, spec = synthetic(cfg, 20_000, seed=3, skips=True, reference=reference)
    want = check_blocks(series, spec)
    # the synthetic run exercises the carried states, not only the sums
    assert want["limit_cycle_detected"] is True and want["contact_losses"] > 10
    assert want["settling_time_5pct_s"] is not None or reference == "sine"


def test_blocks_give_the_same_metrics_from_memmaps(cfg_with, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    cfg = cfg_with(**{"control.reference": {"type": "step", "initial_rad": 0.0, "final_rad": 0.5}})
    series, spec = synthetic(cfg, 5_000, seed=5, skips=False, reference="step")
    mapped: dict[str, np.ndarray] = {}
    for name, values in series.items():
        mm = np.memmap(tmp_path / f"{name}.f8", dtype=np.float64, mode="w+", shape=values.shape)
        mm[:] = values
        mapped[name] = mm
    want = compute_metrics(series, spec, block_samples=ONE_BLOCK)
    for block in (*BLOCKS, ONE_BLOCK):
        assert_same(compute_metrics(mapped, spec, block_samples=block), want)


@pytest.mark.parametrize("n", [2, 3, 8, 9, 1001, 4000])
@pytest.mark.parametrize("kind", ["uniform", "jitter", "ties", "negative"])
def test_median_step_is_exactly_numpys_median(n: int, kind: str) -> None:
    rng = np.random.default_rng(n)
    if kind == "uniform":
        t = np.arange(n) * 1e-3 + 1e4  # k·period far from 0: steps differ in the last bits
    elif kind == "jitter":
        t = np.sort(rng.normal(0.0, 1.0, n))
    elif kind == "ties":
        t = np.cumsum(rng.integers(1, 4, n) * 0.001)
    else:
        t = rng.normal(0.0, 1.0, n)  # unsorted: negative steps too
    want = float(np.median(np.diff(t)))
    for block in (1, 2, 7, n - 1) if n < 100 else (7, 97, n - 1):
        assert _median_step(t, block) == want, block


def test_one_sample_and_bad_block_size(cfg_with) -> None:  # type: ignore[no-untyped-def]
    cfg = cfg_with()
    series, spec = synthetic(cfg, 1, seed=1, skips=False, reference="step")
    m = compute_metrics(series, spec, block_samples=7)
    assert m["cycles"] == 1 and m["duration_s"] == 0.0
    with pytest.raises(ValueError):
        compute_metrics(series, spec, block_samples=0)


@pytest.mark.parametrize("n", [1, 2, 3, 10, 1001])
@pytest.mark.parametrize("kind", ["normal", "ties", "steps"])
def test_block_percentiles_are_exactly_numpys(n: int, kind: str) -> None:
    rng = np.random.default_rng(n)
    if kind == "normal":
        x = rng.normal(size=n)
    elif kind == "ties":
        x = np.round(rng.normal(size=n), 1)
    else:
        x = np.diff(np.arange(n + 1) * 1e-3 + 1e4)  # k·period steps: equal but for the last bits
    qs = [50, 99, 0, 100, 37.3]
    got = percentile(lambda: (x[s : s + 7] for s in range(0, n, 7)), n, qs)
    assert got == [float(np.percentile(x, q)) for q in qs]
