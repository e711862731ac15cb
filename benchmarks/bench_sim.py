"""Simulation speed: the offline simulator vs real time, and vs scipy ``solve_ivp`` on the same model.

Run:  python benchmarks/bench_sim.py [--seconds 60]

1. **Closed loop** (what ``dad-hil simulate`` does): 60 s of rig time, 1 kHz control, 10 kHz
   physics, every allocation; prints wall time and the real-time factor.
2. **Integrator vs scipy at comparable accuracy**: the same plant (two motors, two backlash
   meshes, pendulum, current loops) driven open loop by a fixed D-AD-like current profile on
   the *hanging* pendulum (stable, so trajectories are comparable over the whole minute; the
   inverted one diverges from any two integrators). Accuracy criterion: max |θ_L − θ_ref| over
   the run, θ_ref from our integrator at a 5 µs substep (cross-checked against scipy DOP853 at
   rtol 1e-10). scipy RK45 integrates each 1 ms ZOH period with one ``solve_ivp`` call (the
   setpoint jumps there; ``max_step`` keeps it from stepping over mesh contacts) with the
   current loop as the equivalent continuous lag; its tolerance is tightened until its error
   is no larger than ours, then both are timed in the same run. The right-hand side scipy
   calls is our own jitted derivative, so the ratio measures the integration scheme, not
   Python vs numba arithmetic.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from scipy.integrate import solve_ivp

from dad_hil.config import load_config
from dad_hil.control.allocations import ALLOCATIONS, Allocation
from dad_hil.sim.offline import simulate
from firmware_model import physics
from firmware_model.physics import _current_target, _derivs, advance, initial_state, make_params


def closed_loop(seconds: float) -> None:
    cfg = load_config()
    simulate(cfg, duration_s=1.0)  # compile / load the numba cache outside the timing
    simulate(cfg, allocation=Allocation.SINGLE, duration_s=1.0)
    for alloc in ALLOCATIONS:
        best = math.inf
        for _ in range(3):
            t0 = time.perf_counter()
            simulate(cfg, allocation=alloc, duration_s=seconds)
            best = min(best, time.perf_counter() - t0)
        print(
            f"closed loop {alloc.value:13s}: {seconds:g} s rig time in {best:.3f} s wall "
            f"= {seconds / best:7.0f}x real time (best of 3; 1 kHz control, {cfg.substeps_per_period} substeps/cycle)"
        )


def profile(k: int, period: float) -> tuple[float, float]:
    """Open-loop D-AD-like setpoints: 0.1 A preload each side plus a 0.4 Hz swing on one side."""
    t = k * period
    d = 0.25 * math.sin(2 * math.pi * 0.4 * t) + 0.1 * math.sin(2 * math.pi * 1.3 * t)
    return 0.1 + max(d, 0.0), -(0.1 + max(-d, 0.0))


def ours(cfg, seconds: float, substep: float) -> tuple[np.ndarray, float]:  # type: ignore[no-untyped-def]
    p = make_params(cfg.rig, substep_s=substep)
    x = initial_state(cfg.rig)
    diag = np.zeros(physics.N_DIAG)
    period = cfg.control.period_s
    n = round(period / substep)
    k_total = round(seconds / period)
    out = np.empty(k_total)
    advance(x.copy(), p, 0.0, 0.0, 1, diag)
    t0 = time.perf_counter()
    for k in range(k_total):
        i1, i2 = profile(k, period)
        advance(x, p, i1, i2, n, diag)
        out[k] = x[0]
    return out, time.perf_counter() - t0


def scipy_run(  # type: ignore[no-untyped-def]
    cfg, seconds: float, method: str, rtol: float, atol: float, max_step: float = 2e-4
) -> tuple[np.ndarray, float]:
    p = make_params(cfg.rig)
    wc = 2 * math.pi * cfg.rig.drive.current_loop_bandwidth_hz
    period = cfg.control.period_s
    k_total = round(seconds / period)
    y = initial_state(cfg.rig)
    out = np.empty(k_total)
    cmd = [0.0, 0.0]

    def rhs(_t: float, s: np.ndarray) -> np.ndarray:
        tl, wl, tm1, wm1, i1, tm2, wm2, i2 = s
        a = _derivs(tl, wl, tm1, wm1, tm2, wm2, i1, i2, p)
        g1, _ = _current_target(cmd[0], wm1, p)
        g2, _ = _current_target(cmd[1], wm2, p)
        return np.array([a[0], a[1], a[2], a[3], -wc * (i1 - g1), a[4], a[5], -wc * (i2 - g2)])

    t0 = time.perf_counter()
    for k in range(k_total):
        cmd[0], cmd[1] = profile(k, period)
        sol = solve_ivp(
            rhs, (k * period, (k + 1) * period), y, method=method, rtol=rtol, atol=atol, max_step=max_step
        )
        y = sol.y[:, -1]
        out[k] = y[0]
    return out, time.perf_counter() - t0


def versus_scipy(seconds: float) -> None:
    cfg = load_config().with_changes(
        **{"rig.pendulum.configuration": "hanging", "rig.pendulum.initial_angle_rad": 0.3}
    )
    ref, t_ref = ours(cfg, seconds, 5e-6)
    mine, t_mine = ours(cfg, seconds, cfg.rig.substep_s)
    err_mine = float(np.max(np.abs(mine - ref)))
    print(f"reference: our RK4 at 5 us substep ({t_ref:.1f} s)")
    check_s = min(seconds, 5.0)
    chk, _ = scipy_run(cfg, check_s, "DOP853", 1e-10, 1e-12)
    print(
        f"  cross-check over {check_s:g} s vs scipy DOP853 rtol 1e-10: max diff {np.max(np.abs(chk - ref[: len(chk)])):.2e} rad"
    )
    print(f"ours   RK4 {cfg.rig.substep_s * 1e6:.0f} us fixed: max |err| {err_mine:.2e} rad, {t_mine:.3f} s")
    # Search the cheapest scipy setting that is no less accurate than ours (coarse to fine).
    best: tuple[float, str, float] | None = None
    for max_step in (1e-3, 5e-4, 2e-4):
        for rtol in (1e-2, 1e-3, 1e-4, 1e-5):
            sc, t_sc = scipy_run(cfg, seconds, "RK45", rtol, rtol * 1e-3, max_step)
            err_sc = float(np.max(np.abs(sc - ref)))
            ok = err_sc <= err_mine
            print(
                f"scipy  RK45 rtol {rtol:.0e} max_step {max_step * 1e6:.0f} us: max |err| {err_sc:.2e} rad,"
                f" {t_sc:.2f} s{'  (as accurate as ours)' if ok else ''}"
            )
            if ok:
                if best is None or t_sc < best[0]:
                    best = (t_sc, f"rtol {rtol:.0e}, max_step {max_step * 1e6:.0f} us", err_sc)
                break  # tighter tolerances at this max_step only cost more
    if best is None:
        print("=> scipy never reached our accuracy in the settings tried")
        return
    print(
        f"=> cheapest scipy setting as accurate as ours ({best[1]}): {best[0]:.2f} s vs our {t_mine:.3f} s"
        f" = {best[0] / t_mine:.0f}x faster (same run, {seconds:g} s of rig time)"
    )
    # The other way round: refine our substep until we are at least as accurate as that scipy run.
    for sub in (5e-5, 2e-5, 1e-5):
        fine, t_fine = ours(cfg, seconds, sub)
        err_fine = float(np.max(np.abs(fine - ref)))
        print(f"ours   RK4 {sub * 1e6:.0f} us fixed: max |err| {err_fine:.2e} rad, {t_fine:.3f} s")
        if err_fine <= best[2]:
            print(
                f"=> ours refined to scipy's accuracy ({sub * 1e6:.0f} us): {best[0] / t_fine:.0f}x faster than"
                " that solve_ivp run"
            )
            break


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="rig seconds (default 60)")
    ap.add_argument("--scipy-seconds", type=float, default=10.0, help="rig seconds for the scipy comparison")
    args = ap.parse_args()
    closed_loop(args.seconds)
    versus_scipy(args.scipy_seconds)


if __name__ == "__main__":
    main()
