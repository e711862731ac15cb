"""CiA 402 start-up by SDO and NMT with ``canopen``: the master's configuration of each drive.

:class:`Cia402Master` holds one ``canopen.Network`` on the controller's own bus (the
:class:`~dad_hil.transport.link.Link`'s: its sends go through :meth:`Link.send`, so they are
retried and recorded like every other frame) with one ``RemoteNode`` per drive, built from the
drive's EDS (``drives[i].eds``, default the shipped one). canopen needs a receiving thread for its
SDO client: :meth:`Cia402Master.listen` starts a ``can.Notifier`` on the bus for the start-up and
:meth:`Cia402Master.stop_listening` stops it before the first SYNC, so that in the cycle the
controller alone reads the bus (``Link.recv``), with no thread hand-off in the hot path.

With a CiA 406 load encoder (``load_encoder.profile: cia406``) the master first configures it
by the same canopen SDO client (:func:`dad_hil.loop.cia406.configure_encoder`, a ``RemoteNode``
from the encoder's EDS): a missing or wrong encoder is refused before any drive is touched.

Per drive (:meth:`Cia402Master.configure`), in this order, each step named in a refusal:

1. NMT pre-operational;
2. 0x1000 device type: profile 402; 0x6502 supported drive modes: bit 9 (CST); 0x6076 rated
   torque (> 0, mN·m: the unit of the torque objects);
3. the PDOs with canopen's ``PdoMap.save()`` (the CiA 301 procedure): RPDO1 = 0x6040 controlword
   + 0x6071 target torque; TPDO1 = 0x6041 statusword + 0x6064 position actual + 0x6077 torque
   actual; TPDO2 = 0x60E4:1 additional position actual (the load encoder), on the first drive
   only (both latch the same encoder; the law reads the first's) and not at all with a CiA 406
   load encoder; all transmission type 1 (every SYNC); RPDO1's event timer (sub 5, where the EDS
   has it) = ``firmware.watchdog_s`` in ms, the drive's deadline for the setpoints; every other
   PDO invalidated;
4. 0x6007 abort connection option = the drive's ``abort_connection_option`` (default 1: fault
   on a communication loss); 0x1006 communication
   cycle period = the control period (SYNC supervision), where the EDS has it; heartbeats,
   where the EDS has them: 0x1017 producer = ``firmware.heartbeat_s`` in ms, 0x1016:1 consumer =
   the master's (node ``MASTER_NODE_ID`` << 16 | 3 heartbeat periods in ms), so a drive notices
   a master that fell silent (the master sends its heartbeat from the cycle, every
   :meth:`Cia402Master.heartbeat_cycles` cycles);
5. 0x6060 modes of operation = 10, confirmed in 0x6061.

Then (:meth:`Cia402Master.enable`) NMT operational and the state machine by SDO: a drive in
FAULT is refused unless ``clear_faults`` (then a fault reset edge), then disable voltage,
shutdown, switch on, enable operation, each confirmed in 0x6041. An SDO abort, an object the
EDS lacks, a drive that does not answer or a value that does not fit stops the start-up with a
:class:`~dad_hil.errors.DadHilError` of one line naming the drive, the object and the abort
code's meaning.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Final

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from dad_hil.config import ABORT_CONNECTION_OPTIONS, Config, DriveNodeConfig
from dad_hil.errors import DadHilError
from dad_hil.loop import cia406
from dad_hil.transport.link import Link
from dad_hil.wire import cia402 as w
from dad_hil.wire.cia402 import PdoLayout, amps_per_permille, emcy_text, sdo_abort_text, state_name

__all__ = ["SDO_NO_ANSWER", "Cia402Master", "DriveSetup"]

NOTIFIER_CYCLE_S: Final = 0.02
"""The start-up notifier's receive timeout (canopen's default, 1 s, would make each stop last 1 s)."""
STATE_POLL_S: Final = 0.002
_PDO_VALID_BIT: Final = 1 << 31


@dataclass(frozen=True)
class DriveSetup:
    """What the start-up found and configured on one drive."""

    node_id: int
    name: str
    rated_torque_mnm: int
    amps_per_permille: float
    rpdo1: PdoLayout
    tpdo1: PdoLayout
    tpdo2: PdoLayout | None
    """The load angle's PDO: the first drive's TPDO2, or the CiA 406 encoder's TPDO1 (None on
    the other drive)."""


class _LinkNetwork(canopen.Network):
    """A canopen Network that sends through the controller's Link (retries, recording)."""

    def __init__(self, link: Link) -> None:
        super().__init__(link.bus)
        self.link = link

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        """Send one frame through the Link; a frame given up on raises like a bus would."""
        msg = can.Message(
            arbitration_id=can_id, data=bytes(data), is_extended_id=False, is_remote_frame=remote
        )
        with self.send_lock:
            if not self.link.send(msg):
                raise can.CanOperationError(f"{self.link.name}: {self.link.last_error or 'frame refused'}")


