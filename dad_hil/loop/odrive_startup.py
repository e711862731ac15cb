"""Start-up, shutdown and the errors read out of ODrive axes (:class:`dad_hil.loop.odrive.OdriveDrives`).

The steps and their refusals are those of :mod:`dad_hil.loop.odrive`'s docstring. Every wait
receives through the drives' own :meth:`~dad_hil.loop.odrive.OdriveDrives.classify` (so the
heartbeats and error answers land where the cycle keeps them) and keeps each axis's watchdog
fed with an RTR Get_Iq at least every 40 % of ``firmware.watchdog_s``: in lockstep no
Set_Input_Torque may be sent before the cycle starts, as each pair of them is a tick of the rig.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import TYPE_CHECKING

import can

from dad_hil.errors import DadHilError, SafetyStop
from dad_hil.loop.drives import send_each, shutdown_outcome
from dad_hil.wire import odrive as w
from dad_hil.wire.odrive import AxisState, ControlMode, InputMode

if TYPE_CHECKING:
    from dad_hil.loop.odrive import OdriveDrives

__all__ = ["read_errors", "shutdown", "startup"]


def _wait(d: OdriveDrives, timeout: float, done: Callable[[], bool]) -> bool:
    """Receive (feeding the watchdogs) until ``done()`` or ``timeout``; True when done."""
    link, clock = d.link, d.link.clock
    end = clock() + timeout
    feed_every = 0.4 * d.cfg.firmware.watchdog_s
    next_feed = clock()
    while not done():
        now = clock()
        if now >= end:
            return False
        if now >= next_feed:
            next_feed = now + feed_every
            for n in d.nodes:
                link.send(d._msg(n, w.GET_IQ, rtr=True))
        msg = link.recv(min(end, next_feed) - clock())
        if msg is not None:
            d.classify(msg)
    return True


def read_errors(d: OdriveDrives, n: int) -> str:
    """Axis ``n``'s motor and encoder errors, asked with RTR frames (``"motor error X, encoder
    error Y"``; ``"not answered"`` for what did not come within :data:`ERROR_READ_S`)."""
    from dad_hil.loop.odrive import ERROR_READ_S

    d._errors.pop(n, None)
    with contextlib.suppress(Exception):
        d.link.send(d._msg(n, w.GET_MOTOR_ERROR, rtr=True))
        d.link.send(d._msg(n, w.GET_ENCODER_ERROR, rtr=True))
        _wait(d, ERROR_READ_S, lambda: None not in d._errors.get(n, (None, None)))
    motor, encoder = d._errors.get(n, (None, None))
    m = "not answered" if motor is None else w.error_names(motor, w.MOTOR_ERRORS)
    e = "not answered" if encoder is None else w.error_names(encoder, w.ENCODER_ERRORS)
    return f"motor error {m}, encoder error {e}"


def _sdo(d: OdriveDrives, request: bytes, what: str) -> bytes:
    """One expedited SDO exchange with the load encoder; its answer, or a one-line refusal."""
    from dad_hil.loop.odrive import ERROR_READ_S

    n = d.encoder
    assert n is not None
    d._sdo = None
    d.link.send(can.Message(arbitration_id=0x600 + n, data=request, is_extended_id=False))
    if not _wait(d, max(ERROR_READ_S, d.cfg.realtime.startup_timeout_s), lambda: d._sdo is not None):
        raise SafetyStop(f"load encoder (CiA 406 node {n}): no SDO answer for {what}; is it on this bus?")
    answer = d._sdo or b""
    if answer[:1] == b"\x80":
        from dad_hil.wire.cia402 import sdo_abort_text

        code = int.from_bytes(answer[4:8], "little")
        raise SafetyStop(
            f"load encoder (CiA 406 node {n}): {what}: SDO abort 0x{code:08X} ({sdo_abort_text(code)}); start-up refused"
        )
    return answer


def _upload(d: OdriveDrives, index: int, sub: int, what: str) -> int:
    answer = _sdo(d, bytes((0x40, index & 0xFF, index >> 8, sub, 0, 0, 0, 0)), what)
    return int.from_bytes(answer[4:8], "little")


