"""``dad-hil check-config FILE``: validate a rig config and print a short summary of the rig."""

from __future__ import annotations

import argparse
import math
from typing import Any

from dad_hil.commands import _shared, add_command_parser


def add_subparser(sub: Any) -> None:
    """Register ``check-config``."""
    p = add_command_parser(sub, "check-config", __doc__)
    p.add_argument("file", metavar="FILE", help="config YAML to check")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=main)


def summary(cfg: Any) -> dict[str, Any]:
    """Key derived numbers of a rig."""
    rig, ctl = cfg.rig, cfg.control
    n = rig.gear.ratio
    torque_max = rig.drive.current_limit_a * rig.motor.torque_constant_nm_per_a * n * rig.gear.efficiency
    return {
        "file": cfg.source,
        "pendulum": f"{rig.pendulum.configuration} {rig.pendulum.kind}, m={rig.pendulum.mass_kg:g} kg, "
        f"l={rig.pendulum.length_m:g} m, J={rig.pendulum.inertia_kgm2:.4g} kg·m²",
        "small_angle_period_s": 2
        * math.pi
        * math.sqrt(
            rig.pendulum.inertia_kgm2 / (rig.pendulum.mass_kg * 9.80665 * rig.pendulum.com_distance_m)
        ),
        "gear": f"N={n:g}, backlash {rig.gear.backlash_deg:g}° total, k={rig.gear.stiffness_nm_per_rad:g} N·m/rad",
        "mesh_resonance_hz": rig.mesh_frequency_rad_s / (2 * math.pi),
        "omega_dt": rig.mesh_frequency_rad_s * rig.substep_s,
        "max_load_torque_per_drive_nm": torque_max,
        "control": f"{1 / ctl.period_s:g} Hz, {cfg.substeps_per_period} physics substeps/cycle, "
        f"allocation {ctl.allocation}, preload {ctl.preload_nm:g} N·m",
        "reference": ctl.reference.type,
        "drives": ", ".join(f"{d.name}=node {d.node_id}" for d in cfg.drives),
        "bus": f"{cfg.bus.interface} {cfg.bus.channel} @ {cfg.bus.bitrate} bit/s",
    }


def main(args: argparse.Namespace) -> int:
    """Run ``check-config``."""
    cfg = _shared.read_config(args.file)
    info = summary(cfg)
    if args.json:
        _shared.print_json({"ok": True, **info})
        return 0
    print(f"{args.file}: OK")
    for k, v in info.items():
        if k != "file":
            print(f"  {k:<30} {_shared.fmt_value(v)}")
    if info["omega_dt"] > 0.05:
        print(f"  warning: omega*dt = {info['omega_dt']:.3f} > 0.05; consider a smaller rig.substep_s")
    return 0
