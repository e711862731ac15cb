"""The CiA 402 drives as the control loop sees them (``profile: cia402``): the master's cycle.

:class:`Cia402Drives` stands where :class:`dad_hil.loop.drives.Drives` stands for the native
protocol, with the same duties and the same rules, and also builds the cycle's frames (the
controller asks it for the SYNC and the setpoints instead of the DBC protocol):

* start-up: :class:`~dad_hil.loop.cia402_master.Cia402Master` (canopen: NMT, SDO checks, PDO
  mapping, mode 10, the state machine to OPERATION ENABLED), whose receive thread is stopped
  before the first SYNC;
* the cycle: the controller's own deadline loop sends SYNC (0x080, no data: CiA 301 without a
  SYNC counter) -- not ``network.sync.start()``, whose timer is not the loop's schedule --, reads
  the TPDOs itself through ``Link.recv`` (no canopen listener: no thread hand-off and no GIL
  contention in the hot path) and unpacks them with the precomputed structs of the mapping it
  configured (:class:`~dad_hil.wire.cia402.PdoLayout`); each drive's TPDO1 (statusword, motor
  position, torque) and, for the first drive, TPDO2 (load position) make one
  :class:`~dad_hil.wire.protocol.FeedbackFrame`, so the controller's collection, deadline and
  stale rules are the native ones. TPDOs carry no cycle counter: a TPDO received before the
  SYNC of the cycle left (by its receive timestamp) is stale;
* a CiA 406 load encoder (``load_encoder.profile: cia406``): configured by the master before the
  drives (:mod:`dad_hil.loop.cia406`); its TPDO1 (0x6004, UNSIGNED32) on the same SYNC stands for
  the first drive's TPDO2, its EMCY and heartbeat are watched as a drive's (a stop names it);
* setpoints: RPDO1 = controlword 0x0F (enable operation) + target torque in per mille of the
  drive's 0x6076, from the law's motor current (``round(i / amps_per_permille)``);
* safety: an EMCY (0x080 + node, code not 0), a statusword with the fault or warning bit or out of
  OPERATION ENABLED, or a heartbeat that says the drive left NMT OPERATIONAL stops the run with
  one line naming the drive and the code's meaning; feedback missing for
  ``realtime.stale_feedback_cycles`` cycles too, as for native;
* heartbeat: the master sends its own (0x700 + ``MASTER_NODE_ID``, NMT OPERATIONAL) from the
  cycle, every ``heartbeat_cycles`` cycles starting with the first (not a canopen timer thread:
  lockstep stays deterministic); the drives consume it (0x1016, set at start-up);
* shutdown, on every path: RPDO target torque 0 (still enable operation) + SYNC, then RPDO
  disable voltage + SYNC, then NMT pre-operational (no more PDOs); before the cycle started, the
  same by SDO. Each drive's outcome is reported in the native words (the statusword that
  answered the disable voltage: zeroed and disabled, in FAULT, no answer, not reached).
"""

from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING, Any, Final

import can

from dad_hil.config import Config
from dad_hil.errors import DadHilError, SafetyStop
from dad_hil.loop import cia406
from dad_hil.loop.cia402_master import SDO_NO_ANSWER, Cia402Master, DriveSetup
from dad_hil.loop.drives import FeedbackCheck, send_each, shutdown_outcome, stop_at
from dad_hil.transport.link import Link
from dad_hil.wire import cia402 as w
from dad_hil.wire.cia402 import current_lsb_a, emcy_text, state_name
from dad_hil.wire.protocol import DriveState, FeedbackFrame, Unwrapper

if TYPE_CHECKING:
    from dad_hil.loop.controller import LoopStats

__all__ = ["Cia402Drives", "HeartbeatConsumer"]

