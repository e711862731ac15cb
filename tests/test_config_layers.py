"""Config overlays (``--config`` repeated) and ``--set KEY=VALUE``: merged, validated like a file,
errors naming the layer that gave the key (:mod:`dad_hil.config_layers`)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dad_hil import cli
from dad_hil.commands import COMMANDS
from dad_hil.config import ConfigError, default_config_path, load_config
from dad_hil.config_layers import load_layers, parse_set


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_a_partial_file_alone_is_an_overlay_over_the_shipped_default(tmp_path: Path) -> None:
    overlay = _write(tmp_path, "backlash.yaml", "rig:\n  gear:\n    backlash_deg: 0.5\n")
    layered = load_layers([overlay])
    default = load_config()
    assert layered.config.rig.gear.backlash_deg == 0.5
    # Everything else is the default's: the overlay merged key by key, not section by section.
    assert layered.config.rig.gear.ratio == default.rig.gear.ratio
    assert layered.config.control == default.control
    assert layered.sources == (str(default_config_path()), str(overlay))


def test_a_whole_first_file_is_the_base_and_later_files_win(tmp_path: Path) -> None:
    base_text = default_config_path().read_text(encoding="utf-8").replace("mass_kg: 0.3", "mass_kg: 0.4")
    base = _write(tmp_path, "base.yaml", base_text)
    one = _write(tmp_path, "one.yaml", "control:\n  preload_nm: 0.2\n  gains: {k1: 50.0}\n")
    two = _write(tmp_path, "two.yaml", "control:\n  preload_nm: 0.3\n")
    layered = load_layers([base, one, two])
    cfg = layered.config
    assert layered.sources == (str(base), str(one), str(two))  # no default slipped in under a whole base
    assert cfg.rig.pendulum.mass_kg == 0.4
    assert cfg.control.preload_nm == 0.3  # the later overlay wins
    assert cfg.control.gains.k1 == 50.0 and cfg.control.gains.k2 == load_config().control.gains.k2


def test_set_wins_over_every_file_and_reads_yaml_values(tmp_path: Path) -> None:
    overlay = _write(tmp_path, "o.yaml", "control:\n  preload_nm: 0.2\n")
    cfg = load_layers(
        [overlay],
        ["control.preload_nm=0.05", "control.allocation=single", "control.friction_feedforward=false"],
    ).config
    assert cfg.control.preload_nm == 0.05
    assert cfg.control.allocation == "single"
    assert cfg.control.friction_feedforward is False


def test_set_with_an_unknown_key_names_the_argument() -> None:
    with pytest.raises(ConfigError) as err:
        load_layers([], ["rig.gear.backlash_dg=1"])
    assert str(err.value).startswith(
        "--set rig.gear.backlash_dg=1: unknown key rig.gear.backlash_dg (known here:"
    )


def test_set_with_a_bad_value_names_the_argument_and_the_rule() -> None:
    with pytest.raises(ConfigError) as err:
        load_layers([], ["rig.pendulum.mass_kg=-0.3"])
    assert str(err.value) == "--set rig.pendulum.mass_kg=-0.3: rig.pendulum.mass_kg: must be > 0, got -0.3"
    with pytest.raises(ConfigError) as err:
        load_layers([], ["control.friction_feedforward=maybe"])
    assert (
        "--set control.friction_feedforward=maybe: control.friction_feedforward: must be true or false"
        in str(err.value)
    )


def test_an_overlay_with_an_unknown_key_or_bad_value_is_named(tmp_path: Path) -> None:
    typo = _write(tmp_path, "typo.yaml", "rig:\n  gear:\n    backlash_dg: 0.5\n")
    with pytest.raises(ConfigError) as err:
        load_layers([typo])
    assert str(err.value).startswith(f"{typo}: rig.gear.backlash_dg: unknown key")
    bad = _write(tmp_path, "bad.yaml", "rig:\n  gear:\n    ratio: zero\n")
    with pytest.raises(ConfigError) as err:
        load_layers([bad])
    assert str(err.value) == f"{bad}: rig.gear.ratio: must be a number, got str 'zero'"


def test_a_cross_field_rule_applies_to_the_merged_result(tmp_path: Path) -> None:
    # The default is fine and so is the period alone; together they break the substep rule.
    with pytest.raises(ConfigError) as err:
        load_layers([], ["control.period_s=0.00015"])
    assert "must divide control.period_s" in str(err.value)


def test_set_argument_of_the_wrong_shape_is_refused() -> None:
    with pytest.raises(ValueError, match="expected KEY=VALUE"):
        parse_set("rig.gear.backlash_deg")
    with pytest.raises(ConfigError, match=r"^--set =1: expected KEY=VALUE"):
        load_layers([], ["=1"])


def test_check_config_lists_the_layers_and_checks_the_merged_result(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    overlay = _write(tmp_path, "o.yaml", "rig:\n  gear:\n    backlash_deg: 0.5\n")
    argv = ["check-config", str(overlay), "--set", "control.preload_nm=0.2", "--json"]
    assert cli.main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["sources"] == [str(default_config_path()), str(overlay), "--set control.preload_nm=0.2"]
    assert "backlash 0.5°" in out["gear"] and "preload 0.2 N·m" in out["control"]
    assert cli.main(["check-config", "--set", "rig.gear.backlash_dg=1"]) == cli.EXIT_ERROR
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("dad-hil: error: --set rig.gear.backlash_dg=1: unknown key")


def test_simulate_takes_overlays_and_sets(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    overlay = _write(tmp_path, "o.yaml", "control:\n  allocation: single\n")
    argv = ["simulate", "--config", str(overlay), "--set", "control.duration_s=0.05", "--json"]
    argv += ["--out", str(tmp_path / "out")]
    assert cli.main(argv) == 0
    assert json.loads(capsys.readouterr().out)["allocation"] == "single"


@pytest.mark.parametrize("name", [c.name for c in COMMANDS])
def test_every_command_with_a_config_takes_repeated_config_and_set(name: str) -> None:
    parser = cli.build_parser(load=(name,))
    sub = parser._subparsers._group_actions[0].choices[name]  # type: ignore[union-attr]
    options = {s for a in sub._actions for s in a.option_strings}
    assert {"--config", "--set"} <= options
    config = next(a for a in sub._actions if "--config" in a.option_strings)
    assert config.__class__.__name__ == "_AppendAction"
