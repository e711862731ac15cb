"""Config validation: every kind of bad value is rejected with one line naming file and key."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from dad_hil.config import (
    Config,
    ConfigError,
    Estimator,
    FrictionCompensation,
    FrictionModel,
    default_config_path,
    load_config,
    parse_config,
    to_dict,
)
from dad_hil.control.allocations import Allocation


def _raw() -> dict[str, Any]:
    return yaml.safe_load(default_config_path().read_text())


def _set(raw: dict[str, Any], dotted: str, value: Any) -> None:
    *parents, leaf = dotted.split(".")
    node = raw
    for p in parents:
        node = node[p]
    if value is _DELETE:
        del node[leaf]
    else:
        node[leaf] = value


_DELETE = object()

BAD = [
    # (dotted key, value, fragment the message must contain)
    ("rig.pendulum.mass_kg", -0.3, "must be > 0"),
    ("rig.pendulum.mass_kg", 0, "must be > 0"),
    ("rig.pendulum.length_m", 0.0, "must be > 0"),
    ("rig.gear.ratio", 0, "must be > 0"),
    ("rig.gear.ratio", -66, "must be > 0"),
    ("rig.gear.backlash_deg", -0.1, "must be >= 0"),
    ("control.period_s", 0, "must be > 0"),
    ("control.period_s", -0.001, "must be > 0"),
    ("rig.drive.current_limit_a", 0, "must be > 0"),
    ("rig.drive.supply_voltage_v", -24, "must be > 0"),
    ("rig.motor.resistance_ohm", 0, "must be > 0"),
    ("rig.motor.rotor_inertia_kgm2", 0, "must be > 0"),
    ("rig.gear.stiffness_nm_per_rad", 0, "must be > 0"),
    ("rig.gear.damping_nms", -1, "must be >= 0"),
    ("rig.gear.efficiency", 1.2, "(0, 1]"),
    ("rig.sensors.load_encoder_cpr", 0, "must be > 0"),
    ("rig.substep_s", 0.0003, "must divide control.period_s"),
    ("rig.substep_s", 0.002, "must divide control.period_s"),
    ("rig.substep_s", 0.001, "too coarse for the mesh resonance"),
    ("control.velocity_filter_hz", 600.0, "Nyquist"),
    ("control.preload_nm", 0.0, "must be > 0 for allocation dad-constant"),
    ("control.preload_nm", -0.1, "must be >= 0"),
    # wrong types
    ("rig.pendulum.mass_kg", "heavy", "must be a number"),
    ("rig.pendulum.mass_kg", True, "must be a number"),
    ("rig.pendulum.mass_kg", None, "must be a number"),
    ("rig.sensors.load_encoder_cpr", 4000.5, "must be an integer"),
    ("rig.pendulum", 3, "must be a mapping"),
    ("rig.pendulum.configuration", "sideways", "must be one of inverted, hanging"),
    ("control.allocation", "triple", "must be one of single, dad-constant"),
    ("control.reference.type", "square", "must be one of step, sine, chirp"),
    # unknown and missing keys
    ("rig.pendulum.colour", "red", "unknown key"),
    ("rig.gear.backlash", 1.0, "unknown key"),
    ("rig.pendulum.mass_kg", _DELETE, "missing required value"),
    ("rig.gear.ratio", _DELETE, "missing required value"),
    ("control.period_s", _DELETE, "missing required value"),
    ("rig.motor", _DELETE, "missing required value"),
]


@pytest.mark.parametrize(("key", "value", "fragment"), BAD, ids=[f"{k}={v!r}" for k, v, _ in BAD])
def test_bad_value_names_file_and_key(tmp_path: Path, key: str, value: Any, fragment: str) -> None:
    raw = _raw()
    _set(raw, key, value)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(f"{path}: ")
    # the message names the offending key (or the key the rule is about)
    named = key if fragment not in ("Nyquist",) else "control.velocity_filter_hz"
    assert named in msg
    assert fragment in msg


def test_sine_needs_frequency(tmp_path: Path) -> None:
    raw = _raw()
    raw["control"]["reference"] = {"type": "sine", "amplitude_rad": 0.5}
    path = tmp_path / "sine.yaml"
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(ConfigError, match=r"control\.reference\.frequency_hz: must be > 0"):
        load_config(path)


def test_drives_must_be_two_distinct_nodes(tmp_path: Path) -> None:
    raw = _raw()
    raw["drives"] = [{"name": "a", "node_id": 1}, {"name": "b", "node_id": 1}]
    path = tmp_path / "drives.yaml"
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(ConfigError, match=r"drives: node ids must differ"):
        load_config(path)
    raw["drives"] = [{"name": "a", "node_id": 200}, {"name": "b", "node_id": 1}]
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(ConfigError, match=r"drives\[0\]\.node_id: must be a CAN node id"):
        load_config(path)


def test_yaml_syntax_error_gives_position(tmp_path: Path) -> None:
    path = tmp_path / "broken.yaml"
    path.write_text("rig:\n  pendulum: [unclosed\n")
    with pytest.raises(ConfigError, match=r"invalid YAML at line \d+, column \d+"):
        load_config(path)


def test_missing_file_and_non_mapping(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "nope.yaml")
    path = tmp_path / "list.yaml"
    path.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        load_config(path)


def test_a_binary_file_or_a_folder_is_a_config_error_naming_it(tmp_path: Path) -> None:
    binary = tmp_path / "binary.yaml"
    binary.write_bytes(bytes(range(256)))
    with pytest.raises(
        ConfigError, match=rf"^{re.escape(str(binary))}: not UTF-8 text \(invalid start byte at byte 128\)$"
    ):
        load_config(binary)
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(tmp_path))}: is a folder, not a config file$"):
        load_config(tmp_path)


def test_default_config_is_valid_and_frozen() -> None:
    cfg = load_config()
    assert cfg.substeps_per_period == 10
    with pytest.raises(AttributeError):
        cfg.rig.gear.ratio = 1.0  # type: ignore[misc]


def test_check_config_cli_ok_and_bad(tmp_path: Path) -> None:
    ok = subprocess.run(
        [sys.executable, "-m", "dad_hil", "check-config", str(default_config_path())],
        capture_output=True,
        text=True,
    )
    assert ok.returncode == 0, ok.stderr
    assert "OK" in ok.stdout and "mesh_resonance_hz" in ok.stdout
    raw = _raw()
    raw["rig"]["gear"]["ratio"] = -1
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(raw))
    res = subprocess.run(
        [sys.executable, "-m", "dad_hil", "check-config", str(bad)], capture_output=True, text=True
    )
    assert res.returncode != 0
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert "rig.gear.ratio" in lines[0] and "Traceback" not in res.stderr


def test_choice_keys_load_as_members_and_dump_as_their_strings(default_cfg: Config) -> None:
    """A key with fixed choices holds an enum member in the config and its YAML string in to_dict."""
    assert default_cfg.control.allocation is Allocation.DAD_CONSTANT
    assert default_cfg.control.estimator is Estimator.FUSED
    assert default_cfg.control.friction_compensation is FrictionCompensation.VELOCITY
    assert default_cfg.rig.motor.friction_model is FrictionModel.TANH
    cfg = default_cfg.with_changes(
        **{
            "control.allocation": "single",
            "control.estimator": "load-encoder",
            "control.friction_compensation": "reference",
            "rig.motor.friction_model": "karnopp",
        }
    )
    assert cfg.control.allocation is Allocation.SINGLE
    assert cfg.control.estimator is Estimator.LOAD_ENCODER
    assert cfg.control.friction_compensation is FrictionCompensation.REFERENCE
    assert cfg.rig.motor.friction_model is FrictionModel.KARNOPP
    raw = to_dict(cfg)
    assert type(raw["control"]["allocation"]) is str
    assert type(raw["rig"]["motor"]["friction_model"]) is str
    text = yaml.safe_dump(raw)  # refuses enum members
    assert "allocation: single" in text
    assert parse_config(yaml.safe_load(text)) == cfg
