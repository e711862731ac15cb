"""Sample interval and timing: the timing threshold, deliberate stalls, the run's timing report,
and the issue's must-show test -- a lockstep run whose controller skips slots keeps the control
quality (in plant truth) of the same run without skips.

No timing assertions (shared noisy machines): what is asserted is function -- counts, flags,
and control quality in lockstep, which is deterministic. Real python-can virtual buses throughout.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from dad_hil.config import Config
from dad_hil.loop.run import merge_truth, run_rig
from dad_hil.loop.timing import MAX_SKIPPED_FRACTION, StallPattern, timing_limits, timing_verdict
from firmware_model.emulator import TRUTH_SIGNALS

COMPILE_LINE = "dad-hil: compiling numeric kernels"  # dad_hil.jit's first-compile notice

# --- the threshold --------------------------------------------------------------------------


def test_timing_limit_is_a_tenth_of_a_radian_at_the_fastest_pole() -> None:
    # (λ + 5)³ = λ³ + 15λ² + 75λ + 125, the default gains: p = 5 rad/s → 20 ms.
    lim = timing_limits(75.0, 15.0, 125.0)
    assert lim.pole_rad_s == pytest.approx(5.0, rel=1e-4)  # a triple root: numpy.roots to ~ε^(1/3)
    assert lim.max_interval_s == pytest.approx(0.02, rel=1e-4)
    assert lim.max_skipped_fraction == MAX_SKIPPED_FRACTION == 0.05
    # Without integral action the law is second order: λ² + 10λ + 25 = (λ + 5)².
    assert timing_limits(25.0, 10.0, 0.0).max_interval_s == pytest.approx(0.02, rel=1e-6)
    # Distinct poles: (λ + 1)(λ + 2)(λ + 10) = λ³ + 13λ² + 32λ + 20 → the fastest, 10 rad/s.
    assert timing_limits(32.0, 13.0, 20.0).max_interval_s == pytest.approx(0.01, rel=1e-9)
    # Complex poles count by magnitude: λ² + 2λ + 101 → |−1 ± 10j| = √101.
    assert timing_limits(101.0, 2.0, 0.0).pole_rad_s == pytest.approx(math.sqrt(101.0), rel=1e-9)


def test_timing_verdict_names_what_broke() -> None:
    lim = timing_limits(75.0, 15.0, 125.0)
    assert timing_verdict(lim, 0.001, 0, 1000) is None
    assert timing_verdict(lim, 0.020, 50, 1000) is None, "a 20 ms hold and 5 % skipped are still fine"
    assert timing_verdict(lim, None, 0, 0) is None, "a run with no interval broke nothing"
    late = timing_verdict(lim, 0.021, 0, 1000)
    assert late is not None and "21.0 ms > 20.0 ms" in late and "skipped" not in late
    skips = timing_verdict(lim, 0.002, 51, 1000)
    assert skips is not None and "51 of 1000 slots skipped" in skips and "interval" not in skips
    both = timing_verdict(lim, 0.05, 100, 1000)
    assert both is not None and "interval" in both and "skipped" in both
    assert "\n" not in both


# --- the stall pattern ----------------------------------------------------------------------


def test_stall_pattern_is_a_function_of_the_slot() -> None:
    p = StallPattern(0.011, 0.02, seed=3)
    first = [p.stall_s(k) for k in range(100_000)]
    assert [p.stall_s(k) for k in reversed(range(100_000))] == first[::-1], "order does not matter"
    assert first == [StallPattern(0.011, 0.02, seed=3).stall_s(k) for k in range(100_000)]
    stalls = np.array([s for s in first if s > 0.0])
    assert 0.009 < len(stalls) / len(first) < 0.013
    assert stalls.max() <= 0.02 and stalls.min() > 0.0
    assert 0.009 < stalls.mean() < 0.011  # uniform in (0, 20 ms]
    other = [StallPattern(0.011, 0.02, seed=4).stall_s(k) for k in range(100_000)]
    assert other != first
    assert all(StallPattern(0.0, 0.02).stall_s(k) == 0.0 for k in range(1000))
    assert all(StallPattern(1.0, 0.02).stall_s(k) > 0.0 for k in range(1000))


def test_stall_pattern_lockstep_slots_never_wrap_the_counter() -> None:
    assert StallPattern.lockstep_slots(0.0004, 0.001) == 0
    assert StallPattern.lockstep_slots(0.0196, 0.001) == 20
    assert StallPattern.lockstep_slots(0.256, 0.001) == 257
    with pytest.raises(ValueError, match="probability"):
        StallPattern(1.5, 0.02)
    with pytest.raises(ValueError, match="stall"):
        StallPattern(0.1, -1.0)


# --- the run's timing report and truth ------------------------------------------------------


def test_lockstep_run_reports_timing_and_records_truth_at_the_latch(default_cfg: Config) -> None:
    result, report = run_rig(default_cfg, lockstep=True, duration=1.0)
    assert result.error is None, result.error
    tim = report["loop"]["timing"]
    assert tim["scheduled_cycles"] == tim["executed_cycles"] == 1000
    assert (tim["skipped_slots"], tim["sync_step_max_cycles"]) == (0, 1)
    assert tim["longest_hold_s"] == pytest.approx(default_cfg.control.period_s)
    assert tim["broke_control"] is False and tim["warning"] is None
    assert report["loop"]["warnings"] == []
    sync = result.series["sync_s"]
    assert not np.isnan(sync).any() and (np.diff(sync) > 0).all()
    assert report["truth"]["available"] is True
    for name in TRUTH_SIGNALS:
        assert not np.isnan(result.series[name]).any(), name
    # The truth is the state at the latch that gave the cycle's encoder counts: same instant.
    cpr = default_cfg.rig.sensors.load_encoder_cpr
    np.testing.assert_array_equal(
        np.floor(result.series["true_theta"] * cpr / (2 * np.pi)), result.series["load_counts"]
    )
    gap = result.series["true_gap_open_fraction"]
    assert ((gap >= 0.0) & (gap <= 1.0)).all()


def test_realtime_stalls_skip_slots_and_the_run_says_timing_broke(default_cfg: Config) -> None:
    """Every slot stalls up to 30 ms before its SYNC (a real sleep): slots are skipped, the
    bookkeeping adds up and the warning fires. Functional only: a sleep is never shorter than asked."""
    n = 600
    stalls = StallPattern(1.0, 0.03, seed=1)
    result, report = run_rig(default_cfg, duration=n * default_cfg.control.period_s, stalls=stalls)
    assert result.error is None, result.error
    loop, tim = report["loop"], report["loop"]["timing"]
    assert tim["scheduled_cycles"] == tim["executed_cycles"] + tim["skipped_slots"] == n
    assert tim["skipped_slots"] > 0 and loop["overruns"] > 0
    assert loop["injected_stalls"] in (tim["executed_cycles"], tim["executed_cycles"] + 1)
    assert tim["skipped_fraction"] > MAX_SKIPPED_FRACTION
    assert tim["broke_control"] is True and tim["warning"] in loop["warnings"]
    assert tim["sync_step_max_cycles"] > 1
    assert report["loop"]["injected_stall_pattern"] == {"probability": 1.0, "max_stall_s": 0.03, "seed": 1}


def test_cli_run_with_injected_stalls_warns_in_one_line() -> None:
    args = ["run", "--lockstep", "--duration", "1", "--json", "--inject-stalls", "0.05,0.03,2"]
    res = subprocess.run(
        [sys.executable, "-m", "dad_hil", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    # A kernel missing from the cache (whatever ran before) adds the one compile notice: not the subject.
    lines = [line for line in res.stderr.splitlines() if line.strip() and not line.startswith(COMPILE_LINE)]
    assert len(lines) == 1 and lines[0].startswith("dad-hil: warning: timing broke the control"), res.stderr
    report = json.loads(res.stdout)
    assert report["loop"]["timing"]["broke_control"] is True
    assert report["loop"]["timing"]["warning"] in lines[0]
    bad = subprocess.run(
        [sys.executable, "-m", "dad_hil", "run", "--inject-stalls", "2,0.1"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode != 0 and len(bad.stderr.strip().splitlines()) == 1
    assert "--inject-stalls" in bad.stderr and "Traceback" not in bad.stderr


def test_merge_truth_by_cycle_index() -> None:
    series = {"t": np.array([0.0, 0.001, 0.004, 0.005])}
    ticks = np.array([0, 1, 2, 3, 4, 5])
    truth = {"true_theta": np.arange(6.0) * 10}
    merge_truth(series, 0.001, ticks, truth)
    np.testing.assert_array_equal(series["true_theta"], [0.0, 10.0, 40.0, 50.0])
    series = {"t": np.array([0.0, 0.001, 0.009])}
    merge_truth(series, 0.001, np.array([1]), {"true_theta": np.array([7.0])})
    np.testing.assert_array_equal(series["true_theta"], [np.nan, 7.0, np.nan])
    merge_truth(series, 0.001, np.array([], dtype=np.int64), {"true_theta": np.array([])})
    assert np.isnan(series["true_theta"]).all()


# --- must show: skipped slots keep the control quality (in truth) ----------------------------


SKIP_RUN_S = 20.0
SKIPS = StallPattern(0.011, 0.02, seed=1)  # ~10 % of the slots skipped, stalls up to 20 ms


def test_lockstep_run_that_skips_slots_keeps_the_control_quality_in_truth(default_cfg: Config) -> None:
    """A lockstep run over the bus whose controller stalls before ~1 % of its SYNCs for up to
    20 ms (seeded; ~10 % of the slots skipped, the counter jumping by up to 21) against the same
    run without skips, in plant truth (the emulator's true angle at each latch).

    Measured (default rig, 20 s, the law with the interval from the SYNC counter as of ba71ddf;
    seeds 1-5): without skips truth steady RMS 0.286 mrad, 5 % settling 1.315 s, 2 % 1.583 s;
    with skips (8.9-11.5 % of the slots) RMS ratio 1.02-1.18, 5 % settling 0.990-1.011× and 2 %
    0.994-1.011× the run without skips. Bounds: RMS ratio ≤ 1.5, each settling time ≤ 1.05×.

    The same law dividing by one period whatever the interval (dt = T in differencing, filter and
    integral) settles 10.7-17.0 % later at 5 % and 14-39 % later at 2 % (RMS ratio 0.68-1.13:
    the steady RMS does not tell them apart, the settling does); the law of 411eb4c (one period,
    load-encoder velocity) settles 15-24 % later at 5 % than without skips and never at 2 %,
    with or without skips. Both fail this test.
    """
    period = default_cfg.control.period_s
    clean, clean_report = run_rig(default_cfg, lockstep=True, duration=SKIP_RUN_S)
    skipped, report = run_rig(default_cfg, lockstep=True, duration=SKIP_RUN_S, stalls=SKIPS)
    assert clean.error is None and skipped.error is None, (clean.error, skipped.error)
    tim = report["loop"]["timing"]
    n = round(SKIP_RUN_S / period)
    assert tim["scheduled_cycles"] == n == tim["executed_cycles"] + tim["skipped_slots"]
    assert 0.08 < tim["skipped_fraction"] < 0.12, tim
    assert tim["sync_step_max_cycles"] == 21
    # The law saw the jumps: consecutive cycles up to 21 slots apart, and the run says so.
    assert np.diff(np.rint(skipped.series["t"] / period)).max() == 21
    assert tim["broke_control"] is True
    want, got = clean_report["truth"], report["truth"]  # the run's metrics in plant truth
    assert "missing_cycles" not in want and "missing_cycles" not in got
    for key in ("settling_time_5pct_s", "settling_time_2pct_s", "rms_error_steady_rad"):
        assert want[key] is not None and got[key] is not None, (key, want[key], got[key])
    assert got["rms_error_steady_rad"] <= 1.5 * want["rms_error_steady_rad"], (got, want)
    assert got["settling_time_5pct_s"] <= 1.05 * want["settling_time_5pct_s"]
    assert got["settling_time_2pct_s"] <= 1.05 * want["settling_time_2pct_s"]