def _download(d: OdriveDrives, index: int, sub: int, value: int, size: int, what: str) -> None:
    command = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]
    payload = value.to_bytes(size, "little") + bytes(4 - size)
    _sdo(d, bytes((command, index & 0xFF, index >> 8, sub)) + payload, what)


def configure_encoder(d: OdriveDrives) -> None:
    """The CiA 406 load encoder by SDO: NMT pre-operational; 0x1000 profile 406; 0x6001 = the
    configured counts per turn; TPDO1 = 0x6004 position value, transmission type 1 (every SYNC);
    0x1017 producer heartbeat = ``firmware.heartbeat_s``; NMT operational."""
    n = d.encoder
    if n is None:
        return
    link, enc = d.link, d.cfg.load_encoder
    link.send(can.Message(arbitration_id=0, data=bytes((0x80, n)), is_extended_id=False))
    device = _upload(d, 0x1000, 0, "device type 0x1000")
    if device & 0xFFFF != 406:
        raise SafetyStop(
            f"load encoder (CiA 406 node {n}): device type 0x1000 = 0x{device:08X} is device profile"
            f" {device & 0xFFFF}, not CiA 406 (an encoder); start-up refused"
        )
    cpr = enc.counts_per_turn or d.cfg.rig.sensors.load_encoder_cpr
    units = _upload(d, 0x6001, 0, "measuring units per revolution 0x6001")
    if units != cpr:
        raise SafetyStop(
            f"load encoder (CiA 406 node {n}): measuring units per revolution 0x6001 = {units},"
            f" the config says {cpr}; start-up refused"
        )
    for index, sub, value, size in (
        (0x1800, 1, 0x80000180 + n, 4),  # TPDO1 invalid while it is mapped
        (0x1A00, 0, 0, 1),
        (0x1A00, 1, 0x60040020, 4),  # 0x6004 position value, 32 bits
        (0x1A00, 0, 1, 1),
        (0x1800, 2, 1, 1),  # synchronous, every SYNC
        (0x1800, 1, 0x180 + n, 4),
        (0x1017, 0, round(d.cfg.firmware.heartbeat_s * 1000), 2),
    ):
        _download(d, index, sub, value, size, f"0x{index:04X}:{sub}")
    link.send(can.Message(arbitration_id=0, data=bytes((0x01, n)), is_extended_id=False))


def startup(d: OdriveDrives, clear_faults: bool) -> None:
    """Bring every axis to CLOSED_LOOP_CONTROL in torque control, or refuse in one line."""
    timeout = d.cfg.realtime.startup_timeout_s
    configure_encoder(d)
    if clear_faults:
        for n in d.nodes:
            d.link.send(d._msg(n, w.CLEAR_ERRORS))
    d.heartbeats.clear()
    if not _wait(d, timeout, lambda: all(n in d.heartbeats for n in d.nodes)):
        missing = ", ".join(d._who(n) for n in d.nodes if n not in d.heartbeats)
        raise SafetyStop(
            f"no heartbeat within {timeout:g} s from {missing} on {d.link.name}"
            " (missing heartbeat); is the ODrive powered, on this bus, with this node id?"
        )
    if clear_faults:  # the heartbeats that crossed Clear_Errors may still show the error
        d.heartbeats.clear()
        _wait(d, timeout, lambda: all(n in d.heartbeats for n in d.nodes))
    for n in d.nodes:
        hb = d.heartbeats[n]
        if hb.axis_error:
            raise SafetyStop(
                f"{d._who(n)} reports axis error {w.error_names(hb.axis_error, w.AXIS_ERRORS)}"
                f" (0x{hb.axis_error:X}), {read_errors(d, n)}, at start-up;"
                " clear it with --clear-faults once the cause is fixed"
            )
        if hb.axis_state != AxisState.IDLE:
            raise SafetyStop(
                f"{d._who(n)} is in axis state {hb.state_name} at start-up, expected IDLE"
                " (wrong axis state: another master driving it, or a calibration running?)"
            )
    _closed_loop(d, timeout)


