"""``bus.interface: auto`` defers to python-can's own configuration where dad-hil says nothing."""

from __future__ import annotations

import pytest

from dad_hil.config import Config
from dad_hil.errors import BusOpenError
from dad_hil.transport.bus import open_bus, resolve_bus


def test_auto_takes_python_can_environment(default_cfg: Config, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "from-python-can-env")
    spec = resolve_bus(default_cfg, None, "auto")
    assert (spec.interface, spec.channel) == ("virtual", "from-python-can-env")
    bus = open_bus(*spec)  # and it really opens
    try:
        assert bus.channel_info
    finally:
        bus.shutdown()
    # the command line still wins over python-can's channel
    assert resolve_bus(default_cfg, "vcanX", "auto").channel == "vcanX"


def test_auto_without_python_can_config_is_one_clear_error(
    default_cfg: Config, monkeypatch: pytest.MonkeyPatch, tmp_path: object
) -> None:
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.chdir(str(tmp_path))
    with pytest.raises(BusOpenError, match="names no interface"):
        resolve_bus(default_cfg, None, "auto")
