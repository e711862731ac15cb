"""Rig and controller configuration: YAML parsed once, at the edge, into frozen typed objects.

Every value a run uses comes from one YAML file (``config/default.yaml`` unless ``--config``
names another). :func:`load_config` reads it, checks every key against the schema below and
returns a :class:`Config` tree of frozen dataclasses. Anything wrong -- an unknown key, a
missing value, a wrong type, a physically impossible number -- raises :class:`ConfigError`
whose message is one line naming the file, the dotted key and what is wrong, e.g.::

    my.yaml: rig.pendulum.mass_kg: must be > 0, got -0.3

The schema is the dataclasses themselves: a field without a default is required, each
field's ``metadata["check"]`` states the physical constraint, nested dataclasses are
sections. Cross-field rules (the physics substep must divide the control period, the
velocity filter must sit below Nyquist, ...) live in :func:`_check_cross_fields`.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import types
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Final, Literal, Union, get_args, get_origin, get_type_hints

import yaml

from dad_hil.control.allocations import Allocation
from dad_hil.errors import DadHilError
from dad_hil.fault_spec import CorruptMode, Encoder, FaultKind, FaultSpec, fault_problems

__all__ = [
    "OMEGA_DT_ADVICE",
    "BusConfig",
    "Config",
    "ConfigError",
    "ControlConfig",
    "CorruptMode",
    "DriveNodeConfig",
    "DriveProfile",
    "Encoder",
    "Estimator",
    "FaultKind",
    "FaultSpec",
    "FrictionCompensation",
    "FrictionModel",
    "LoadEncoderConfig",
    "LoadEncoderProfile",
    "RealtimeConfig",
    "ReferenceConfig",
    "RigConfig",
    "default_config_path",
    "load_config",
    "parse_config",
    "read_yaml",
    "rig_summary",
    "set_dotted",
]


class ConfigError(DadHilError, ValueError):
    """A configuration file or value is invalid; ``str(err)`` is one line for the user.

    Raised by the schema check, it also carries the dotted ``key`` and the ``problem`` apart
    (``None`` otherwise), so that a layered config (:mod:`dad_hil.config_layers`) can name the
    overlay file or ``--set`` argument that gave the key instead of the merged whole.
    """

    key: str | None = None
    problem: str | None = None


# --- field constraints --------------------------------------------------------------------

Check = Callable[[Any], str | None]


def _positive(v: Any) -> str | None:
    return None if v > 0 else f"must be > 0, got {v}"


def _nonnegative(v: Any) -> str | None:
    return None if v >= 0 else f"must be >= 0, got {v}"


def _fraction(v: Any) -> str | None:
    return None if 0 < v <= 1 else f"must be in (0, 1], got {v}"


def _node_id(v: Any) -> str | None:
    # 0 is an ODrive axis's default node id; the other profiles refuse it (_check_node_ids).
    return None if 0 <= v <= 0x7F else f"must be a CAN node id 1..127 (odrive: 0..63), got {v}"


ABORT_CONNECTION_OPTIONS: Final = {0: "no action", 1: "fault", 2: "disable voltage", 3: "quick stop"}
"""CiA 402 0x6007 abort connection option codes a ``cia402`` drive's config may name."""


def _abort_option(v: Any) -> str | None:
    if v in ABORT_CONNECTION_OPTIONS and not isinstance(v, bool):
        return None
    meanings = ", ".join(f"{k} {m}" for k, m in ABORT_CONNECTION_OPTIONS.items())
    return f"must be a CiA 402 abort connection option code ({meanings}), got {v!r}"


def _pos(doc: str = "") -> Any:
    return field(metadata={"check": _positive, "doc": doc})


def _nonneg(doc: str = "", default: Any = dataclasses.MISSING) -> Any:
    return field(default=default, metadata={"check": _nonnegative, "doc": doc})


# --- choices ------------------------------------------------------------------------------
# A key with a fixed set of values is an enum whose values are the YAML strings: the loader
# accepts exactly those, the code compares members (a typo is an AttributeError, not a silent
# False), and a member still equals its string. The allocation is named in dad_hil.control.allocations.


