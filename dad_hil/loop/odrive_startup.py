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

from dad_hil.errors import DadHilError, SafetyStop
from dad_hil.loop import cia406
from dad_hil.loop.drives import send_each, shutdown_outcome
from dad_hil.wire import odrive as w
from dad_hil.wire.odrive import AxisState, ControlMode, InputMode

if TYPE_CHECKING:
    from dad_hil.loop.odrive import OdriveDrives

__all__ = ["encoder_sdo", "read_errors", "shutdown", "startup"]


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


def encoder_sdo(d: OdriveDrives) -> cia406.ExpeditedSdo | None:
    """The load encoder's SDO port: expedited transfers answered while :func:`_wait` receives
    (no notifier thread runs here); None without an encoder."""
    from dad_hil.loop.odrive import ERROR_READ_S

    if d.encoder is None:
        return None
    timeout = max(ERROR_READ_S, d.cfg.realtime.startup_timeout_s)
    return cia406.ExpeditedSdo(d.link, d.encoder, timeout, lambda t, done: _wait(d, t, done))


def startup(d: OdriveDrives, clear_faults: bool) -> None:
    """Bring every axis to CLOSED_LOOP_CONTROL in torque control, or refuse in one line."""
    timeout = d.cfg.realtime.startup_timeout_s
    if d.encoder_frames is not None and d.encoder_frames.sdo is not None:
        cia406.configure_encoder(d.cfg, d.link, d.encoder_frames.sdo)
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
    cia406.stop_encoder(d.cfg, link)  # no more TPDOs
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