SHUTDOWN_DRAIN_S: Final = 0.05
_TPDO1, _TPDO2, _EMCY, _HEARTBEAT, _SDO = range(5)
_NMT_PRE_OPERATIONAL: Final = 0x80
_NMT_STATES: Final = {0x00: "boot-up", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}
_INT16: Final = (-32768, 32767)


class HeartbeatConsumer:
    """The master's consumer of the drives' heartbeats, counted in slots of the schedule.

    A drive is watched from the first cycle (its first beat may not have come yet) and is
    *silent* when more than ``limit`` slots passed since its last beat -- in lockstep a count
    of SYNCs, so a given silence stops the run at the same cycle on every machine.
    """

    def __init__(self, nodes: list[int], limit: int) -> None:
        self.limit: int = limit
        self._seen: dict[int, int | None] = dict.fromkeys(nodes)

    def heard(self, node: int, slot: int) -> None:
        """``node``'s heartbeat arrived in ``slot`` (unwatched nodes are ignored)."""
        if node in self._seen:
            self._seen[node] = slot

    def silent(self, slot: int) -> tuple[int, int] | None:
        """(node, slots since its last beat) of the first drive silent too long, else None."""
        for n, seen in self._seen.items():
            if seen is None:
                self._seen[n] = seen = slot
            if slot - seen > self.limit:
                return n, slot - seen
        return None


