"""One ``dad-hil identify`` session: the chosen tests' experiments in order, then the estimates.

The experiments run one after the other, each as a whole run of the rig through
:func:`dad_hil.loop.run.run_rig` (the transport, the drives' start-up and shutdown and the safety
stops of ``dad-hil run``; the embedded emulator, a separate one on a bus, or hardware) with an
:class:`~dad_hil.identify.experiments.Experiment` as its setpoint source:

1. ``backlash``: slow reversals of each motor alone → each mesh's gap and gap centre. Every other
   test needs the centres (their idle motor keeps to the middle of its gap), so it always runs.
2. ``friction`` and ``gravity``: constant-speed sweeps driven by each motor alone, the other in
   its gap → each motor's Coulomb and viscous friction, m·g·l and the load side's friction.
3. ``inertia``: a free swing with both motors in their gaps → J (with m·g·l from the sweeps, which
   it therefore also runs) and the load's viscous friction b_L.

The pendulum must hang (``rig.pendulum.configuration: hanging``, θ = 0 down) and be at rest:
open-loop experiments on an inverted one would let it fall.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from dad_hil.config import Config, ConfigError
from dad_hil.errors import DadHilError
from dad_hil.identify import estimators as est
from dad_hil.identify.estimators import Estimate
from dad_hil.identify.experiments import Experiment, Plan, backlash_plan, check_servo, sweep_plan, swing_plan

__all__ = ["TESTS", "ExperimentRun", "Identification", "identify", "parse_tests"]

TESTS = ("backlash", "friction", "gravity", "inertia")
"""The tests ``--tests`` may name, in the order they run."""
G = 9.80665


@dataclass
class ExperimentRun:
    """One experiment as run: its plan, the run's series, the rig seconds and wall seconds it took."""

    plan: Plan
    series: dict[str, npt.NDArray[np.float64]]
    rig_s: float
    wall_s: float


@dataclass
class Identification:
    """What a session found: estimates by test, the runs, the figures' data."""

    tests: tuple[str, ...]
    estimates: dict[str, dict[str, Estimate]] = field(default_factory=dict)
    runs: dict[str, ExperimentRun] = field(default_factory=dict)
    fits: dict[str, Any] = field(default_factory=dict)

    def rig_seconds(self) -> dict[str, float]:
        """Rig seconds per experiment (planned length of what ran)."""
        return {name: run.rig_s for name, run in self.runs.items()}

    def report(self) -> dict[str, Any]:
        """Plain data for ``--json`` and ``identify.json``."""
        return {
            "tests": list(self.tests),
            "estimates": {t: {k: e.as_dict() for k, e in v.items()} for t, v in self.estimates.items()},
            "rig_seconds": self.rig_seconds(),
            "wall_seconds": {name: run.wall_s for name, run in self.runs.items()},
        }

    def config_changes(self, cfg: Config) -> dict[str, float]:
        """The dotted config keys the estimates give (both meshes and motors share one key: their mean)."""
        changes: dict[str, float] = {}
        e = self.estimates
        if "backlash" in e:
            changes["rig.gear.backlash_deg"] = e["backlash"]["backlash_deg"].value
        if "friction" in e:
            f = e["friction"]
            for key in ("coulomb_friction_nm", "viscous_friction_nms"):
                changes[f"rig.motor.{key}"] = 0.5 * (f[f"motor1_{key}"].value + f[f"motor2_{key}"].value)
            changes["rig.pendulum.viscous_friction_nms"] = max(0.0, f["load_viscous_friction_nms"].value)
        if "gravity" in e:
            changes["rig.pendulum.mass_kg"] = e["gravity"]["mass_kg"].value
        if "inertia" in e:
            changes["rig.pendulum.mass_kg"] = e["inertia"]["mass_kg"].value
            changes["rig.pendulum.length_m"] = e["inertia"]["length_m"].value
        return changes


def parse_tests(text: str | None) -> tuple[str, ...]:
    """``--tests a,b``: the named tests in run order (all when None); a one-line error otherwise."""
    if text is None:
        return TESTS
    names = [t.strip() for t in text.split(",") if t.strip()]
    unknown = [t for t in names if t not in TESTS]
    if unknown or not names:
        raise DadHilError(
            f"--tests {text}: unknown test {', '.join(unknown) or '(none)'}; choose from {', '.join(TESTS)}"
        )
    return tuple(t for t in TESTS if t in names)


