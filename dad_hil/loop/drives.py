"""The drives as the control loop sees them: start-up, shutdown, and the safety stops on their frames.

:class:`Drives` is the controller's safety side, apart from the cycle's timing: it enables the
drives and waits until each reports ENABLED (:meth:`Drives.startup`), zeroes and disables them
whatever happened (:meth:`Drives.shutdown`), classifies every received frame (error, malformed
and foreign frames are counted and never used as data; a STATUS that leaves ENABLED stops the
run) and checks each cycle's feedback (:meth:`Drives.take_feedback`: feedback missing for
``realtime.stale_feedback_cycles`` cycles, or a drive reporting FAULT or leaving ENABLED, raises
:class:`~dad_hil.errors.SafetyStop` naming the drive and the reason). A load or motor position
that moved more than the rig can (:mod:`dad_hil.loop.plausibility`) is rejected like missing feedback:
counted, never acted on, and a stop when it lasts as long.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, Any

import can

from dad_hil.config import Config
from dad_hil.errors import DadHilError, SafetyStop
from dad_hil.loop.plausibility import FeedbackGate
from dad_hil.transport.link import Link
from dad_hil.wire.protocol import (
    Command,
    DriveState,
    ErrorFrameError,
    FaultCode,
    FeedbackFrame,
    Protocol,
    ProtocolError,
    StatusFrame,
    Unwrapper,
)

if TYPE_CHECKING:
    from dad_hil.loop.controller import LoopStats

__all__ = ["Drives", "FeedbackCheck", "send_each", "shutdown_outcome", "stop_at"]

SHUTDOWN_DRAIN_S = 0.05
"""How long :meth:`Drives.shutdown` keeps receiving, so a recording has the drives' answers."""