def _closed_loop(d: OdriveDrives, timeout: float) -> None:
    """Torque mode, CLOSED_LOOP_CONTROL, confirmed by a fresh heartbeat of each axis."""
    link = d.link
    for n in d.nodes:
        link.send(
            d._msg(
                n,
                w.SET_CONTROLLER_MODE,
                w.pack_controller_mode(ControlMode.TORQUE_CONTROL, InputMode.PASSTHROUGH),
            )
        )
        if not link.send(d._msg(n, w.SET_AXIS_STATE, w.pack_u32(AxisState.CLOSED_LOOP_CONTROL))):
            raise DadHilError(f"{link.name}: cannot send Set_Axis_State to {d._who(n)}")
    d.heartbeats.clear()

    def confirmed() -> bool:
        hbs = [d.heartbeats.get(n) for n in d.nodes]
        if any(hb is not None and hb.axis_error for hb in hbs):
            return True
        return all(hb is not None and hb.axis_state == AxisState.CLOSED_LOOP_CONTROL for hb in hbs)

    _wait(d, timeout, confirmed)
    for n in d.nodes:
        hb = d.heartbeats.get(n)
        if hb is not None and hb.axis_error:
            raise SafetyStop(
                f"{d._who(n)} refused CLOSED_LOOP_CONTROL: axis error"
                f" {w.error_names(hb.axis_error, w.AXIS_ERRORS)} (0x{hb.axis_error:X}), {read_errors(d, n)}"
            )
        if hb is None or hb.axis_state != AxisState.CLOSED_LOOP_CONTROL:
            seen = "no heartbeat" if hb is None else hb.state_name
            raise SafetyStop(
                f"{d._who(n)} did not enter CLOSED_LOOP_CONTROL within {timeout:g} s (heartbeat: {seen})"
            )
    for n in d.nodes:  # zero torques: the watchdogs start cleanly (and, in lockstep, the first tick)
        link.send(d.setpoint(n, 0.0, 0))


def _left(d: OdriveDrives, n: int) -> bool:
    """A heartbeat of axis ``n`` came and shows it out of CLOSED_LOOP_CONTROL (one that was on
    its way before Set_Axis_State IDLE arrived still shows it in)."""
    hb = d.heartbeats.get(n)
    return hb is not None and hb.axis_state != AxisState.CLOSED_LOOP_CONTROL


def shutdown(d: OdriveDrives) -> dict[str, str]:
    """Torque 0, then IDLE, to every axis; each axis's state from its next heartbeat. Never raises."""
    link = d.link
    refused = send_each(
        link,
        [(n, d.setpoint(n, 0.0, 0)) for n in d.nodes]
        + [(n, d._msg(n, w.SET_AXIS_STATE, w.pack_u32(AxisState.IDLE))) for n in d.nodes],
    )
    d._cyclic = False
    if d.encoder is not None:  # no more TPDOs
        with contextlib.suppress(Exception):
            link.send(can.Message(arbitration_id=0, data=bytes((0x80, d.encoder)), is_extended_id=False))
    d.heartbeats.clear()
    with contextlib.suppress(Exception):
        _wait(
            d, 1.5 * d.cfg.firmware.heartbeat_s, lambda: all(_left(d, n) for n in d.nodes if n not in refused)
        )
    if d._failed is not None:  # an axis error stopped the run: its motor and encoder errors name it
        d.failed_errors = read_errors(d, d._failed)
    return {d.names[n]: _outcome(refused.get(n), d.heartbeats.get(n)) for n in d.nodes}


def _outcome(refused: str | None, hb: w.Heartbeat | None) -> str:
    """One axis's shutdown: a refusal or no answer in the native words
    (:func:`~dad_hil.loop.drives.shutdown_outcome`), else its Heartbeat's state and axis error."""
    if refused is not None or hb is None:
        return shutdown_outcome(refused, None, sent="zero torque and IDLE")
    err = "" if not hb.axis_error else f", axis error {w.error_names(hb.axis_error, w.AXIS_ERRORS)}"
    return f"{hb.state_name}{err}"