class FrictionModel(enum.StrEnum):
    """How the emulated motors' friction behaves (``rig.motor.friction_model``)."""

    TANH = "tanh"
    """Smooth Coulomb friction T_c·tanh(ω/ω_s): creeps under any torque, no true stiction."""
    KARNOPP = "karnopp"
    """True stiction: a rotor below ``stick_velocity_rad_s`` stays stuck until break-away."""


class FrictionCompensation(enum.StrEnum):
    """What switches the law's Coulomb feed-forward (``control.friction_compensation``)."""

    VELOCITY = "velocity"
    """Each motor's measured velocity."""
    REFERENCE = "reference"
    """The reference's velocity ṙ (zero at rest)."""


class Estimator(enum.StrEnum):
    """How the law estimates θ and ω from the encoders (``control.estimator``)."""

    FUSED = "fused"
    """The motor encoders, each zero calibrated on the load encoder's count edges."""
    LOAD_ENCODER = "load-encoder"
    """The load encoder alone (the previous estimator)."""


# --- schema ---------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class PendulumConfig:
    """The load: a pendulum about the output shaft."""

    configuration: Literal["inverted", "hanging"]
    mass_kg: float = _pos()
    length_m: float = _pos()
    viscous_friction_nms: float = _nonneg()
    kind: Literal["point", "rod"] = "point"
    initial_angle_rad: float = 0.0
    initial_velocity_rad_s: float = 0.0

    @property
    def inertia_kgm2(self) -> float:
        """Moment of inertia about the pivot."""
        if self.kind == "point":
            return self.mass_kg * self.length_m**2
        return self.mass_kg * self.length_m**2 / 3.0

    @property
    def com_distance_m(self) -> float:
        """Distance from the pivot to the centre of mass."""
        return self.length_m if self.kind == "point" else self.length_m / 2.0


@dataclass(frozen=True, kw_only=True)
class GearConfig:
    """Gear train between each motor and the load, with backlash."""

    ratio: float = _pos("motor turns per load turn")
    backlash_deg: float = _nonneg("total gap 2·alpha at the load")
    stiffness_nm_per_rad: float = _pos()
    damping_nms: float = _nonneg()
    efficiency: float = field(default=1.0, metadata={"check": _fraction})
    grab_friction_per_nm: float = _nonneg(default=0.0)

    @property
    def half_gap_rad(self) -> float:
        """alpha: half the total backlash, in load radians."""
        return math.radians(self.backlash_deg) / 2.0


@dataclass(frozen=True, kw_only=True)
class MotorConfig:
    """One DC motor (both are identical)."""

    torque_constant_nm_per_a: float = _pos()
    resistance_ohm: float = _pos()
    inductance_h: float = _pos()
    rotor_inertia_kgm2: float = _pos()
    viscous_friction_nms: float = _nonneg()
    coulomb_friction_nm: float = _nonneg()
    coulomb_smoothing_rad_s: float = field(default=0.1, metadata={"check": _positive})
    friction_model: FrictionModel = FrictionModel.TANH
    """``tanh``: smooth Coulomb friction T_c·tanh(ω/ω_s) (creeps under any torque, no true
    stiction); ``karnopp``: true stiction -- a rotor slower than ``stick_velocity_rad_s`` stays
    stuck until its net torque exceeds ``stiction_friction_nm``, then slides at Coulomb."""
    stiction_friction_nm: float = _nonneg(default=0.0)
    """Break-away (static) friction T_s for ``karnopp``; 0 means equal to the Coulomb friction."""
    stick_velocity_rad_s: float = field(default=0.05, metadata={"check": _positive})
    """Karnopp's stick band |ω| < this (motor side)."""


@dataclass(frozen=True, kw_only=True)
class DriveConfig:
    """The current-controlled amplifier in front of each motor."""

    supply_voltage_v: float = _pos()
    current_limit_a: float = _pos()
    current_loop_bandwidth_hz: float = _pos()


@dataclass(frozen=True, kw_only=True)
class SensorConfig:
    """Encoders: finite counts per revolution."""

    load_encoder_cpr: int = field(metadata={"check": _positive})
    motor_encoder_cpr: int = field(metadata={"check": _positive})


