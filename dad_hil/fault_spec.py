"""The ``faults:`` section of a config: faults injected on purpose into the emulated rig.

Each entry names a :class:`FaultKind`, the drive it hits (by name; the first drive when
omitted), when it starts (``start_cycle``, or ``start_s`` seconds, in the controller's cycle
index of the session) and how long it lasts (``duration_cycles`` or ``duration_s``), plus the
parameters of its kind. The emulator (:mod:`firmware_model.faults`) carries them out; in
lockstep they happen at the same cycle on every run, and where a fault is random
(``probability`` < 1) it draws from its own generator seeded by ``seed``.

The same entries come from the command line of ``emulate`` and ``run`` as
``--fault KIND[:key=value,...]`` (:func:`parse_fault_arg`), validated like the YAML.
This module is schema only: it imports nothing of the emulator or of the control law.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import yaml

if TYPE_CHECKING:
    from dad_hil.config import Config

__all__ = [
    "CIA402_FAULT_KINDS",
    "ODRIVE_FAULT_KINDS",
    "CorruptMode",
    "Encoder",
    "FaultKind",
    "FaultSpec",
    "fault_problems",
    "parse_fault_arg",
]


class FaultKind(enum.StrEnum):
    """What goes wrong (the YAML ``kind``)."""

    DROP_FEEDBACK = "drop-feedback"
    """The drive's FEEDBACK frames are lost (each with ``probability``)."""
    DELAY_FEEDBACK = "delay-feedback"
    """The drive's FEEDBACK goes out one cycle late (after the next SYNC's own)."""
    DUPLICATE_FEEDBACK = "duplicate-feedback"
    """The drive's FEEDBACK is sent twice."""
    CORRUPT_FEEDBACK = "corrupt-feedback"
    """The drive's FEEDBACK is damaged (``mode``: a bad DLC or an out-of-range state)."""
    FROZEN_FEEDBACK = "frozen-feedback"
    """The drive's FEEDBACK cycle counter stops advancing (its data is frozen with it)."""
    ENCODER_GLITCH = "encoder-glitch"
    """The encoder the drive reports (``encoder``: load or motor) jumps by ``counts`` for the duration."""
    OVERCURRENT = "overcurrent"
    """The measured current is off by ``current_a``: the drive's protection trips OVERCURRENT."""
    SUPPLY_SAG = "supply-sag"
    """The supply drops to ``voltage_v``: the voltage limit falls, UNDERVOLTAGE below threshold."""
    REBOOT = "reboot"
    """The drive reboots at the start cycle: state reset to DISABLED, a boot-up STATUS."""
    STALL = "stall"
    """The emulator sends nothing for the duration (its transmit side hangs; it still listens)."""
    BABBLE = "babble"
    """A babbling node floods ``arbitration_id`` (high priority) with ``frames`` per cycle."""
    ERROR_FRAMES = "error-frames"
    """A burst of ``frames`` error frames per cycle."""
    DROP_SETPOINT = "drop-setpoint"
    """The drive's SETPOINT frames are lost (controller to drive; each with ``probability``)."""
    DELAY_SETPOINT = "delay-setpoint"
    """The drive's SETPOINT arrives one cycle late (just before the next cycle's own)."""
    DUPLICATE_SETPOINT = "duplicate-setpoint"
    """The drive's SETPOINT arrives twice."""
    REORDER_SETPOINT = "reorder-setpoint"
    """Two cycles' SETPOINTs to the drive swapped: a cycle's frame arrives after the next one's."""
    HEARTBEAT_SILENT = "heartbeat-silent"
    """CiA 402 and ODrive: the drive's heartbeat (0x1017 producer, the axis's Heartbeat) falls
    silent; all else goes on."""
    REORDER_FEEDBACK = "reorder-feedback"
    """Two cycles' FEEDBACK of the drive swapped: a cycle's frame goes out after the next one's."""
    FLIP_BIT = "flip-bit"
    """One random bit (drawn from ``seed``) of the drive's FEEDBACK payload is flipped: a
    corrupted sender (CAN's CRC would catch a bit error on the wire)."""
    REORDER_DRIVES = "reorder-drives"
    """The drive's FEEDBACK goes out after the other drive's of the same cycle (the bus
    arbitrates by id, so the order within a cycle is not the drives' to choose)."""
    BUS_OFF = "bus-off"
    """The drive's CAN controller goes bus-off: it sends and hears nothing for the duration and
    its firmware trips BUS_OFF (zero current at once); it rejoins after the duration with
    ``recover`` (its STATUS then reports the fault), never without."""