def _check_rig(cfg: Config) -> None:
    """The experiments' preconditions on the config."""
    if cfg.rig.pendulum.configuration != "hanging":
        raise ConfigError(
            "identify: rig.pendulum.configuration must be hanging (the experiments are open-loop:"
            " hang the pendulum down and at rest first)"
        )
    if abs(cfg.rig.gear.efficiency - 1.0) > 1e-9:
        raise ConfigError("identify: rig.gear.efficiency must be 1 (the fits assume a lossless mesh)")
    check_servo(cfg)


Runner = Callable[[Config, Plan], ExperimentRun]


def rig_runner(bus: str | None = None, interface: str | None = None, lockstep: bool = False) -> Runner:
    """Run a plan over the bus through :func:`~dad_hil.loop.run.run_rig`; a safety stop raises its line."""

    def run(cfg: Config, plan: Plan) -> ExperimentRun:
        from dad_hil.loop.run import run_rig  # the loop: python-can and the law's kernels

        t0 = time.perf_counter()
        outcome = run_rig(
            cfg,
            bus=bus,
            interface=interface,
            lockstep=lockstep,
            duration=plan.duration_s,
            step=Experiment(cfg, plan),
        )
        result = outcome.result
        if result.error is not None:
            raise result.error  # after the drives' shutdown: both currents zero
        if result.stop_reason != "completed":
            raise DadHilError(f"identify {plan.name}: {result.stop_reason}")
        return ExperimentRun(plan, result.series, plan.duration_s, time.perf_counter() - t0)

    return run


def identify(
    cfg: Config, tests: Sequence[str], runner: Runner, progress: Callable[[str], None] = lambda s: None
) -> Identification:
    """Run ``tests``' experiments with ``runner`` and fit the estimates."""
    _check_rig(cfg)
    ident = Identification(tuple(tests))
    centres = _backlash(cfg, ident, runner, progress)
    if {"friction", "gravity", "inertia"} & set(tests):
        _sweeps(cfg, ident, runner, progress, centres)
    if "inertia" in tests:
        _swing(cfg, ident, runner, progress, centres)
    for t in TESTS:  # what only ran because another test needed it stays out of the estimates
        if t not in tests:
            ident.estimates.pop(t, None)
    return ident


def _backlash(
    cfg: Config, ident: Identification, runner: Runner, progress: Callable[[str], None]
) -> tuple[float, float]:
    """Both meshes' reversal runs: the gaps (and their mean) into the estimates; the gap centres."""
    out: dict[str, Estimate] = {}
    centres = []
    for motor in (0, 1):
        plan = backlash_plan(cfg, motor)
        progress(f"{plan.name}: {plan.duration_s:.1f} s of rig time")
        run = ident.runs[f"backlash-motor{motor + 1}"] = runner(cfg, plan)
        fit = est.fit_backlash(cfg, plan, run.series, motor)
        ident.fits[f"backlash-motor{motor + 1}"] = fit
        out[f"mesh{motor + 1}_backlash_deg"] = fit["backlash_deg"]
        centres.append(fit["centre_rad"].value)
    m1, m2 = out["mesh1_backlash_deg"], out["mesh2_backlash_deg"]
    out["backlash_deg"] = Estimate(
        0.5 * (m1.value + m2.value),
        0.5 * math.hypot(m1.sigma, m2.sigma),
        "deg",
        "mean of the two meshes (the config has one key)",
    )
    ident.estimates["backlash"] = out
    return centres[0], centres[1]