class Cia402Drives:
    """The configured CiA 402 drives over ``link`` (see the module docstring)."""

    def __init__(self, cfg: Config, link: Link, stats: LoopStats) -> None:
        self.cfg, self.link, self.stats = cfg, link, stats
        self.nodes = [d.node_id for d in cfg.drives]
        self.names = {d.node_id: d.name for d in cfg.drives}
        # Encoder glitches beyond what the rig can move are rejected, as native (INTEGER32 wire).
        self._check = FeedbackCheck(
            cfg, stats, self._who, "no fresh TPDOs", lambda: (Unwrapper(32), Unwrapper(32))
        )
        self.counts = self._check.counts
        self.stale_limit = self._check.stale_limit
        self.master = Cia402Master(cfg, link)
        self.current_lsb_a = current_lsb_a(cfg)
        """The law's setpoint resolution: one per mille of drive 1's 0x6076 once started."""
        self.setups: dict[int, DriveSetup] = {}
        self._routes: dict[int, tuple[int, int]] = {}
        self._half: dict[int, list[Any]] = {n: [None, None] for n in self.nodes}
        self._statusword = dict.fromkeys(self.nodes, 0)
        self._sync_msg = can.Message(arbitration_id=w.SYNC_COB_ID, data=b"", is_extended_id=False)
        self._cyc = 0
        self._complete: set[int] = set()
        """The drives whose feedback of this cycle is complete: another TPDO of theirs is a duplicate."""
        self._cyclic = False
        self.heartbeat_cycles = self.master.heartbeat_cycles()
        """The master heartbeat's period in cycles."""
        self._beat_msg = can.Message(
            arbitration_id=w.HEARTBEAT_BASE + w.MASTER_NODE_ID,
            data=bytes((w.NMT_OPERATIONAL_STATE,)),
            is_extended_id=False,
        )
        self._slot = -1  # the unwrapped slot of the latest SYNC (the controller sends k mod 256)
        self._next_beat = 0
        watched = [n for n in self.nodes if w.PRODUCER_HEARTBEAT in self.master.nodes[n].object_dictionary]
        enc = cfg.load_encoder
        self.encoder: int | None = enc.node_id if enc.present else None
        """The CiA 406 load encoder's node id, or None (the load angle is drive 1's 0x60E4:1)."""
        if self.encoder is not None:
            watched.append(self.encoder)  # its 0x1017 is set by its start-up
        self.beats = HeartbeatConsumer(watched, w.HEARTBEAT_TIMEOUT_PERIODS * self.heartbeat_cycles)
        """The master's consumer of the drives' heartbeats (those whose EDS has 0x1017)."""

    # --- start-up and shutdown ----------------------------------------------------------------

    def startup(self, clear_faults: bool = False) -> None:
        """Configure every drive and bring it to OPERATION ENABLED (canopen, by SDO), then hand
        the bus to the cycle; a refusal raises one line naming the drive and the object."""
        self.master.listen()
        setups = self.master.configure()
        self.setups = {s.node_id: s for s in setups}
        self.current_lsb_a = setups[0].amps_per_permille
        self.master.enable(clear_faults)
        self.master.stop_listening()
        for s in setups:
            n = s.node_id
            self._routes[s.tpdo1.cob_id] = (_TPDO1, n)
            if s.tpdo2 is not None:
                self._routes[s.tpdo2.cob_id] = (_TPDO2, n)
            self._routes[w.EMCY_BASE + n] = (_EMCY, n)
            self._routes[w.HEARTBEAT_BASE + n] = (_HEARTBEAT, n)
            self._routes[w.SDO_TX_BASE + n] = (_SDO, n)
        if self.encoder is not None:  # its TPDO1 is drive 1's tpdo2 (the load angle)
            for base, kind in ((w.EMCY_BASE, _EMCY), (w.HEARTBEAT_BASE, _HEARTBEAT), (w.SDO_TX_BASE, _SDO)):
                self._routes[base + self.encoder] = (kind, self.encoder)
        self._cyclic = True

    def shutdown(self) -> dict[str, str]:
        """Torque 0, then disable voltage, on every drive, then NMT pre-operational; never raises.

        Returns what became of each drive, by name, in the native words
        (:func:`~dad_hil.loop.drives.shutdown_outcome`) as the bus told it: the statusword of
        the TPDO1 that answered the disable-voltage SYNC (before the cycle: read back by SDO),
        ``"zeroed and disabled"`` when it is out of OPERATION ENABLED without the fault bit.
        """
        if self._cyclic:
            self._cyclic = False
            refused: dict[int, str] = {}
            statuswords: dict[int, int] = {}
            for cw in (w.CW_ENABLE_OPERATION, w.CW_DISABLE_VOLTAGE):
                for n, why in send_each(self.link, [(n, self._rpdo(n, cw, 0)) for n in self.nodes]).items():
                    refused.setdefault(n, why)
                with contextlib.suppress(Exception):
                    self.link.send(self.sync(0))  # synchronous RPDOs act at the next SYNC
                statuswords = _drain(self.link, self._routes, self.setups)  # the last: disable voltage
        else:
            refused, statuswords = _sdo_shutdown(self.master, self.nodes)
        self.master.stop_listening()
        for n in self.nodes:
            with contextlib.suppress(Exception):
                cia406.nmt(self.link, _NMT_PRE_OPERATIONAL, n)
        cia406.stop_encoder(self.cfg, self.link)
        return {self.names[n]: _outcome(refused.get(n), statuswords.get(n)) for n in self.nodes}

    def final_error(self, error: DadHilError | None, cycle: int = -1) -> DadHilError | None:
        """The run's error (EMCY and statusword stops already name drive and code); a safety stop
        during the cycles (``cycle`` >= 0) names its cycle, as native (``stats.stop_cycle``)."""
        return stop_at(error, cycle, self.stats)

    # --- the cycle's frames ---------------------------------------------------------------------

    def sync(self, counter: int) -> can.Message:
        """The SYNC of cycle ``counter`` (0-byte: no SYNC counter); TPDOs after it belong to it.

        ``counter`` is the slot mod 256 (skipped slots make it jump); it is unwrapped here, so
        the heartbeats keep to the slot grid, not to the executed cycles."""
        if self._slot < 0:
            self._slot = counter
        else:  # a repeated counter can only be the next slot (the loop never skips 256)
            self._slot += ((counter - self._slot) & 0xFF) or 1
        self._cyc = counter & 0xF
        for half in self._half.values():
            half[0] = half[1] = None
        self._complete.clear()
        self._sync_msg = can.Message(arbitration_id=w.SYNC_COB_ID, data=b"", is_extended_id=False)
        return self._sync_msg

    def setpoint(self, node: int, current_a: float, cycle: int) -> can.Message:
        """RPDO1 of drive ``node``: enable operation + the torque of ``current_a`` (per mille)."""
        permille = round(current_a / self.setups[node].amps_per_permille)
        return self._rpdo(node, w.CW_ENABLE_OPERATION, max(_INT16[0], min(_INT16[1], permille)))

    def _rpdo(self, node: int, controlword: int, permille: int) -> can.Message:
        s = self.setups[node]
        data = s.rpdo1.codec.pack(controlword, permille)  # the order the master mapped
        return can.Message(arbitration_id=s.rpdo1.cob_id, data=data, is_extended_id=False, check=False)

    # --- received frames ------------------------------------------------------------------------

    def classify(self, msg: can.Message) -> Any:
        """A drive's complete feedback of this cycle (a FeedbackFrame) or None; raises SafetyStop
        on an EMCY or a heartbeat out of NMT OPERATIONAL. Unusable frames are counted."""
        if msg.is_error_frame:
            self.stats.error_frames += 1
            return None
        route = self._routes.get(msg.arbitration_id)
        if route is None:
            self.stats.foreign_frames += 1
            return None
        kind, n = route
        if kind in (_TPDO1, _TPDO2):
            return self._tpdo(kind, n, msg)
        if kind == _EMCY:
            self._emcy(n, msg.data)
        elif kind == _HEARTBEAT and self._cyclic:
            self._heartbeat(n, msg.data)
        return None

    def _heartbeat(self, n: int, data: bytes | bytearray) -> None:
        """A drive's heartbeat: note its slot; one that is not OPERATIONAL stops the run."""
        self.beats.heard(n, self._slot)
        if data and data[0] != w.NMT_OPERATIONAL_STATE:
            state = _NMT_STATES.get(data[0], f"0x{data[0]:02X}")
            raise SafetyStop(f"{self._who(n)} left NMT OPERATIONAL (heartbeat: {state}); stopped the rig")

    def _tpdo(self, kind: int, n: int, msg: can.Message) -> FeedbackFrame | None:
        s = self.setups[n]
        layout = s.tpdo1 if kind == _TPDO1 or s.tpdo2 is None else s.tpdo2
        if len(msg.data) < layout.size:
            self.stats.malformed_frames += 1
            return None
        if msg.timestamp < self._sync_msg.timestamp:  # received before this cycle's SYNC left
            self.stats.stale_feedback += 1
            return None
        if n in self._complete:  # the cycle's feedback came already: a TPDO sent twice
            self.stats.duplicate_feedback += 1
            return None
        values = layout.codec.unpack_from(msg.data)
        half = self._half[n]
        half[kind] = values
        a, b = half
        if a is None or (b is None and s.tpdo2 is not None):
            return None
        half[0] = half[1] = None
        self._complete.add(n)
        sw, motor, torque = a
        self._statusword[n] = sw
        state = DriveState.FAULT if sw & w.SW_FAULT else DriveState.ENABLED
        if sw & w.SW_STATE_MASK != w.SW_OPERATION_ENABLED or sw & w.SW_WARNING:
            state = DriveState.FAULT if sw & w.SW_FAULT else DriveState.DISABLED
        load = 0 if b is None else b[0]  # a drive without TPDO2: the law reads drive 1's load encoder
        return FeedbackFrame(n, load, motor, torque * s.amps_per_permille, self._cyc, state)

    def _emcy(self, n: int, data: bytes | bytearray) -> None:
        if len(data) < 3:
            self.stats.malformed_frames += 1
            return
        code = data[0] | data[1] << 8
        if code:  # 0 is "error reset"
            raise SafetyStop(
                f"{self._who(n)} sent EMCY 0x{code:04X} ({emcy_text(code)}), error register"
                f" 0x{data[2]:02X}; stopped the rig"
            )

    def take_feedback(self, fb: dict[int, FeedbackFrame]) -> bool:
        """Check and unwrap one cycle's feedback (node → frame); True when every drive's came.

        Every ``heartbeat_cycles`` slots (from the first) it sends the master's heartbeat first.
        SafetyStop for feedback missing ``stale_limit`` cycles in a row, for a drive whose
        statusword is not OPERATION ENABLED or has the fault or warning bit, and for a drive
        whose heartbeat was not heard for :attr:`beat_limit` slots (the master's consumer).
        """
        slot = max(self._slot, 0)
        if slot >= self._next_beat:
            self.link.send(self._beat_msg)  # a refused beat: the drives' consumer will tell
            self._next_beat = (slot // self.heartbeat_cycles + 1) * self.heartbeat_cycles
        silent = self.beats.silent(slot)
        if silent is not None:
            n, cycles = silent
            raise SafetyStop(
                f"{self._who(n)} sent no heartbeat for {cycles} cycles (0x1017 = {self.master.heartbeat_ms()}"
                f" ms; limit {self.beats.limit} cycles, 3 periods); stopped the rig"
            )
        return self._check.take(fb, self._not_enabled)

    def _not_enabled(self, n: int, f: FeedbackFrame) -> str:
        sw = self._statusword[n]
        why = "warning bit set, " if sw & w.SW_WARNING else ""
        state = state_name(sw)
        if state.startswith("unknown"):  # it names the statusword already
            return f"{self._who(n)} reported an {state}; stopped the rig"
        return f"{self._who(n)} reported {state} ({why}statusword 0x{sw:04X}); stopped the rig"

    def _who(self, n: int) -> str:
        return self.master.who(n)


def _outcome(refused: str | None, statusword: int | None) -> str:
    """One CiA 402 drive's shutdown in the native words, from the statusword that answered it."""
    if statusword is None or refused is not None:
        return shutdown_outcome(refused, None)
    if statusword & w.SW_FAULT:
        return shutdown_outcome(None, DriveState.FAULT)
    if statusword & w.SW_STATE_MASK == w.SW_OPERATION_ENABLED:
        return f"still OPERATION ENABLED after disable voltage (statusword 0x{statusword:04X})"
    return shutdown_outcome(None, DriveState.DISABLED)


def _sdo_shutdown(master: Cia402Master, nodes: list[int]) -> tuple[dict[int, str], dict[int, int]]:
    """Before the cycle: the shutdown by SDO; (refusals, statuswords read back) by node."""
    answers = master.sdo_disable()
    refused = {n: why for n, why in answers.items() if why not in (None, SDO_NO_ANSWER)}
    statuswords: dict[int, int] = {}
    for n in nodes:
        if answers.get(n) is None:  # a drive that confirmed the writes: read back what it did
            with contextlib.suppress(Exception):
                statuswords[n] = int(master.nodes[n].sdo[w.STATUSWORD].raw)
    return refused, statuswords


def _drain(link: Link, routes: dict[int, tuple[int, int]], setups: dict[int, DriveSetup]) -> dict[int, int]:
    """Receive briefly, so the recording has the drives' answers to a shutdown SYNC; the
    statusword of each drive's TPDO1 among them (the latest), by node."""
    clock = link.clock
    end = clock() + SHUTDOWN_DRAIN_S
    statuswords: dict[int, int] = {}
    with contextlib.suppress(Exception):
        while clock() < end:
            msg = link.recv(end - clock())
            if msg is None:
                break
            route = routes.get(msg.arbitration_id)
            if route is not None and route[0] == _TPDO1:
                layout = setups[route[1]].tpdo1
                if len(msg.data) >= layout.size:
                    statuswords[route[1]] = layout.codec.unpack_from(msg.data)[0]
    return statuswords
