"""``dad-hil identify`` against the embedded emulator in lockstep: rig seconds and accuracy vs truth.

Run:  python benchmarks/bench_identify.py [--json]

Three rigs (hanging, at rest), each identified with every test, the default ``identify:`` bounds:

- ``A``: the tests' rig: backlash 0.6°, Coulomb friction ×2 (0.6 mN·m), mass 0.4 kg.
- ``B``: the shipped default rig, hanging: 1°, 0.3 mN·m, 0.3 kg.
- ``C``: a looser, lighter, longer rig: 1.5°, Coulomb ×0.5 (0.15 mN·m), motor viscous ×3, load
  viscous ×2.5, 0.2 kg at 0.4 m.

For each estimate: the emulator's true value (the config it simulates), the estimate ± its
standard uncertainty, the error in % and in units of that uncertainty. The estimates come from
the bus only (encoders and measured currents); the truth is the emulated rig's parameters.
Rig seconds are the experiments' planned lengths (lockstep: exactly what ran); wall seconds
depend on the machine's load.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from dad_hil.config import Config, load_config
from dad_hil.identify.session import identify, rig_runner

G = 9.80665
BASE = {"rig.pendulum.configuration": "hanging", "rig.pendulum.initial_angle_rad": 0.0}
RIGS: dict[str, dict[str, Any]] = {
    "A": {"rig.gear.backlash_deg": 0.6, "rig.motor.coulomb_friction_nm": 0.6e-3, "rig.pendulum.mass_kg": 0.4},
    "B": {},
    "C": {
        "rig.gear.backlash_deg": 1.5,
        "rig.motor.coulomb_friction_nm": 0.15e-3,
        "rig.motor.viscous_friction_nms": 3.0e-6,
        "rig.pendulum.viscous_friction_nms": 0.005,
        "rig.pendulum.mass_kg": 0.2,
        "rig.pendulum.length_m": 0.4,
    },
}


def truths(cfg: Config) -> dict[tuple[str, str], float]:
    """(test, estimate key) → the emulated rig's true value."""
    p, m = cfg.rig.pendulum, cfg.rig.motor
    out = {("backlash", f"mesh{j}_backlash_deg"): cfg.rig.gear.backlash_deg for j in (1, 2)}
    for j in (1, 2):
        out["friction", f"motor{j}_coulomb_friction_nm"] = m.coulomb_friction_nm
        out["friction", f"motor{j}_viscous_friction_nms"] = m.viscous_friction_nms
    out["friction", "load_viscous_friction_nms"] = p.viscous_friction_nms
    out["friction", "load_coulomb_friction_nm"] = 0.0
    out["gravity", "mgl_nm"] = p.mass_kg * G * p.com_distance_m
    out["inertia", "inertia_kgm2"] = p.inertia_kgm2
    out["inertia", "mass_kg"] = p.mass_kg
    out["inertia", "length_m"] = p.length_m
    return out


def main() -> None:
    """Identify each rig and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows: list[dict[str, Any]] = []
    for name, changes in RIGS.items():
        cfg = load_config().with_changes(**BASE, **changes)
        t0 = time.perf_counter()
        ident = identify(cfg, ("backlash", "friction", "gravity", "inertia"), rig_runner(lockstep=True))
        wall = time.perf_counter() - t0
        secs = ident.rig_seconds()
        print(
            f"rig {name}: {sum(secs.values()):.1f} rig s ({', '.join(f'{k} {v:.1f}' for k, v in secs.items())}), {wall:.1f} wall s"
        )
        for (test, key), true in truths(cfg).items():
            e = ident.estimates[test][key]
            err = e.value - true
            rows.append(
                {
                    "rig": name,
                    "estimate": key,
                    "truth": true,
                    "value": e.value,
                    "sigma": e.sigma,
                    "unit": e.unit,
                    "error_pct": 100 * err / true if true else None,
                    "error_sigmas": err / e.sigma if e.sigma else None,
                }
            )
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    print("| rig | estimate | truth | estimate ± σ | error | error / σ |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        pct = (
            f"{r['error_pct']:+.2f} %"
            if r["error_pct"] is not None
            else f"{r['value'] - r['truth']:+.2g} {r['unit']}"
        )
        sig = f"{r['error_sigmas']:+.1f}" if r["error_sigmas"] is not None else "—"
        print(
            f"| {r['rig']} | {r['estimate']} | {r['truth']:.4g} | {r['value']:.4g} ± {r['sigma']:.2g} {r['unit']} | {pct} | {sig} |"
        )


if __name__ == "__main__":
    main()
