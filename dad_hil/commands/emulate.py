"""``dad-hil emulate``: stand in for the two drives, the gearbox and the pendulum on a CAN bus.

Run it on one bus (``--bus vcan0`` = SocketCAN vcan0; ``--interface`` for any other python-can
interface; default: the config's ``bus`` section) and point ``dad-hil run`` (or any controller
speaking the DBC) at the same bus. ``--lockstep`` advances the physics one control period per
SYNC (deterministic; the run equals ``dad-hil simulate``); without it the physics follows the
wall clock. Each controller session (an ENABLE while all drives are disabled) starts the plant
from the configured initial condition. SIGINT/SIGTERM stop it cleanly: drives off (zero
current, a last STATUS), bus closed, counters printed (``--json``: only JSON on stdout).

With a ``profile: cia402`` config (``config/cia402.yaml``) it answers as two CANopen CiA 402
servo drives instead (cyclic synchronous torque; :mod:`firmware_model.cia402`), in lockstep or
real time, with their heartbeats on the rig's clock and their 0x6007 communication-loss reaction.

With a ``profile: odrive`` config (``config/odrive.yaml``) it answers as two ODrive CAN Simple axes
(firmware 0.5.x; :mod:`firmware_model.odrive`) and, when configured, the CiA 406 load encoder;
in lockstep one period per pair of Set_Input_Torque frames (ODrive has no SYNC).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import signal
import sys
import threading
from collections.abc import Iterator
from types import FrameType
from typing import Any

import can

from dad_hil.commands import _faults, _shared, add_command_parser
from dad_hil.config import Config, DriveProfile
from dad_hil.errors import DadHilError
from dad_hil.transport.bus import (
    DEFAULT_CHANNEL_INTERFACE,
    EMBEDDED_INTERFACE,
    BusSpec,
    open_bus,
    resolve_bus,
)
from firmware_model.emulator import Emulator, EmulatorStats

_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def add_subparser(sub: Any) -> None:
    """Register ``emulate``."""
    p = add_command_parser(sub, "emulate", __doc__)
    p.add_argument("--bus", metavar="CHANNEL", help="CAN channel, e.g. vcan0 (default: the config's bus)")
    p.add_argument(
        "--interface",
        metavar="NAME",
        help=f"python-can interface (default: {DEFAULT_CHANNEL_INTERFACE} with --bus, else the config's)",
    )
    _shared.add_config_arg(p)
    p.add_argument(
        "--lockstep", action="store_true", help="advance one control period per SYNC (deterministic)"
    )
    p.add_argument("--duration", type=_shared.positive_float, metavar="S", help="stop after S wall seconds")
    p.add_argument("--json", action="store_true", help="print only JSON (the counters) on stdout")
    _faults.add_fault_arg(p, "the emulated drives")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run ``emulate``."""
    cfg = _faults.with_faults(_shared.load(args), args.fault)
    spec = resolve_bus(cfg, args.bus, args.interface)
    if spec.interface == EMBEDDED_INTERFACE:
        raise DadHilError(
            f"emulate needs a bus other programs can reach, but the interface is '{EMBEDDED_INTERFACE}'"
            f" (in-process only; from {cfg.source} bus.interface or --interface);"
            " pass --bus CHANNEL, e.g. --bus vcan0"
        )
    if spec.interface == "virtual":
        _note("python-can 'virtual' buses exist only inside one process: no other program can reach it")
    if cfg.profile is DriveProfile.CIA402:
        return _emulate_cia402(cfg, spec, args)
    if cfg.profile is DriveProfile.ODRIVE:
        return _emulate_odrive(cfg, spec, args)
    stop = threading.Event()
    # Signals are caught from here on, so a SIGTERM during start-up also ends cleanly.
    with _stop_on_signals(stop):
        bus = open_bus(*spec)
        try:
            emulator = Emulator(cfg, bus, lockstep=args.lockstep)
            clock = "lockstep" if args.lockstep else "real time"
            names = ", ".join(f"{d.name} (node {d.node_id})" for d in cfg.drives)
            if cfg.load_encoder.present:
                names += f", CiA 406 load encoder (node {cfg.load_encoder.node_id})"
            _note(f"emulating {names} on {spec.describe()}, {clock}; Ctrl-C to stop")
            try:
                emulator.run(stop, args.duration)
            except can.CanError as exc:  # receiving kept failing: the bus is gone
                raise DadHilError(f"{spec.describe()}: {exc}") from exc
        finally:
            bus.shutdown()
    report(emulator.stats, spec, as_json=args.json)
    return 0