@dataclass(frozen=True, kw_only=True)
class RigConfig:
    """The physical rig: what the emulator simulates and the controller's nominal model."""

    pendulum: PendulumConfig
    gear: GearConfig
    motor: MotorConfig
    drive: DriveConfig
    sensors: SensorConfig
    substep_s: float = _pos("fixed physics step")

    @property
    def reflected_motor_inertia_kgm2(self) -> float:
        """One rotor's inertia seen at the load, J_m·N²."""
        return self.motor.rotor_inertia_kgm2 * self.gear.ratio**2

    @property
    def mesh_frequency_rad_s(self) -> float:
        """Mesh resonance sqrt(k·(1/(J_m N²) + 1/J_load)) of one engaged mesh."""
        k = self.gear.stiffness_nm_per_rad
        return math.sqrt(k * (1.0 / self.reflected_motor_inertia_kgm2 + 1.0 / self.pendulum.inertia_kgm2))


@dataclass(frozen=True, kw_only=True)
class GainsConfig:
    """Tracking-law gains: e'' + k2 e' + k1 e (+ ki ∫e) = 0."""

    k1: float = _pos()
    k2: float = _pos()
    ki: float = _nonneg(default=0.0)


@dataclass(frozen=True, kw_only=True)
class ReferenceConfig:
    """Reference trajectory r(t); which fields matter depends on ``type``."""

    type: Literal["step", "sine", "chirp"]
    initial_rad: float = 0.0
    final_rad: float = 0.0
    step_time_s: float = _nonneg(default=0.0)
    amplitude_rad: float = _nonneg(default=0.0)
    frequency_hz: float = _nonneg(default=0.0)
    offset_rad: float = 0.0
    start_frequency_hz: float = _nonneg(default=0.0)
    end_frequency_hz: float = _nonneg(default=0.0)
    sweep_time_s: float = _nonneg(default=0.0)


@dataclass(frozen=True, kw_only=True)
class ControlConfig:
    """The controller: cycle period, law, allocation, reference."""

    period_s: float = _pos("control / SYNC period")
    allocation: Allocation = Allocation.DAD_CONSTANT
    preload_nm: float = _nonneg(default=0.0)
    gains: GainsConfig = field(default_factory=lambda: GainsConfig(k1=25.0, k2=10.0))
    velocity_filter_hz: float = _pos()
    reference: ReferenceConfig = field(default_factory=lambda: ReferenceConfig(type="step"))
    duration_s: float = _pos()
    friction_feedforward: bool = True
    friction_compensation: FrictionCompensation = FrictionCompensation.VELOCITY
    """What switches the Coulomb feed-forward: the motors' measured velocity, or the reference's."""
    estimator: Estimator = Estimator.FUSED
    """How θ and ω are estimated from the encoders (see :mod:`dad_hil.control.law`)."""


class DriveProfile(enum.StrEnum):
    """How the controller speaks to a drive: dad-hil's own DBC protocol, or CANopen CiA 402
    cyclic synchronous torque (:mod:`dad_hil.loop.cia402`)."""

    NATIVE = "native"
    CIA402 = "cia402"
    ODRIVE = "odrive"
    """ODrive "CAN Simple" (firmware 0.5.x), torque control (:mod:`dad_hil.loop.odrive`)."""


@dataclass(frozen=True, kw_only=True)
class DriveNodeConfig:
    """One amplifier on the bus."""

    name: str
    node_id: int = field(metadata={"check": _node_id})
    profile: DriveProfile = DriveProfile.NATIVE
    eds: str = ""
    """cia402: the drive's EDS file (empty: the shipped ``config/cia402_drive.eds``)."""
    abort_connection_option: int = field(default=1, metadata={"check": _abort_option})
    """cia402: 0x6007, what the drive does when it loses the master (heartbeat, SYNC or RPDO
    deadline): 0 no action (torque 0, state kept), 1 fault, 2 disable voltage, 3 quick stop."""

    @property
    def eds_path(self) -> Path:
        """The EDS file of a cia402 drive: :attr:`eds`, or the shipped one (:func:`shipped_file`)."""
        return Path(self.eds) if self.eds else shipped_file("cia402_drive.eds")


