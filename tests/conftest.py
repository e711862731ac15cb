"""Shared fixtures: the default config, small config variants, unique virtual-bus channels."""

from __future__ import annotations

import uuid
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from dad_hil import jit
from dad_hil.config import Config, load_config

if jit.COMPILE_NOTICE is not None:
    # In-process tests check stderr exactly, and which of them compiles a kernel first depends on
    # the order and the cache: the first-compile line is tested in subprocesses (test_cold_start).
    jit.COMPILE_NOTICE.said = True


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
def cia402_cfg(cfg_with: Callable[..., Config]) -> Config:
    """The default rig with both drives cia402 (1 ms cycle, 100 ms heartbeats)."""
    return cfg_with(
        drives=[
            {"name": "drive1", "node_id": 1, "profile": "cia402"},
            {"name": "drive2", "node_id": 2, "profile": "cia402"},
        ]
    )


@pytest.fixture
def channel() -> str:
    """A unique python-can virtual channel name, so tests never hear each other.

    It never ends in digits: python-can's log writers read trailing digits of a channel name as
    a channel number, and BLF's is 16 bits (a name ending "...-a1234567" failed the recording
    whenever the random hex happened to end in enough digits)."""
    return f"dad-hil-test-{uuid.uuid4().hex[:12]}-bus"


@pytest.fixture(autouse=True)
def _no_leaked_virtual_bus() -> Iterator[None]:
    """Fail any test that leaves a python-can virtual bus open (python-can's own test habit).

    A bus left open keeps its channel in ``can.interfaces.virtual.channels`` and goes on
    receiving copies of every frame sent on that channel: a leak that later tests would hear.
    """
    import can.interfaces.virtual as virtual

    before = {k for k, v in virtual.channels.items() if v}
    yield
    leaked = {k for k, v in virtual.channels.items() if v} - before
    assert not leaked, f"test left python-can virtual bus(es) open on channel(s) {sorted(map(str, leaked))}"