def _emulate_cia402(cfg: Config, spec: BusSpec, args: argparse.Namespace) -> int:
    """``profile: cia402``: two CiA 402 servo drives (canopen LocalNodes) and the physics.

    The same stop, --duration and --json as native; the counters are the rig's (SYNCs,
    sessions, per drive: NMT and CiA 402 state, error code, TPDOs, heartbeats, refused RPDOs).
    --fault takes the kinds the CiA 402 rig carries out (``heartbeat-silent``; the config check
    refuses the native emulator's others).
    """
    from firmware_model.cia402.rig import Cia402Rig  # canopen only for this profile

    stop = threading.Event()
    with _stop_on_signals(stop):
        rig = Cia402Rig(cfg, open_bus(*spec), lockstep=args.lockstep)  # the rig owns the bus
        try:
            clock = "lockstep" if args.lockstep else "real time"
            names = ", ".join(f"{d.name} (node {d.node_id})" for d in cfg.drives)
            if rig.encoder is not None:
                names += f", CiA 406 load encoder (node {rig.encoder.node_id})"
            _note(f"emulating CiA 402 drives {names} on {spec.describe()}, {clock}; Ctrl-C to stop")
            rig.run(stop, args.duration)
            stats = rig.stats()
        finally:
            rig.close()
    if args.json:
        _shared.print_json(
            {"interface": spec.interface, "channel": spec.channel, "profile": "cia402", **stats}
        )
        return 0
    for key in ("syncs", "sessions"):
        print(f"{key:<22}{stats.pop(key)}")
    stats.pop("lockstep")
    _print_encoder(stats)
    for name, d in stats.items():
        counters = ", ".join(
            f"{k} {v}" for k, v in d.items() if k not in ("node_id", "nmt_state", "state") and v
        )
        print(
            f"{name} (node {d['node_id']}): NMT {d['nmt_state']}, {d['state']}{'; ' + counters if counters else ''}"
        )
    return 0


def _emulate_odrive(cfg: Config, spec: BusSpec, args: argparse.Namespace) -> int:
    """``profile: odrive``: two ODrive CAN Simple axes and the physics (:mod:`firmware_model.odrive`).

    The same stop, --duration and --json as native; the counters are the rig's (sessions, lockstep
    ticks, faults injected, per axis: state, errors, torques, estimates, heartbeats, watchdog
    trips). --fault takes the kinds the ODrive axes carry out (the config check refuses the rest).
    """
    from firmware_model.odrive.rig import OdriveRig

    stop = threading.Event()
    with _stop_on_signals(stop):
        bus = open_bus(*spec)
        try:
            rig = OdriveRig(cfg, bus, lockstep=args.lockstep)
            clock = "lockstep" if args.lockstep else "real time"
            names = ", ".join(f"{d.name} (node {d.node_id})" for d in cfg.drives)
            _note(f"emulating ODrive axes {names} on {spec.describe()}, {clock}; Ctrl-C to stop")
            rig.run(stop, duration=args.duration)
            stats = rig.stats()
        finally:
            bus.shutdown()
    if args.json:
        _shared.print_json(
            {"interface": spec.interface, "channel": spec.channel, "profile": "odrive", **stats}
        )
        return 0
    for key in ("sessions", "ticks", "faults_injected"):
        print(f"{key:<22}{stats.pop(key)}")
    _print_encoder(stats)
    for name, d in stats.items():
        counters = ", ".join(f"{k} {v}" for k, v in d.items() if k not in ("node_id", "state") and v)
        print(f"{name} (ODrive node {d['node_id']}): {d['state']}; {counters}")
    return 0


def _print_encoder(stats: dict[str, Any]) -> None:
    """The CiA 406 load encoder's line (taken out of ``stats``), when the rig has one."""
    enc = stats.pop("load_encoder", None)
    if enc is not None:
        print(
            f"load encoder (CiA 406 node {enc['node_id']}): NMT {enc['nmt_state']}, tpdos {enc['tpdos']},"
            f" heartbeats {enc['heartbeats']}"
        )


def report(stats: EmulatorStats, spec: BusSpec, *, as_json: bool) -> None:
    """Print the counters: JSON on stdout, or a short human summary."""
    data = dataclasses.asdict(stats)
    if as_json:
        _shared.print_json({"interface": spec.interface, "channel": spec.channel, **data})
        return
    drives = data.pop("drives")
    _print_encoder(data)
    for key, value in data.items():
        if value not in ("", 0, 0.0) or key in ("frames_rx", "syncs", "tx_frames"):
            print(f"{key:<22}{_shared.fmt_value(value)}")
    for d in drives:
        counters = ", ".join(f"{k} {v}" for k, v in d["counters"].items() if v)
        print(
            f"{d['name']} (node {d['node_id']}): {d['state']}, fault {d['fault']}"
            f"{'; ' + counters if counters else ''}"
        )


def _note(text: str) -> None:
    # Progress and warnings go to stderr so that --json output stays pure JSON.
    print(f"dad-hil emulate: {text}", file=sys.stderr)


@contextlib.contextmanager
def _stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGINT/SIGTERM set ``stop`` (the receive loop ends within one poll interval)."""

    def handler(signum: int, _frame: FrameType | None) -> None:
        stop.set()

    previous: dict[signal.Signals, Any] = {}
    try:
        for sig in _STOP_SIGNALS:
            # Outside the main thread signal() raises ValueError; the caller then stops us via ``stop``.
            with contextlib.suppress(ValueError):
                previous[sig] = signal.signal(sig, handler)
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