class LoadEncoderProfile(enum.StrEnum):
    """A separate load encoder on the bus (``load_encoder.profile``)."""

    NONE = "none"
    """None: the load angle comes from the drives (native, cia402) or from motor 1 (odrive)."""
    CIA406 = "cia406"
    """A CANopen CiA 406 encoder: position value 0x6004 in TPDO1 on SYNC (every drive profile)."""


@dataclass(frozen=True, kw_only=True)
class LoadEncoderConfig:
    """The load encoder of a rig whose drives do not read one (``load_encoder:``)."""

    profile: LoadEncoderProfile = LoadEncoderProfile.NONE
    node_id: int = field(default=0, metadata={"check": _node_id})
    """cia406: its CANopen node id, 1..127."""
    counts_per_turn: int = field(default=0, metadata={"check": _nonnegative})
    """cia406: 0x6001 measuring units per revolution, checked at start-up (0: rig.sensors.load_encoder_cpr)."""
    eds: str = ""
    """cia406: its EDS file (empty: the shipped ``config/cia406_encoder.eds``)."""

    @property
    def eds_path(self) -> Path:
        """The encoder's EDS: :attr:`eds`, or the shipped one."""
        return Path(self.eds) if self.eds else shipped_file("cia406_encoder.eds")

    @property
    def present(self) -> bool:
        """A load encoder is configured."""
        return self.profile is not LoadEncoderProfile.NONE


@dataclass(frozen=True, kw_only=True)
class BusConfig:
    """The CAN bus. ``interface`` is any python-can interface name; ``embedded`` runs the
    emulator in-process on a python-can virtual bus (no hardware, no kernel modules)."""

    interface: str = "embedded"
    channel: str = "dad-hil"
    bitrate: int = field(default=1_000_000, metadata={"check": _positive})
    fd: bool = False
    data_bitrate: int = field(default=5_000_000, metadata={"check": _positive})
    max_load: float = field(default=0.7, metadata={"check": _fraction})
    options: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, kw_only=True)
class RealtimeConfig:
    """Real-time loop behaviour and the optional OS switches (each degrades with a warning)."""

    feedback_deadline_fraction: float = field(default=0.8, metadata={"check": _fraction})
    stale_feedback_cycles: int = field(default=10, metadata={"check": _positive})
    startup_timeout_s: float = field(default=2.0, metadata={"check": _positive})
    sched_fifo_priority: int = _nonneg(default=0)
    cpu: int = field(default=-1)
    gc_freeze: bool = True
    spin_s: float = _nonneg(default=0.0002)


@dataclass(frozen=True, kw_only=True)
class FirmwareConfig:
    """Behaviour of the (emulated) drive firmware."""

    watchdog_s: float = field(default=0.1, metadata={"check": _positive})
    heartbeat_s: float = field(default=0.1, metadata={"check": _positive})


@dataclass(frozen=True, kw_only=True)
class IdentifyConfig:
    """``dad-hil identify``: the bounds of every experiment and the size of each (load side).

    Every experiment stops safely (both currents zero, drives disabled) when the load encoder
    leaves ``|θ| <= window_rad`` (θ = 0 hanging straight down) and never commands more than
    ``current_limit_a``; an experiment whose plan is longer than ``max_time_s`` is refused.
    """

    window_rad: float = field(default=0.7, metadata={"check": _positive})
    current_limit_a: float = field(default=1.5, metadata={"check": _positive})
    max_time_s: float = field(default=30.0, metadata={"check": _positive})
    backlash_travel_rad: float = field(default=0.03, metadata={"check": _positive})
    """Reversal amplitude of one motor (motor angle / N, about its start); must exceed half the gap."""
    backlash_speed_rad_s: float = field(default=0.02, metadata={"check": _positive})
    sweep_amplitude_rad: float = field(default=0.5, metadata={"check": _positive})
    sweep_speeds_rad_s: tuple[float, ...] = (0.3, 0.6, 1.2)
    sweep_acceleration_rad_s2: float = field(default=6.0, metadata={"check": _positive})
    swing_angle_rad: float = field(default=0.3, metadata={"check": _positive})
    swing_time_s: float = field(default=6.0, metadata={"check": _positive})