class Drives:
    """The configured drives over ``link``: their start-up, shutdown, frames and feedback.

    Counts into ``stats`` (error, malformed, foreign frames; missed and stale feedback).
    :attr:`counts` holds each drive's unwrapped (load, motor) encoder counts as of its latest
    feedback.
    """

    def __init__(self, cfg: Config, link: Link, proto: Protocol, stats: LoopStats) -> None:
        self.cfg, self.link, self.proto, self.stats = cfg, link, proto, stats
        self.nodes = [d.node_id for d in cfg.drives]
        self.names = {d.node_id: d.name for d in cfg.drives}
        # Encoder glitches beyond what the rig can move are rejected, never acted on.
        self._check = FeedbackCheck(
            cfg,
            stats,
            lambda n: f"{self.names[n]} (node {n})",
            "no fresh feedback",
            lambda: (proto.load_unwrapper(), proto.motor_unwrapper()),
            (proto.load_position_bits, proto.motor_position_bits),
        )
        self.counts = self._check.counts
        self.stale_limit = self._check.stale_limit
        """Cycles in a row without feedback (or with frames refused) that stop the run."""
        self._last_status: dict[int, StatusFrame] = {}
        self._enabled = False
        self._fault_code_pending: int | None = None

    def classify(self, msg: can.Message) -> Any:
        """Parse a received frame; count and drop what is not usable data (None)."""
        try:
            parsed = self.proto.parse(msg)
        except ErrorFrameError:
            self.stats.error_frames += 1
            return None
        except ProtocolError:
            self.stats.malformed_frames += 1
            return None
        if parsed is None:
            self.stats.foreign_frames += 1
            return None
        if isinstance(parsed, StatusFrame):
            self._last_status[parsed.node] = parsed
            if self._enabled and parsed.state != DriveState.ENABLED:
                raise SafetyStop(self._drive_problem(parsed.node, parsed.state, parsed.fault))
        return parsed

    def take_feedback(self, fb: dict[int, FeedbackFrame]) -> bool:
        """Check and unwrap one cycle's feedback (node → frame); True when every drive's came.

        Raises :class:`~dad_hil.errors.SafetyStop` for feedback missing too long and for a drive
        that left ENABLED.
        """
        return self._check.take(fb, lambda n, f: self._drive_problem(n, f.state))

    def final_error(self, error: DadHilError | None, cycle: int = -1) -> DadHilError | None:
        """The run's error, with the fault code when a drive reported FAULT before its STATUS came,
        and a safety stop during the cycles (``cycle`` >= 0) naming its cycle (also kept in
        ``stats.stop_cycle``): one line naming the drive, the fault and the cycle.

        The drain in :meth:`shutdown` usually brings the drive's STATUS with the code.
        """
        node = self._fault_code_pending
        if isinstance(error, SafetyStop) and node is not None:
            st = self._last_status.get(node)
            if st is not None and st.fault != FaultCode.NONE:
                error = SafetyStop(
                    f"{self.names.get(node, node)} (node {node}) reported fault {st.fault.name}"
                )
        return stop_at(error, cycle, self.stats)

    def _drive_problem(self, node: int, state: DriveState, fault: FaultCode | None = None) -> str:
        if fault is None:
            st = self._last_status.get(node)
            fault = st.fault if st is not None else None
        name = self.names.get(node, f"node {node}")
        if state == DriveState.FAULT:
            if fault is None or fault == FaultCode.NONE:
                # FEEDBACK says FAULT before the STATUS with the code has arrived.
                self._fault_code_pending = node
                return f"{name} (node {node}) reported FAULT (fault code not received)"
            return f"{name} (node {node}) reported fault {fault.name}"
        return f"{name} (node {node}) left ENABLED (state {state.name})"

    # --- start-up and shutdown ----------------------------------------------------------

    def startup(self, clear_faults: bool = False) -> None:
        """Enable every drive and wait until each reports ENABLED, or fail naming the missing ones."""
        link, proto, clock = self.link, self.proto, self.link.clock
        timeout = self.cfg.realtime.startup_timeout_s
        if clear_faults:
            for n in self.nodes:
                link.send(proto.command(n, Command.FAULT_CLEAR))
        for n in self.nodes:
            if not link.send(proto.command(n, Command.ENABLE)):
                raise DadHilError(f"{link.name}: cannot send ENABLE to {self.names[n]} (node {n})")
        state: dict[int, DriveState | None] = dict.fromkeys(self.nodes)
        end = clock() + timeout
        keepalive = 0.0
        while clock() < end and any(s != DriveState.ENABLED for s in state.values()):
            now = clock()
            if now >= keepalive:
                # Zero setpoints while waiting keep each drive's watchdog fed from the moment
                # it enables, however slowly the others answer.
                keepalive = now + 0.4 * self.cfg.firmware.watchdog_s
                for n in self.nodes:
                    link.send(proto.setpoint(n, 0.0, 0))
            msg = link.recv(min(end, keepalive) - clock())
            if msg is None:
                continue
            parsed = self.classify(msg)
            if isinstance(parsed, StatusFrame | FeedbackFrame) and parsed.node in state:
                state[parsed.node] = parsed.state
                if parsed.state == DriveState.FAULT:
                    fault = parsed.fault if isinstance(parsed, StatusFrame) else None
                    raise SafetyStop(
                        f"{self._drive_problem(parsed.node, DriveState.FAULT, fault)} at start-up;"
                        " clear it with --clear-faults once the cause is fixed"
                    )
        missing = [f"{self.names[n]} (node {n})" for n, s in state.items() if s != DriveState.ENABLED]
        if missing:
            seen = [f"{self.names[n]}: {s.name}" for n, s in state.items() if s is not None]
            raise SafetyStop(
                f"no ENABLED answer within {timeout:g} s from {', '.join(missing)} on {link.name}"
                f" (seen: {', '.join(seen) or 'nothing'}); is the drive powered and on this bus?"
            )
        self._enabled = True
        for n in self.nodes:  # a first zero setpoint also starts each drive's watchdog cleanly
            link.send(proto.setpoint(n, 0.0, 0))

    def shutdown(self) -> dict[str, str]:
        """Zero both setpoints, then disable every drive; never raises.

        Returns what became of each drive, by name, as the bus told it: ``"zeroed and disabled"``
        (a STATUS after the frames says DISABLED), ``"in FAULT (output off)"``, ``"zero and
        DISABLE sent, no answer"`` (the frames went out; no STATUS came within the drain), or
        ``"not reached: ..."`` (the bus refused a frame to it).
        """
        was = self._enabled
        self._enabled = False
        link, proto, clock = self.link, self.proto, self.link.clock
        refused = send_each(
            link,
            [(n, proto.setpoint(n, 0.0, 0)) for n in self.nodes]
            + [(n, proto.command(n, Command.DISABLE)) for n in self.nodes],
        )
        answered: dict[int, DriveState] = {}
        if was:
            # Drain briefly so the recording contains the drives' answers (and so we know them).
            end = clock() + SHUTDOWN_DRAIN_S
            with contextlib.suppress(Exception):
                while clock() < end:
                    got = link.recv(end - clock())
                    if got is None:
                        break
                    status = self._note_status(got)
                    if status is not None:  # the latest answer counts
                        answered[status.node] = status.state
        return {self.names[n]: shutdown_outcome(refused.get(n), answered.get(n)) for n in self.nodes}

    def _note_status(self, msg: can.Message) -> StatusFrame | None:
        """Keep a drained STATUS (its fault code names the stop) and return it; drop the rest."""
        with contextlib.suppress(ProtocolError, ErrorFrameError):
            parsed = self.proto.parse(msg)
            if isinstance(parsed, StatusFrame):
                self._last_status[parsed.node] = parsed
                return parsed
        return None