class Encoder(enum.StrEnum):
    """Which encoder ``encoder-glitch`` hits."""

    LOAD = "load"
    MOTOR = "motor"


class CorruptMode(enum.StrEnum):
    """How ``corrupt-feedback`` damages a frame."""

    DLC = "dlc"
    """One byte short (DLC 7 for an 8-byte frame)."""
    VALUE = "value"
    """The state field holds a value the DBC does not define (out of range)."""


def _nonneg(v: Any) -> str | None:
    return None if v >= 0 else f"must be >= 0, got {v}"


def _positive(v: Any) -> str | None:
    return None if v > 0 else f"must be > 0, got {v}"


def _fraction(v: Any) -> str | None:
    return None if 0 < v <= 1 else f"must be in (0, 1], got {v}"


def _bit(v: Any) -> str | None:
    return None if -1 <= v <= 63 else f"must be a payload bit 0..63 (or -1: random), got {v}"


def _can_id(v: Any) -> str | None:
    return None if 0 <= v <= 0x7FF else f"must be an 11-bit CAN id 0..0x7FF, got {v}"


@dataclass(frozen=True, kw_only=True)
class FaultSpec:
    """One injected fault (see the module docstring); the defaults make every kind usable bare."""

    kind: FaultKind
    drive: str = ""
    """The drive's name (``drives[].name``); empty: the first drive."""
    start_cycle: int = field(default=0, metadata={"check": _nonneg})
    start_s: float = field(default=0.0, metadata={"check": _nonneg})
    """Start in seconds of the session (0: use ``start_cycle``)."""
    duration_cycles: int = field(default=1, metadata={"check": _positive})
    duration_s: float = field(default=0.0, metadata={"check": _nonneg})
    """Duration in seconds (0: use ``duration_cycles``)."""
    probability: float = field(default=1.0, metadata={"check": _fraction})
    """Per frame, for the frame faults (1: every frame of the window, a burst)."""
    seed: int = 0
    counts: int = 500
    """``encoder-glitch``: the jump in counts of the encoder hit."""
    encoder: Encoder = Encoder.LOAD
    """``encoder-glitch``: the load encoder or the drive's motor encoder."""
    recover: bool = True
    """``bus-off``: the drive rejoins the bus after the duration (False: it stays off)."""
    current_a: float = field(default=0.0, metadata={"check": _nonneg})
    """``overcurrent``: the error of the measured current (0: twice the current limit)."""
    voltage_v: float = field(default=0.0, metadata={"check": _nonneg})
    """``supply-sag``: the supply during the sag (0: half the nominal supply)."""
    frames: int = field(default=20, metadata={"check": _positive})
    """``babble`` / ``error-frames``: frames per cycle."""
    arbitration_id: int = field(default=0x001, metadata={"check": _can_id})
    """``babble``: the flooded id (low ids win arbitration)."""
    mode: CorruptMode = CorruptMode.DLC
    bit: int = field(default=-1, metadata={"check": _bit})
    """``flip-bit``: the payload bit flipped (0..63, little-endian bit numbering as the DBC);
    -1: a random one each time, drawn from ``seed``."""

    def window(self, period_s: float) -> tuple[int, int]:
        """(first cycle, first cycle after) of the fault, in the session's cycle index."""
        start = round(self.start_s / period_s) if self.start_s > 0 else self.start_cycle
        length = max(1, round(self.duration_s / period_s)) if self.duration_s > 0 else self.duration_cycles
        return start, start + length


_NOT_ON_STANDARD_DRIVES = frozenset(
    {
        FaultKind.REORDER_FEEDBACK,
        FaultKind.REORDER_SETPOINT,
        FaultKind.DELAY_SETPOINT,
        FaultKind.REORDER_DRIVES,
        FaultKind.BUS_OFF,
    }
)
"""What the native emulator alone injects: frames carry a cycle field only there, and only its
drives report bus-off."""