def _default_drives() -> tuple[DriveNodeConfig, ...]:
    return (DriveNodeConfig(name="drive1", node_id=1), DriveNodeConfig(name="drive2", node_id=2))


@dataclass(frozen=True, kw_only=True)
class Config:
    """A whole dad-hil configuration."""

    rig: RigConfig
    control: ControlConfig
    bus: BusConfig = field(default_factory=BusConfig)
    drives: tuple[DriveNodeConfig, ...] = field(default_factory=_default_drives)
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)
    firmware: FirmwareConfig = field(default_factory=FirmwareConfig)
    load_encoder: LoadEncoderConfig = field(default_factory=LoadEncoderConfig)
    """A separate load encoder on the bus (CiA 406), or none."""
    faults: tuple[FaultSpec, ...] = ()
    """Faults injected on purpose into the emulated rig (:mod:`dad_hil.fault_spec`)."""
    identify: IdentifyConfig = field(default_factory=IdentifyConfig)
    """The bounds and sizes of ``dad-hil identify``'s experiments."""
    source: str = field(default="<memory>", compare=False, metadata={"internal": True})

    @property
    def profile(self) -> DriveProfile:
        """The drives' profile (one for all drives of a run, checked at parsing)."""
        return self.drives[0].profile

    @property
    def load_from_motor(self) -> bool:
        """The load angle is motor 1's through the gear: an ODrive rig with no load encoder."""
        return self.profile is DriveProfile.ODRIVE and not self.load_encoder.present

    @property
    def substeps_per_period(self) -> int:
        """Physics substeps per control period (validated to be an integer)."""
        return round(self.control.period_s / self.rig.substep_s)

    def with_changes(self, **sections: Any) -> Config:
        """Return a copy with dotted overrides, e.g. ``with_changes(**{"control.allocation": "single"})``.

        The result is validated like a file would be.
        """
        raw = to_dict(self)
        for dotted, value in sections.items():
            set_dotted(raw, dotted, value)
        return parse_config(raw, source=self.source)


# --- parsing --------------------------------------------------------------------------------


def shipped_file(name: str) -> Path:
    """Path of a file of the repository's ``config/`` folder: the rig config, the CAN database,
    the EDS of the emulated CiA 402 drive.

    Installed, they are the package data ``dad_hil.data`` (so the tool works from any folder);
    in a checkout without an install, the ``config/`` folder itself.
    """
    try:
        p = Path(str(resources.files("dad_hil.data").joinpath(name)))
        if p.is_file():
            return p
    except ModuleNotFoundError:
        pass
    return Path(__file__).resolve().parent.parent / "config" / name


def default_config_path() -> Path:
    """Path of the shipped default rig config (:func:`shipped_file`)."""
    return shipped_file("default.yaml")


def set_dotted(raw: dict[str, Any], dotted: str, value: Any) -> None:
    """Set ``raw[a][b][c] = value`` for ``dotted`` ``"a.b.c"``, making the sections on the way
    that are not there yet (a key the schema does not know is refused later, by the parser)."""
    node = raw
    *parents, leaf = dotted.split(".")
    for p in parents:
        child = node.get(p)
        if not isinstance(child, dict):
            child = node[p] = {}
        node = child
    node[leaf] = value


def load_config(path: str | Path | None = None) -> Config:
    """Read and validate a YAML config file (the shipped default when ``path`` is None)."""
    p = Path(path) if path is not None else default_config_path()
    return parse_config(read_yaml(p), source=str(p))


def read_yaml(p: Path) -> Any:
    """The parsed YAML of config file ``p``; a ``ConfigError`` naming the file when it cannot be read."""
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such config file") from None
    except UnicodeDecodeError as exc:
        # A binary file, or a YAML saved in another encoding: name the file, not only the byte.
        raise ConfigError(f"{p}: not UTF-8 text ({exc.reason} at byte {exc.start})") from exc
    except IsADirectoryError:
        raise ConfigError(f"{p}: is a folder, not a config file") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read config file: {exc.strerror}") from exc
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(f"{p}: invalid YAML{where}: {problem}") from exc
    return raw