class FeedbackCheck:
    """The safety checks every profile's drive side applies to one cycle's feedback.

    A drive's feedback that is not ENABLED stops the run with the profile's own line; an
    impossible position (:class:`~dad_hil.loop.plausibility.FeedbackGate`) is as good as none,
    never acted on; feedback missing ``realtime.stale_feedback_cycles`` cycles in a row stops the
    run naming the drive (``who``) and why (the gate's reason, else ``nothing``). :attr:`counts`
    holds each drive's unwrapped (load, motor) counts as of its latest accepted feedback.
    """

    def __init__(
        self,
        cfg: Config,
        stats: LoopStats,
        who: Callable[[int], str],
        nothing: str,
        unwrappers: Callable[[], tuple[Unwrapper, Unwrapper]],
        bits: tuple[int, int] = (32, 32),
    ) -> None:
        self.nodes = [d.node_id for d in cfg.drives]
        self.names = {d.node_id: d.name for d in cfg.drives}
        self.stats, self.who, self.nothing = stats, who, nothing
        self.stale_limit = cfg.realtime.stale_feedback_cycles
        self.counts = {n: (0, 0) for n in self.nodes}
        self.gate = FeedbackGate(cfg, self.nodes, *bits)
        self._missing_run = dict.fromkeys(self.nodes, 0)
        self._unwrap = {n: unwrappers() for n in self.nodes}

    def take(self, fb: dict[int, FeedbackFrame], not_enabled: Callable[[int, FeedbackFrame], str]) -> bool:
        """Check and unwrap one cycle's feedback (node → frame); True when every drive's came.

        Raises :class:`~dad_hil.errors.SafetyStop` with ``not_enabled(node, frame)`` for a drive
        whose feedback is not ENABLED, and for feedback missing too long.
        """
        ok = True
        missing, limit = self._missing_run, self.stale_limit
        for n in self.nodes:
            f = fb.get(n)
            if f is None:
                self.gate.missed(n)
            elif f.state != DriveState.ENABLED:
                raise SafetyStop(not_enabled(n, f))
            elif not self.gate.plausible(n, f, self.stats):
                f = None  # an impossible position: as good as no feedback, never acted on
            if f is None:
                missing[n] += 1
                self.stats.missed_feedback[self.names[n]] += 1
                ok = False
                if missing[n] >= limit:
                    why = self.gate.why.get(n) or self.nothing
                    raise SafetyStop(
                        f"{why} from {self.who(n)} for {missing[n]} cycles (limit {limit}); stopped the rig"
                    )
                continue
            missing[n] = 0
            load, motor = self._unwrap[n]
            self.counts[n] = (load.update(f.load_counts), motor.update(f.motor_counts))
        return ok


def stop_at(error: DadHilError | None, cycle: int, stats: LoopStats) -> DadHilError | None:
    """A safety stop during the cycles (``cycle`` >= 0) names its cycle, kept in
    ``stats.stop_cycle``: one line naming the drive, the fault and the cycle (every profile)."""
    if isinstance(error, SafetyStop) and cycle >= 0:
        stats.stop_cycle = cycle
        return SafetyStop(f"{error} at cycle {cycle}")
    return error


def send_each(link: Link, frames: Iterable[tuple[int, can.Message]]) -> dict[int, str]:
    """Send a shutdown's frames (node, frame) one by one, never raising: one refused frame (e.g.
    an ENETDOWN still pending from a link that has come back up) must not keep the others from
    going out. The first refusal per node, as ``"Type: message"``."""
    refused: dict[int, str] = {}
    for node, msg in frames:
        try:
            link.send(msg)
        except Exception as exc:  # never raises: noted, and the other frames still go out
            refused.setdefault(node, f"{type(exc).__name__}: {exc}")
    return refused


ZEROED_AND_DISABLED = "zeroed and disabled"
"""A drive's shutdown outcome when its STATUS after the zero setpoint and DISABLE says DISABLED."""


def shutdown_outcome(refused: str | None, answered: DriveState | None, sent: str = "zero and DISABLE") -> str:
    """One drive's shutdown in words: the bus's refusal, else its STATUS answer, else ``sent``
    (the frames the profile's shutdown sends) "sent, no answer"."""
    if refused is not None:
        return f"not reached: {refused}"
    if answered is DriveState.DISABLED:
        return ZEROED_AND_DISABLED
    if answered is DriveState.FAULT:
        return "in FAULT (output off)"
    if answered is DriveState.ENABLED:
        return "still ENABLED after DISABLE"
    return f"{sent} sent, no answer"