class _Recorder(can.Listener):
    """Gives the Link's recorder the frames the start-up notifier receives, and counts them with
    the Link's received frames (so a recording reads back with every frame counted)."""

    def __init__(self, link: Link) -> None:
        self.link = link

    def on_message_received(self, msg: can.Message) -> None:
        """Count and record one received frame."""
        self.link.received += 1
        if self.link.recorder is not None:
            self.link.recorder(msg)


SDO_NO_ANSWER = "no SDO answer"
""":meth:`Cia402Master.sdo_disable`'s word for a drive that did not answer (not a refusal)."""


class Cia402Master:
    """The configuration side of the CiA 402 master (see the module docstring)."""

    def __init__(self, cfg: Config, link: Link) -> None:
        self.cfg, self.link = cfg, link
        self.network = _LinkNetwork(link)
        self.network.listeners.append(_Recorder(link))  # type: ignore[arg-type]  # canopen types it narrowly
        self.nodes: dict[int, canopen.RemoteNode] = {}
        self.drives: dict[int, DriveNodeConfig] = {d.node_id: d for d in cfg.drives}
        for d in cfg.drives:
            od = canopen.import_od(str(d.eds_path), d.node_id)
            node = self.network.add_node(canopen.RemoteNode(d.node_id, od))
            # canopen's 0.3 s is too short for a busy emulator (or a VM); silent for the start-up timeout: not there.
            node.sdo.RESPONSE_TIMEOUT = max(node.sdo.RESPONSE_TIMEOUT, cfg.realtime.startup_timeout_s)
            self.nodes[d.node_id] = node
        enc = cfg.load_encoder
        self.encoder: canopen.RemoteNode | None = None
        """The CiA 406 load encoder (configured by the same SDO client), or None."""
        if enc.present:
            self.encoder = self.network.add_node(
                canopen.RemoteNode(enc.node_id, canopen.import_od(str(enc.eds_path), enc.node_id))
            )
            self.encoder.sdo.RESPONSE_TIMEOUT = self.nodes[cfg.drives[0].node_id].sdo.RESPONSE_TIMEOUT
        self.notifier: can.Notifier | None = None

    def who(self, node_id: int) -> str:
        """'drive1 (node 1)'; the encoder is 'load encoder (CiA 406 node 16)'."""
        if node_id not in self.drives:
            return cia406.who(node_id)
        return f"{self.drives[node_id].name} (node {node_id})"

    # --- the receive thread of the start-up -----------------------------------------------------

    def listen(self) -> None:
        """Start canopen's receiving (its SDO client needs it) on the Link's bus."""
        if self.notifier is None:
            self.notifier = can.Notifier(self.link.bus, self.network.listeners, NOTIFIER_CYCLE_S)
            self.network.notifier = self.notifier

    def stop_listening(self) -> None:
        """Stop the start-up's receive thread: from here on only the controller reads the bus."""
        if self.notifier is not None:
            self.notifier.stop(1.0)
            self.notifier = None
            self.network.notifier = None

    # --- start-up ---------------------------------------------------------------------------------

    def configure(self) -> list[DriveSetup]:
        """The load encoder, then steps 1-5 of the module docstring on every drive; the drives'
        set-ups in config order (the first one's ``tpdo2`` is the encoder's TPDO1 if it has one)."""
        if self.encoder is not None:
            cia406.configure_encoder(self.cfg, self.link, _EncoderSdo(self, self.cfg.load_encoder.node_id))
        setups = [self._configure(d) for d in self.cfg.drives]
        encoder_tpdo = w.encoder_tpdo(self.cfg)
        if encoder_tpdo is not None:
            setups[0] = dataclasses.replace(setups[0], tpdo2=encoder_tpdo)
        return setups

    def _configure(self, d: DriveNodeConfig) -> DriveSetup:
        n, who = d.node_id, self.who(d.node_id)
        node = self.nodes[n]
        node.nmt.state = "PRE-OPERATIONAL"
        device = self.read(n, w.DEVICE_TYPE, 0, "device type")
        if device & 0xFFFF != w.DRIVE_PROFILE_402:
            raise DadHilError(
                f"{who}: device type 0x1000 = 0x{device:08X} is device profile {device & 0xFFFF},"
                " not CiA 402 (a drive); start-up refused"
            )
        modes = self.read(n, w.SUPPORTED_MODES, 0, "supported drive modes")
        if not modes & w.CST_SUPPORTED_BIT:
            raise DadHilError(
                f"{who}: supported drive modes 0x6502 = 0x{modes:08X}: cyclic synchronous torque"
                " (bit 9) not supported; start-up refused"
            )
        rated = self.read(n, w.MOTOR_RATED_TORQUE, 0, "motor rated torque")
        if rated <= 0:
            raise DadHilError(f"{who}: motor rated torque 0x6076 = {rated} mN·m; start-up refused")
        # Both drives latch the same load encoder: only the first one sends it (the law reads
        # drive 1's), which keeps the 1 kHz schedule at 61 % of 1 Mbit/s instead of 70.5 %.
        first = d is self.cfg.drives[0] and not self.cfg.load_encoder.present
        rpdo1, tpdo1, tpdo2 = self._configure_pdos(n, who, load_angle=first)
        option = d.abort_connection_option  # the config's (validated 0-3)
        what = f"abort connection option code ({option}: {ABORT_CONNECTION_OPTIONS[option]})"
        self.write(n, w.ABORT_CONNECTION_OPTION, 0, option, what)
        if w.COMM_CYCLE_PERIOD in node.object_dictionary:
            period_us = round(self.cfg.control.period_s * 1e6)
            self.write(n, w.COMM_CYCLE_PERIOD, 0, period_us, "communication cycle period")
        self._configure_heartbeats(n)
        self.write(n, w.MODES_OF_OPERATION, 0, w.MODE_CST, "modes of operation")
        shown = self.read(n, w.MODES_DISPLAY, 0, "modes of operation display")
        if shown != w.MODE_CST:
            raise DadHilError(
                f"{who}: modes of operation display 0x6061 = {shown} after writing 10 (cyclic"
                " synchronous torque) to 0x6060; start-up refused"
            )
        kt = self.cfg.rig.motor.torque_constant_nm_per_a
        return DriveSetup(d.node_id, d.name, rated, amps_per_permille(rated, kt), rpdo1, tpdo1, tpdo2)

    def heartbeat_ms(self) -> int:
        """The heartbeat period (``firmware.heartbeat_s``) in whole ms, at least 1."""
        return max(1, round(self.cfg.firmware.heartbeat_s * 1e3))

    def heartbeat_cycles(self) -> int:
        """The heartbeat period in control cycles (at least 1): the master beats every that many."""
        return max(1, round(self.heartbeat_ms() * 1e-3 / self.cfg.control.period_s))

    def _configure_heartbeats(self, n: int) -> None:
        """0x1017 = the heartbeat period; 0x1016:1 = the master, timeout 3 periods (EDS permitting)."""
        od = self.nodes[n].object_dictionary
        ms = self.heartbeat_ms()
        if w.PRODUCER_HEARTBEAT in od:
            self.write(n, w.PRODUCER_HEARTBEAT, 0, ms, "producer heartbeat time")
        if w.CONSUMER_HEARTBEAT in od:
            consumer = w.MASTER_NODE_ID << 16 | ms * w.HEARTBEAT_TIMEOUT_PERIODS
            self.write(n, w.CONSUMER_HEARTBEAT, 1, consumer, "consumer heartbeat time")

    def _configure_pdos(
        self, n: int, who: str, *, load_angle: bool
    ) -> tuple[PdoLayout, PdoLayout, PdoLayout | None]:
        node = self.nodes[n]
        wanted = (
            # the wire layer's lists: the DBC export and the log reader map the same objects
            ("RPDO1", node.rpdo[1], w.RPDO1_BASE + n, w.RPDO1_OBJECTS),
            ("TPDO1", node.tpdo[1], w.TPDO1_BASE + n, w.TPDO1_OBJECTS),
            ("TPDO2", node.tpdo[2], w.TPDO2_BASE + n, w.TPDO2_OBJECTS),
        )[: 3 if load_angle else 2]
        layouts = []
        for label, pdo, cob, objects in wanted:
            pdo.clear()
            for index, sub in objects:
                if pdo.add_variable(index, sub) is None:
                    raise DadHilError(
                        f"{who}: its EDS has no object 0x{index:04X}:{sub} to map into {label};"
                        " a CiA 402 CST drive must offer it; start-up refused"
                    )
            pdo.cob_id, pdo.trans_type, pdo.enabled = cob, 1, True
            _set_deadline(pdo, label, self.cfg)
            with self.refusal(who, pdo.com_record.od.index, 0, f"{label} configuration"):
                pdo.save()
            entries = [(v.index, v.subindex, v.length, v.od.data_type) for v in pdo.map]
            layouts.append(PdoLayout.from_mapping(cob, entries))
        for table, used in ((node.rpdo, 1), (node.tpdo, len(wanted) - 1)):
            for number in range(used + 1, 5):
                self._invalidate(n, table[number].com_record.od.index)
        return layouts[0], layouts[1], layouts[2] if load_angle else None

    def _invalidate(self, n: int, comm_index: int) -> None:
        """Mark a PDO we do not use invalid (fewer frames on the bus, none we do not expect)."""
        if comm_index not in self.nodes[n].object_dictionary:
            return
        cob = self.read(n, comm_index, 1, "PDO COB-ID")
        if not cob & _PDO_VALID_BIT:
            self.write(n, comm_index, 1, cob | _PDO_VALID_BIT, "PDO COB-ID")

    def enable(self, clear_faults: bool) -> None:
        """NMT operational, then every drive to OPERATION ENABLED by SDO (see the module docstring)."""
        timeout = self.cfg.realtime.startup_timeout_s
        for node in self.nodes.values():
            node.nmt.state = "OPERATIONAL"
        for n, node in self.nodes.items():
            who = self.who(n)
            sw = self.read(n, w.STATUSWORD, 0, "statusword")
            if sw & w.SW_FAULT:
                if not clear_faults:
                    code = (
                        self.read(n, w.ERROR_CODE, 0, "error code")
                        if w.ERROR_CODE in node.object_dictionary
                        else 0
                    )
                    raise DadHilError(
                        f"{who} is in {state_name(sw)} at start-up (error code 0x603F = 0x{code:04X}:"
                        f" {emcy_text(code)}); clear it with --clear-faults once the cause is fixed"
                    )
                self.write(n, w.CONTROLWORD, 0, w.CW_DISABLE_VOLTAGE, "controlword")
                self.write(n, w.CONTROLWORD, 0, w.CW_FAULT_RESET, "controlword (fault reset)")
            self.write(n, w.TARGET_TORQUE, 0, 0, "target torque")
            for cw, state in (
                (w.CW_DISABLE_VOLTAGE, "SWITCH ON DISABLED"),
                (w.CW_SHUTDOWN, "READY TO SWITCH ON"),
                (w.CW_SWITCH_ON, "SWITCHED ON"),
                (w.CW_ENABLE_OPERATION, "OPERATION ENABLED"),
            ):
                self.write(n, w.CONTROLWORD, 0, cw, "controlword")
                self._wait_state(n, who, cw, state, timeout)

    def _wait_state(self, n: int, who: str, cw: int, state: str, timeout: float) -> None:
        end = time.monotonic() + timeout
        while True:
            sw = self.read(n, w.STATUSWORD, 0, "statusword")
            if state_name(sw) == state:
                return
            if time.monotonic() >= end:
                raise DadHilError(
                    f"{who}: controlword 0x{cw:04X} did not bring it to {state} within {timeout:g} s"
                    f" (statusword 0x{sw:04X}: {state_name(sw)}); start-up refused"
                )
            time.sleep(STATE_POLL_S)

    # --- shutdown before the cycle ----------------------------------------------------------------

    def sdo_disable(self) -> dict[int, str | None]:
        """Target torque 0, then disable voltage, by SDO on every drive; never raises.

        By node: None when the drive confirmed both writes, :data:`SDO_NO_ANSWER` when it did not
        answer (an SDO timeout: the requests went out), else the first refusal in words."""
        refused: dict[int, str | None] = {}
        for n, node in self.nodes.items():
            refused[n] = None
            for index, value in ((w.TARGET_TORQUE, 0), (w.CONTROLWORD, w.CW_DISABLE_VOLTAGE)):
                try:
                    node.sdo[index].raw = value
                except SdoCommunicationError:  # no answer: the request went out
                    refused[n] = refused[n] or SDO_NO_ANSWER
                    break  # a drive that did not answer the first will not answer the second
                except Exception as exc:  # never raises: the other writes and drives still go
                    refused[n] = refused[n] or f"{type(exc).__name__}: {exc}"
        return refused

    # --- SDO with one-line refusals ---------------------------------------------------------------

    def read(self, n: int, index: int, sub: int, what: str) -> Any:
        """SDO upload of ``index:sub`` from drive ``n``, refusals as one line (:meth:`refusal`)."""
        with self.refusal(self.who(n), index, sub, what):
            return _sdo_var(self._node(n), index, sub).raw

    def write(self, n: int, index: int, sub: int, value: int, what: str) -> None:
        """SDO download of ``value`` to ``index:sub`` of drive ``n``, refusals as one line."""
        with self.refusal(self.who(n), index, sub, what):
            _sdo_var(self._node(n), index, sub).raw = value

    def _node(self, n: int) -> canopen.RemoteNode:
        return self.encoder if self.encoder is not None and n == self.encoder.id else self.nodes[n]

    @contextlib.contextmanager
    def refusal(self, who: str, index: int, sub: int, what: str) -> Iterator[None]:
        """Turn canopen's errors for object ``index:sub`` into one-line start-up refusals."""
        obj = w.object_label(what, index, sub)
        try:
            yield
        except SdoAbortedError as exc:
            raise DadHilError(
                f"{who}: {obj}: SDO abort 0x{exc.code:08X} ({sdo_abort_text(exc.code)}); start-up refused"
            ) from exc
        except SdoCommunicationError as exc:
            raise DadHilError(
                f"{who}: {obj}: no SDO answer on {self.link.name} ({exc}); is it powered and on this bus?"
            ) from exc
        except KeyError as exc:
            raise DadHilError(f"{who}: its EDS has no object {obj}; start-up refused") from exc