CIA402_FAULT_KINDS = frozenset(FaultKind) - _NOT_ON_STANDARD_DRIVES
"""The kinds the emulated CiA 402 drives carry out (:mod:`firmware_model.cia402.faults`). Not:
reordered frames and delayed or reordered RPDOs (TPDOs carry no cycle field and a synchronous
RPDO is taken at the next SYNC, the latest one winning: these are the delayed, dropped and
duplicated kinds again), and bus-off (no CiA 402 object reports it to the master)."""

ODRIVE_FAULT_KINDS = frozenset(FaultKind) - _NOT_ON_STANDARD_DRIVES
"""The kinds the emulated ODrive axes carry out (:mod:`firmware_model.odrive.faults`). Not:
reordered or delayed frames between cycles and drives (an axis applies a torque on arrival and
its estimates carry no cycle field, so these are the delayed and duplicated kinds again), and
bus-off (0.5.x has no error for it)."""


def fault_problems(cfg: Config) -> Iterator[tuple[str, str]]:
    """(dotted key, problem) for every fault entry that does not fit the rest of ``cfg``."""
    names = [d.name for d in cfg.drives]
    for i, f in enumerate(cfg.faults):
        key = f"faults[{i}]"
        if f.drive and f.drive not in names:
            yield f"{key}.drive", f"no drive named {f.drive!r} (drives: {', '.join(names)})"
        if f.start_s > 0 and f.start_cycle > 0:
            yield f"{key}.start_s", "give start_cycle or start_s, not both"
        if f.duration_s > 0 and f.duration_cycles != 1:
            yield f"{key}.duration_s", "give duration_cycles or duration_s, not both"
        if f.kind == FaultKind.SUPPLY_SAG and f.voltage_v >= cfg.rig.drive.supply_voltage_v:
            yield f"{key}.voltage_v", f"must be below the supply ({cfg.rig.drive.supply_voltage_v:g} V)"
        profile = str(getattr(cfg.profile, "value", cfg.profile))
        if f.kind == FaultKind.HEARTBEAT_SILENT and profile == "native":
            yield (
                f"{key}.kind",
                "heartbeat-silent needs profile cia402 or odrive (native drives beat with STATUS)",
            )
        if profile == "odrive":
            yield from _odrive_problems(cfg, key, f)
        if profile == "cia402" and f.kind not in CIA402_FAULT_KINDS:
            yield (
                f"{key}.kind",
                f"profile cia402 does not inject {f.kind.value} (see the README's CiA 402 faults)",
            )
        if f.kind == FaultKind.ENCODER_GLITCH and f.counts == 0:
            yield f"{key}.counts", "must not be 0 (a glitch moves the encoder)"


def _odrive_problems(cfg: Config, key: str, f: FaultSpec) -> Iterator[tuple[str, str]]:
    """What an ODrive rig cannot carry out of fault ``f``."""
    if f.kind not in ODRIVE_FAULT_KINDS:
        yield (
            f"{key}.kind",
            f"profile odrive does not inject {f.kind.value} (an ODrive axis has no such fault over"
            " CAN Simple; see the README's ODrive faults)",
        )
    elif f.kind == FaultKind.ENCODER_GLITCH and f.encoder == Encoder.LOAD and not cfg.load_encoder.present:
        yield (
            f"{key}.encoder",
            "profile odrive without a load encoder has no load encoder to glitch (use motor)",
        )


def parse_fault_arg(text: str) -> dict[str, Any]:
    """``KIND[:key=value,...]`` (the ``--fault`` option) as a raw config entry.

    Values are read as YAML scalars (``counts=500`` an integer, ``probability=0.5`` a number),
    so the entry is validated exactly like one from a file. Raises ``ValueError`` with one line.
    """
    kind, _, rest = text.partition(":")
    if not kind.strip():
        raise ValueError(f"--fault {text!r}: no fault kind (one of {', '.join(k.value for k in FaultKind)})")
    entry: dict[str, Any] = {"kind": kind.strip()}
    for item in filter(None, (p.strip() for p in rest.split(","))):
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise ValueError(f"--fault {text!r}: {item!r} is not key=value")
        try:
            parsed = yaml.safe_load(value) if value.strip() else ""
        except yaml.YAMLError:
            parsed = value
        if isinstance(parsed, float) and not math.isfinite(parsed):
            parsed = value  # refused as not a number by the schema, with the key named
        entry[key.strip()] = parsed
    return entry