def _sweeps(
    cfg: Config,
    ident: Identification,
    runner: Runner,
    progress: Callable[[str], None],
    centres: tuple[float, float],
) -> None:
    """Each motor drives the sweeps alone: friction per motor (as the follower), gravity, load friction."""
    n = cfg.rig.gear.ratio
    follower: dict[int, dict[str, Any]] = {}
    driver: dict[int, dict[str, Any]] = {}
    for d in (0, 1):
        plan = sweep_plan(cfg, d, centres)
        progress(f"{plan.name}: {plan.duration_s:.1f} s of rig time")
        run = ident.runs[f"sweep-motor{d + 1}"] = runner(cfg, plan)
        follower[1 - d] = est.fit_follower_friction(cfg, plan, run.series, 1 - d)
        driver[d] = est.fit_driver(cfg, plan, run.series, d)
    ident.fits["follower"], ident.fits["driver"] = follower, driver
    fr: dict[str, Estimate] = {}
    for m in (0, 1):
        fr[f"motor{m + 1}_coulomb_friction_nm"] = follower[m]["coulomb_friction_nm"]
        fr[f"motor{m + 1}_viscous_friction_nms"] = follower[m]["viscous_friction_nms"]
    load_c = [driver[d]["x"][0] - n * follower[d]["coulomb_friction_nm"].value for d in (0, 1)]
    load_b = [driver[d]["x"][1] - n * n * follower[d]["viscous_friction_nms"].value for d in (0, 1)]
    fr["load_coulomb_friction_nm"] = _mean_of(
        load_c, [driver[d]["se"][0] for d in (0, 1)], "N·m", "load side, sweeps: driver's total less its own"
    )
    fr["load_viscous_friction_nms"] = _mean_of(
        load_b, [driver[d]["se"][1] for d in (0, 1)], "N·m·s/rad", "load side, sweeps"
    )
    ident.estimates["friction"] = fr
    mgl = _mean_of(
        [driver[d]["x"][2] for d in (0, 1)], [driver[d]["se"][2] for d in (0, 1)], "N·m", "m·g·l, sweeps"
    )
    pend = cfg.rig.pendulum
    mass = Estimate(
        mgl.value / (G * pend.com_distance_m),
        mgl.sigma / (G * pend.com_distance_m),
        "kg",
        f"from m·g·l with the config's length {pend.length_m:g} m",
    )
    ident.estimates["gravity"] = {"mgl_nm": mgl, "mass_kg": mass}


def _mean_of(values: Sequence[float], sigmas: Sequence[float], unit: str, note: str) -> Estimate:
    """The mean of two estimates of one quantity; its uncertainty the larger of the fits' and half their spread."""
    v = float(np.mean(values))
    fit = math.sqrt(sum(s * s for s in sigmas)) / len(sigmas)
    return Estimate(v, max(fit, 0.5 * (max(values) - min(values))), unit, note)


def _swing(
    cfg: Config,
    ident: Identification,
    runner: Runner,
    progress: Callable[[str], None],
    centres: tuple[float, float],
) -> None:
    """The free swing: J from m·g·l and the swing's m·g·l/J; b_L; the mass and length they imply."""
    plan = swing_plan(cfg, centres)
    progress(f"{plan.name}: {plan.duration_s:.1f} s of rig time")
    run = ident.runs["swing"] = runner(cfg, plan)
    fit = ident.fits["swing"] = est.fit_swing(cfg, plan, run.series)
    (a, beta), (sa, sb) = fit["x"], fit["se"]
    mgl = ident.estimates["gravity"]["mgl_nm"]
    j = mgl.value / a
    sj = j * math.hypot(mgl.sigma / mgl.value, sa / a)
    b_l = beta * j
    ident.estimates["friction"]["load_viscous_friction_nms"] = Estimate(
        b_l, abs(b_l) * math.hypot(sb / beta if beta else 0.0, sj / j), "N·m·s/rad", "load side, free swing"
    )
    pend = cfg.rig.pendulum
    # point mass: J = m l², m g l = m g l → l = g J / mgl; rod: J = m l²/3, m g l/2 → l = 1.5 g J / mgl.
    factor = 1.0 if pend.kind == "point" else 1.5
    length = factor * G * j / mgl.value
    sl = length * math.hypot(sj / j, mgl.sigma / mgl.value)
    mass = mgl.value / (G * length * (1.0 if pend.kind == "point" else 0.5))
    sm = mass * math.hypot(mgl.sigma / mgl.value, sl / length)
    ident.estimates["inertia"] = {
        "inertia_kgm2": Estimate(j, sj, "kg·m²", "load about the pivot, free swing"),
        "length_m": Estimate(length, sl, "m", f"{pend.kind} pendulum, from J and m·g·l"),
        "mass_kg": Estimate(mass, sm, "kg", "from J and m·g·l"),
    }