def parse_config(raw: Any, source: str = "<memory>") -> Config:
    """Validate an already-parsed mapping (as from YAML) into a :class:`Config`."""
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{source}: top level must be a mapping of sections, got {type(raw).__name__}")
    cfg = _build(Config, raw, source, "")
    cfg = dataclasses.replace(cfg, source=source)
    _check_cross_fields(cfg, source)
    return cfg


def _fail(source: str, key: str, msg: str) -> ConfigError:
    err = ConfigError(f"{source}: {key or '<top>'}: {msg}")
    err.key, err.problem = key, msg
    return err


def _build(cls: type, raw: Any, source: str, prefix: str) -> Any:
    if not isinstance(raw, Mapping):
        raise _fail(source, prefix, f"must be a mapping, got {_describe(raw)}")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get("internal")}
    for key in raw:
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise _fail(source, _join(prefix, str(key)), f"unknown key (known here: {known})")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        key = _join(prefix, name)
        if name not in raw:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise _fail(source, key, "missing required value")
            continue
        value = _coerce(hints[name], raw[name], source, key)
        check = f.metadata.get("check")
        if check is not None:
            problem = check(value)
            if problem:
                raise _fail(source, key, problem)
        kwargs[name] = value
    return cls(**kwargs)


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def _describe(v: Any) -> str:
    return "nothing (null)" if v is None else f"{type(v).__name__} {v!r}"


