"""A config built from layers: a base file, partial YAML overlays, and ``KEY=VALUE`` overrides.

``dad-hil ... --config base.yaml --config overlay.yaml --set rig.gear.backlash_deg=0.5``:

- The **base** is the first file when it is a whole config -- it has both the ``rig`` and the
  ``control`` section -- read as it stands (nothing of the shipped default leaks into it). A first
  file without one of them is itself an overlay, over the shipped default (so a YAML holding only
  the key to change works alone). With no file at all, the base is the shipped default.
- Every later file is an **overlay**, deep-merged over what came before: a mapping merges key by
  key, anything else (a number, a string, a list such as ``drives`` or ``faults``) replaces.
- Each ``--set KEY=VALUE`` then sets one dotted key; the value is read as YAML (``0.5`` is a
  number, ``true`` a boolean, ``single`` a string, ``[1, 2]`` a list).

The merged whole is validated exactly like a single file (:func:`dad_hil.config.parse_config`),
once, so every rule -- unknown keys, types, ranges, cross-field rules -- applies to the result. An
error names the layer that gave the offending key: the overlay file, or the ``--set`` argument
(``--set rig.gear.backlash_dg=1: unknown key rig.gear.backlash_dg (known here: ...)``).
"""

from __future__ import annotations

import copy
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from dad_hil.config import Config, ConfigError, default_config_path, parse_config, read_yaml, set_dotted

__all__ = ["Layer", "LayeredConfig", "is_whole", "load_layers", "parse_set"]

_WHOLE_SECTIONS = ("rig", "control")
"""The required sections: a file with both is a whole config, one without either is an overlay."""

_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*")


@dataclass(frozen=True)
class Layer:
    """One layer: its label in messages (a file path, or ``--set KEY=VALUE``) and its mapping."""

    label: str
    raw: Mapping[str, Any]


@dataclass(frozen=True)
class LayeredConfig:
    """The validated config and the layers it was merged from, base first."""

    config: Config
    sources: tuple[str, ...]


def parse_set(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` → (dotted key, YAML value); a ``ValueError`` saying what is wrong otherwise."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ValueError(f"expected KEY=VALUE (e.g. rig.gear.backlash_deg=0.5), got {text!r}")
    if not _KEY.fullmatch(key):
        raise ValueError(f"{key!r} is not a dotted config key (e.g. rig.gear.backlash_deg)")
    try:
        return key, yaml.safe_load(value) if value.strip() else None
    except yaml.YAMLError:
        raise ValueError(f"{key}: {value.strip()!r} is not a YAML value") from None


def is_whole(raw: Any) -> bool:
    """Whether a file's mapping is a whole config (has every required section), not an overlay."""
    return isinstance(raw, Mapping) and all(s in raw for s in _WHOLE_SECTIONS)


def load_layers(files: Sequence[str | Path] = (), sets: Sequence[str] = ()) -> LayeredConfig:
    """The config of ``--config FILE`` (repeatable, later wins) and ``--set KEY=VALUE`` (repeatable).

    See the module docstring for the rules. Raises ``ConfigError`` naming the file or argument.
    """
    layers = [Layer(str(p), _file_mapping(Path(p))) for p in files]
    if not layers or not is_whole(layers[0].raw):
        default = default_config_path()
        layers.insert(0, Layer(str(default), _file_mapping(default)))
    for text in sets:
        try:
            key, value = parse_set(text)
        except ValueError as exc:
            raise ConfigError(f"--set {text}: {exc}") from None
        one: dict[str, Any] = {}
        set_dotted(one, key, value)
        layers.append(Layer(f"--set {text}", one))
    merged: dict[str, Any] = {}
    origin: dict[str, str] = {}
    for layer in layers:
        _merge(merged, layer.raw, layer.label, origin, "")
    source = " + ".join(layer.label for layer in layers)
    try:
        cfg = parse_config(merged, source=layers[0].label if len(layers) == 1 else source)
    except ConfigError as exc:
        if len(layers) == 1 or exc.key is None or exc.problem is None:
            raise
        raise _attributed(exc.key, exc.problem, origin, layers[0].label) from None
    return LayeredConfig(cfg, tuple(layer.label for layer in layers))


def _file_mapping(p: Path) -> Mapping[str, Any]:
    """A file's YAML, which must be a mapping of sections (an empty file is an empty overlay)."""
    raw = read_yaml(p)
    if raw is None:
        return {}
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{p}: top level must be a mapping of sections, got {type(raw).__name__}")
    return raw


def _merge(
    into: dict[str, Any], over: Mapping[str, Any], label: str, origin: dict[str, str], prefix: str
) -> None:
    """Deep-merge ``over`` into ``into``, noting in ``origin`` which layer gave every key path."""
    for key, value in over.items():
        path = f"{prefix}.{key}" if prefix else str(key)
        origin[path] = label
        if isinstance(value, Mapping) and isinstance(into.get(key), dict):
            _merge(into[key], value, label, origin, path)
        else:
            # A copy: a later layer merging into this one must not change the layer it came from.
            into[key] = copy.deepcopy(dict(value)) if isinstance(value, Mapping) else copy.deepcopy(value)
            for sub in _paths(value, path):
                origin[sub] = label


def _paths(value: Any, prefix: str) -> list[str]:
    """Every key path under a mapping ``value`` (none for anything else)."""
    if not isinstance(value, Mapping):
        return []
    out = []
    for key, sub in value.items():
        path = f"{prefix}.{key}"
        out += [path, *_paths(sub, path)]
    return out


def _attributed(key: str, problem: str, origin: Mapping[str, str], base: str) -> ConfigError:
    """The merged config's error, told against the layer that gave ``key`` (or its nearest section)."""
    path = re.sub(r"\[\d+\]", "", key)  # drives[1].node_id: the list came whole from one layer
    while path and path not in origin:
        path = path.rpartition(".")[0]
    label = origin.get(path, base)
    if label.startswith("--set ") and problem.startswith("unknown key"):
        # The key is the argument's own: say which, as the user typed it.
        err = ConfigError(f"{label}: unknown key {key}{problem[len('unknown key') :]}")
    else:
        err = ConfigError(f"{label}: {key or '<top>'}: {problem}")
    err.key, err.problem = key, problem
    return err
