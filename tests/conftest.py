"""Shared fixtures: the default config, small config variants, unique virtual-bus channels."""

from __future__ import annotations

import uuid
from collections.abc import Callable
from typing import Any

import pytest

from dad_hil.config import Config, load_config


@pytest.fixture(scope="session")
def default_cfg() -> Config:
    """The shipped default rig config."""
    return load_config()


@pytest.fixture
def cfg_with(default_cfg: Config) -> Callable[..., Config]:
    """Factory: the default config with dotted-key overrides, validated like a file."""

    def make(**overrides: Any) -> Config:
        return default_cfg.with_changes(**overrides)

    return make


@pytest.fixture
def channel() -> str:
    """A unique python-can virtual channel name, so tests never hear each other."""
    return f"dad-hil-test-{uuid.uuid4().hex[:12]}"