def _coerce(tp: Any, value: Any, source: str, key: str) -> Any:
    origin = get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, source, key)  # type: ignore[arg-type]
    is_enum = isinstance(tp, type) and issubclass(tp, enum.Enum)
    if origin is Literal or is_enum:
        choices = tuple(m.value for m in tp) if is_enum else get_args(tp)
        if value not in choices:
            raise _fail(source, key, f"must be one of {', '.join(map(str, choices))}; got {value!r}")
        return tp(value) if is_enum else value
    if tp is bool:
        if not isinstance(value, bool):
            raise _fail(source, key, f"must be true or false, got {_describe(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _fail(source, key, f"must be an integer, got {_describe(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise _fail(source, key, f"must be a number, got {_describe(value)}")
        if not math.isfinite(value):
            raise _fail(source, key, f"must be finite, got {value}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise _fail(source, key, f"must be a string, got {_describe(value)}")
        return value
    if origin is tuple:
        (item_tp, _ellipsis) = get_args(tp)
        if not isinstance(value, list | tuple):
            raise _fail(source, key, f"must be a list, got {_describe(value)}")
        return tuple(_coerce(item_tp, v, source, f"{key}[{i}]") for i, v in enumerate(value))
    if origin in (Union, types.UnionType):
        raise _fail(source, key, "internal: unions are not supported in the schema")
    if origin in (Mapping, dict) or tp is Mapping:
        if not isinstance(value, Mapping):
            raise _fail(source, key, f"must be a mapping, got {_describe(value)}")
        return dict(value)
    raise _fail(source, key, f"internal: unsupported schema type {tp!r}")


def _check_cross_fields(cfg: Config, source: str) -> None:
    """Rules that involve more than one key."""
    period, dt = cfg.control.period_s, cfg.rig.substep_s
    n = period / dt
    if dt > period or abs(n - round(n)) > 1e-6 * n:
        raise _fail(
            source,
            "rig.substep_s",
            f"must divide control.period_s ({period:g} s) into whole steps; got {dt:g} s",
        )
    wdt = cfg.rig.mesh_frequency_rad_s * dt
    if cfg.rig.gear.backlash_deg >= 90.0:
        raise _fail(source, "rig.gear.backlash_deg", f"must be < 90 degrees, got {cfg.rig.gear.backlash_deg}")
    if wdt > 0.2:
        raise _fail(
            source,
            "rig.substep_s",
            f"too coarse for the mesh resonance: omega*dt = {wdt:.3f} (> 0.2, the fixed-step integrator"
            " would be inaccurate or unstable); use a smaller substep",
        )
    nyquist = 0.5 / period
    if cfg.control.velocity_filter_hz >= nyquist:
        raise _fail(
            source,
            "control.velocity_filter_hz",
            f"must be below the control Nyquist frequency {nyquist:g} Hz, got {cfg.control.velocity_filter_hz:g}",
        )
    if cfg.control.allocation.is_dad and cfg.control.preload_nm <= 0:
        raise _fail(
            source,
            "control.preload_nm",
            f"must be > 0 for allocation {cfg.control.allocation} (it is what keeps the mesh closed)",
        )
    ref = cfg.control.reference
    if ref.type == "sine" and ref.frequency_hz <= 0:
        raise _fail(source, "control.reference.frequency_hz", "must be > 0 for a sine reference")
    if ref.type == "chirp":
        if ref.sweep_time_s <= 0:
            raise _fail(source, "control.reference.sweep_time_s", "must be > 0 for a chirp reference")
        if ref.end_frequency_hz <= 0:
            raise _fail(source, "control.reference.end_frequency_hz", "must be > 0 for a chirp reference")
    if len(cfg.drives) != 2:
        raise _fail(
            source, "drives", f"must list exactly two drives (drive and anti-drive), got {len(cfg.drives)}"
        )
    ids = [d.node_id for d in cfg.drives]
    if len(set(ids)) != len(ids):
        raise _fail(source, "drives", f"node ids must differ, got {ids}")
    names = [d.name for d in cfg.drives]
    if len(set(names)) != len(names):
        raise _fail(source, "drives", f"names must differ, got {names}")
    profiles = [str(d.profile) for d in cfg.drives]
    if len(set(profiles)) != 1:
        raise _fail(source, "drives", f"all drives must share one profile, got {', '.join(profiles)}")
    _check_node_ids(cfg, source)
    _check_load_encoder(cfg, source)
    for i, d in enumerate(cfg.drives):
        if d.eds and not d.eds_path.is_file():
            raise _fail(source, f"drives[{i}].eds", f"no such EDS file: {d.eds}")
    if cfg.firmware.watchdog_s < period:
        raise _fail(source, "firmware.watchdog_s", f"must be at least one control period ({period:g} s)")
    for key, problem in fault_problems(cfg):
        raise _fail(source, key, problem)
    _check_identify(cfg, source)


def _check_identify(cfg: Config, source: str) -> None:
    """``identify:``: each sweep speed > 0 and the excursions inside the angle window."""
    ident = cfg.identify
    if not ident.sweep_speeds_rad_s or any(v <= 0 for v in ident.sweep_speeds_rad_s):
        raise _fail(
            source,
            "identify.sweep_speeds_rad_s",
            f"must be a non-empty list of speeds > 0, got {list(ident.sweep_speeds_rad_s)}",
        )
    for key in ("sweep_amplitude_rad", "swing_angle_rad", "backlash_travel_rad"):
        value = getattr(ident, key)
        if value >= ident.window_rad:
            raise _fail(
                source,
                f"identify.{key}",
                f"must be inside identify.window_rad ({ident.window_rad:g} rad), got {value:g}",
            )
    if ident.current_limit_a > cfg.rig.drive.current_limit_a:
        raise _fail(
            source,
            "identify.current_limit_a",
            f"must not exceed rig.drive.current_limit_a"
            f" ({cfg.rig.drive.current_limit_a:g} A), got {ident.current_limit_a:g}",
        )


def _check_node_ids(cfg: Config, source: str) -> None:
    """Node id ranges per profile: an ODrive axis has 6 bits (0..63), CANopen and native 1..127."""
    for i, d in enumerate(cfg.drives):
        if d.profile is DriveProfile.ODRIVE and d.node_id > 0x3F:
            raise _fail(source, f"drives[{i}].node_id", f"must be an ODrive node id 0..63, got {d.node_id}")
        if d.profile is not DriveProfile.ODRIVE and d.node_id < 1:
            raise _fail(source, f"drives[{i}].node_id", f"must be a CAN node id 1..127, got {d.node_id}")


def _check_load_encoder(cfg: Config, source: str) -> None:
    """A CiA 406 encoder: a CANopen node id, the law's counts per turn, ids apart from the axes'."""
    enc = cfg.load_encoder
    if not enc.present:
        return
    if not 1 <= enc.node_id <= 0x7F:
        raise _fail(source, "load_encoder.node_id", f"must be a CANopen node id 1..127, got {enc.node_id}")
    native = [d.node_id for d in cfg.drives if d.profile is DriveProfile.NATIVE]
    if (
        enc.node_id in native
    ):  # its TPDO1 (0x180 + node) and heartbeat would be that drive's FEEDBACK and STATUS
        raise _fail(
            source,
            "load_encoder.node_id",
            f"{enc.node_id} is a native drive's node id (its FEEDBACK and STATUS ids); choose another",
        )
    cpr = cfg.rig.sensors.load_encoder_cpr
    if enc.counts_per_turn not in (0, cpr):
        raise _fail(
            source,
            "load_encoder.counts_per_turn",
            f"must equal rig.sensors.load_encoder_cpr ({cpr}, the law's resolution) or be 0, got {enc.counts_per_turn}",
        )
    if enc.eds and not enc.eds_path.is_file():
        raise _fail(source, "load_encoder.eds", f"no such EDS file: {enc.eds}")
    ids = {0x080: "SYNC"} | {
        base + enc.node_id: what
        for base, what in (
            (0x080, "EMCY"),
            (0x180, "TPDO1"),
            (0x580, "SDO"),
            (0x600, "SDO"),
            (0x700, "heartbeat"),
        )
    }
    for i, d in enumerate(cfg.drives):
        # An axis reads every id of its node as a command (a TPDO landing on 0x10 would start
        # anticogging); CAN Simple keeps command 0 free for CANopen's NMT, SYNC and heartbeats.
        for cmd in range(1, 32):
            cob = d.node_id << 5 | cmd
            if cob in ids:
                raise _fail(
                    source,
                    f"drives[{i}].node_id",
                    f"ODrive node {d.node_id} command 0x{cmd:02X} has id 0x{cob:03X}, the load encoder's"
                    f" {ids[cob]}; choose other node ids",
                )


def to_dict(obj: Any) -> Any:
    """Plain-data (YAML/JSON-able) form of a config object."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {
            f.name: to_dict(getattr(obj, f.name))
            for f in dataclasses.fields(obj)
            if not f.metadata.get("internal")
        }
    if isinstance(obj, enum.Enum):
        return obj.value  # the YAML string (safe_dump refuses enum members)
    if isinstance(obj, tuple | list):
        return [to_dict(v) for v in obj]
    if isinstance(obj, Mapping):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


# --- summary ------------------------------------------------------------------------------

_STANDARD_GRAVITY = 9.80665
"""m/s², as the physics and the law use it (this module imports neither)."""
OMEGA_DT_ADVICE = 0.05
"""Above this mesh ω·dt (but below the 0.2 that is refused) a smaller substep is advised."""


def rig_summary(cfg: Config) -> dict[str, Any]:
    """Key derived numbers of a rig (what ``dad-hil check-config`` prints): pendulum, its
    time scale (:func:`_pendulum_time_scale`), gear and mesh resonance, ω·dt, torque per drive, control, reference,
    drives and bus."""
    rig, ctl = cfg.rig, cfg.control
    n = rig.gear.ratio
    torque_max = rig.drive.current_limit_a * rig.motor.torque_constant_nm_per_a * n * rig.gear.efficiency
    pendulum = rig.pendulum
    return {
        "file": cfg.source,
        "pendulum": f"{pendulum.configuration} {pendulum.kind}, m={pendulum.mass_kg:g} kg, "
        f"l={pendulum.length_m:g} m, J={pendulum.inertia_kgm2:.4g} kg·m²",
        **_pendulum_time_scale(pendulum),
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


def _pendulum_time_scale(pendulum: PendulumConfig) -> dict[str, float]:
    """A hanging pendulum's small-angle period 2π·sqrt(J/(m g l)); an inverted one has none (it
    falls): the time constant of its unstable mode, 1/sqrt(m g l/J) (e-folding time of the fall)."""
    rate = math.sqrt(pendulum.mass_kg * _STANDARD_GRAVITY * pendulum.com_distance_m / pendulum.inertia_kgm2)
    if pendulum.configuration == "inverted":
        return {"unstable_time_constant_s": 1.0 / rate}
    return {"small_angle_period_s": 2 * math.pi / rate}