class _EncoderSdo:
    """The encoder's :class:`~dad_hil.loop.cia406.SdoPort`: canopen's client, through the master
    (its refusals are one line; canopen encodes a value by the EDS's data type)."""

    def __init__(self, master: Cia402Master, node_id: int) -> None:
        self.master, self.node_id = master, node_id

    def upload(self, index: int, sub: int, what: str) -> int:
        """SDO upload of ``index:sub``."""
        return int(self.master.read(self.node_id, index, sub, what))

    def download(self, index: int, sub: int, value: int, size: int, what: str) -> None:
        """SDO download of ``value`` to ``index:sub`` (its size is the EDS's)."""
        self.master.write(self.node_id, index, sub, value, what)


def _set_deadline(pdo: Any, label: str, cfg: Config) -> None:
    """RPDO1 (where the EDS has 0x1400:5): the event timer of a received PDO = the drive's
    deadline for the setpoints, ``firmware.watchdog_s`` -- setpoints that stop arriving while
    SYNC and heartbeat go on trip it (EMCY 0x8250 and the 0x6007 reaction)."""
    if label == "RPDO1" and 5 in pdo.com_record.od:
        pdo.event_timer = max(1, round(cfg.firmware.watchdog_s * 1e3))


def _sdo_var(node: canopen.RemoteNode, index: int, sub: int) -> Any:
    """The SDO variable of ``index`` (a plain object) or of ``index:sub`` (a record or array)."""
    entry = node.object_dictionary[index]  # KeyError: not in the EDS
    var = node.sdo[index]
    return var if isinstance(entry, canopen.objectdictionary.ODVariable) else var[sub]
