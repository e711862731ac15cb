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


@pytest.mark.parametrize("interface", ["kvaser", "pcan", "gs_usb", "slcan"])
def test_a_vendor_interface_without_its_driver_is_one_line_naming_it(
    interface: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """python-can's kvaser module raised NameError (a canlib function it never loaded) and
    logged "Kvaser canlib is unavailable." as a bare stderr line; both now make one BusOpenError."""
    try:
        bus = open_bus(interface, "0", 1_000_000)
    except BusOpenError as exc:
        text = str(exc)
        assert text.startswith(f"cannot open CAN bus interface {interface} channel 0: ")
        assert "\n" not in text
    else:  # a machine with the vendor's library and an adapter: nothing to check
        bus.shutdown()
        pytest.skip(f"{interface} opened on this machine")
    assert capsys.readouterr().err == ""  # python-can's own warnings are folded into the error
