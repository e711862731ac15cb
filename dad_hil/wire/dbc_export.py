"""The CAN database of a configuration's traffic, for cantools, SavvyCAN and ``analyze``.

``dad-hil export-dbc`` writes it (:func:`export_dbc`). For the native profile that is the
protocol's own database (the shipped DBC, plus its messages for the configured node ids). For
``profile: cia402`` it is built here with cantools' database classes from the PDO layouts the
master configures (:func:`dad_hil.wire.cia402.planned_pdos`: the same object lists, COB-IDs and
struct layouts, so no bit position is spelled twice): NMT (0x000), SYNC (0x080, no data), per
drive its RPDO1 (0x200 + node: controlword 0x6040, target torque 0x6071), TPDO1 (0x180 + node:
statusword 0x6041, position actual 0x6064, torque actual 0x6077), the first drive's TPDO2
(0x280 + node: the load angle, 0x60E4:1), EMCY (0x080 + node), heartbeat (0x700 + node) and
SDO request (0x600 + node) and response (0x580 + node), and the master's heartbeat (0x77F): every
frame of a session, start-up to shutdown, has its message. With a CiA 406 load encoder
(``load_encoder.profile: cia406``) the first drive has no TPDO2; the encoder (DBC node
``load_encoder``) has its TPDO1 (0x180 + node: 0x6004 position value, UNSIGNED32), EMCY,
heartbeat and SDO messages, named as a drive's.

An SDO frame is decoded in the layout of an initiate (expedited or not), an abort and an
initiate's answer, which is what the master's start-up sends and gets (objects up to 4 bytes):
command specifier, index, subindex, data (an abort's data is its abort code). A segment of a
longer transfer carries its data in bytes 1-7; its "index" then means nothing: the command
specifier tells (0x00-0x1F and 0x60-0x7F bar 0x60 itself are segments).

Units: the torque objects stay raw per mille of the drive's motor rated torque 0x6076, because
a vendor drive's 0x6076 is known only once the master read it at start-up; the signal comment
gives the emulated drive's value. Positions are encoder counts (increments).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Final

from cantools.database.can import Database, Message, Node, Signal
from cantools.database.conversion import BaseConversion

from dad_hil.wire import cia402 as w

if TYPE_CHECKING:
    from dad_hil.config import Config

__all__ = [
    "ENCODER_NODE_NAME",
    "MASTER_NODE_NAME",
    "cia402_database",
    "dbc_text",
    "export_dbc",
    "sdo_messages",
    "signal_name",
]

MASTER_NODE_NAME: Final = "master"
ENCODER_NODE_NAME: Final = "load_encoder"
"""The CiA 406 load encoder's DBC node and message prefix in a CiA 402 database."""

_OBJECT_SIGNALS: Final = {
    # (index, sub) -> (signal suffix, unit, comment)
    (w.CONTROLWORD, 0): ("controlword", "", "0x6040 controlword (0x000F enable operation, 0x0000 disable voltage)"),
    (w.TARGET_TORQUE, 0): ("target_torque", "permille", "0x6071 target torque"),
    (w.STATUSWORD, 0): ("statusword", "", "0x6041 statusword (bit 3 fault, bit 7 warning; 0x..27 operation enabled)"),
    (w.POSITION_ACTUAL, 0): ("position_actual", "counts", "0x6064 position actual value (motor encoder)"),
    (w.TORQUE_ACTUAL, 0): ("torque_actual", "permille", "0x6077 torque actual value"),
    (w.ADDITIONAL_POSITION, 1): ("load_position", "counts", "0x60E4:1 additional position actual value (load encoder)"),
    (w.ENCODER_POSITION_VALUE, 0): ("position_value", "counts", "0x6004 position value (CiA 406 load encoder, UNSIGNED32)"),
}  # fmt: skip
_NMT_STATES: Final[dict[int, str]] = {
    0x00: "boot_up",
    0x04: "stopped",
    0x05: "operational",
    0x7F: "pre_operational",
}
_NMT_COMMANDS: Final[dict[int, str]] = {
    0x01: "start",
    0x02: "stop",
    0x80: "enter_pre_operational",
    0x81: "reset_node",
    0x82: "reset_communication",
}


def _object_signal(index: int, sub: int) -> tuple[str, str, str]:
    """(signal suffix, unit, comment) of mapped object ``index:sub``."""
    return _OBJECT_SIGNALS.get((index, sub), (f"object_{index:04X}_{sub}", "", f"0x{index:04X}:{sub}"))


def signal_name(drive: str, index: int, sub: int) -> str:
    """The DBC signal of object ``index:sub`` in a PDO of drive ``drive``: e.g. ``drive1_statusword``."""
    return f"{drive}_{_object_signal(index, sub)[0]}"


def _signal(
    name: str,
    start: int,
    length: int,
    *,
    signed: bool = False,
    unit: str | None = None,
    comment: str | None = None,
    choices: dict[int, str] | None = None,
) -> Signal:
    """A little-endian integer signal, raw = physical unless ``choices`` names its values."""
    conversion = BaseConversion.factory(scale=1, offset=0, choices=choices)  # type: ignore[arg-type]
    return Signal(
        name, start, length, "little_endian", signed, conversion=conversion, unit=unit, comment=comment
    )


def _pdo_message(
    name: str, layout: w.PdoLayout, drive: str, sender: str, receiver: str, torque_note: str
) -> Message:
    """One PDO as a message: a signal per mapped object, at the layout's byte offsets."""
    signals = []
    for (index, sub), (offset, size, signed) in zip(layout.objects, layout.fields(), strict=True):
        _suffix, unit, comment = _object_signal(index, sub)
        if unit == "permille":
            comment += torque_note
        signals.append(
            _signal(
                signal_name(drive, index, sub),
                8 * offset,
                8 * size,
                signed=signed,
                unit=unit or None,
                comment=comment,
            )
        )
    for sig in signals:
        sig.receivers.append(receiver)
    return Message(layout.cob_id, f"{drive}_{name}", layout.size, signals, senders=[sender])


def _torque_note(rated_mnm: int | None, amps: float | None) -> str:
    if rated_mnm is None or amps is None:
        return " in per mille of the motor rated torque 0x6076 (read from the drive at start-up)"
    return (
        f" in per mille of the motor rated torque 0x6076 (the emulated drive's: {rated_mnm} mN·m"
        f" at the motor shaft, {amps * 1e3:.4g} mA of motor current per per mille)"
    )


def _service_messages(drive: str, node: int) -> list[Message]:
    """The drive's EMCY and heartbeat."""
    emcy = Message(
        w.EMCY_BASE + node,
        f"{drive}_EMCY",
        8,
        [
            _signal(f"{drive}_emcy_error_code", 0, 16, comment="CiA 301 / 402 error code", choices=w.emcy_codes()),
            _signal(f"{drive}_emcy_error_register", 16, 8, comment="0x1001 error register"),
            _signal(f"{drive}_emcy_manufacturer", 24, 40, comment="manufacturer-specific bytes"),
        ],
        senders=[drive],
    )  # fmt: skip
    beat = Message(
        w.HEARTBEAT_BASE + node,
        f"{drive}_HEARTBEAT",
        1,
        [_signal(f"{drive}_nmt_state", 0, 8, choices=_NMT_STATES)],
        senders=[drive],
    )
    return [emcy, beat, *sdo_messages(drive, node)]


def sdo_messages(
    drive: str, node: int, device: str | None = None, master: str = MASTER_NODE_NAME
) -> list[Message]:
    """The SDO request (``master`` to node ``node``) and response, in an initiate's layout, named
    ``<drive>_SDO_REQUEST`` / ``<drive>_SDO_RESPONSE``; ``device`` is the DBC node that answers
    (default ``drive``). Used for the CiA 402 drives and for the CiA 406 load encoder."""
    device = device or drive
    out = []
    for base, name, sender, receiver in (
        (w.SDO_RX_BASE, "SDO_REQUEST", master, device),
        (w.SDO_TX_BASE, "SDO_RESPONSE", device, master),
    ):
        signals = [
            _signal(f"{drive}_{name.lower()}_command", 0, 8, comment="SDO command specifier (CiA 301)"),
            _signal(f"{drive}_{name.lower()}_index", 8, 16, comment="object index (initiate / abort)"),
            _signal(f"{drive}_{name.lower()}_subindex", 24, 8, comment="object subindex (initiate / abort)"),
            _signal(f"{drive}_{name.lower()}_data", 32, 32, comment="expedited data or abort code"),
        ]
        for sig in signals:
            sig.receivers.append(receiver)
        out.append(Message(base + node, f"{drive}_{name}", 8, signals, senders=[sender]))
    return out


def cia402_database(cfg: Config) -> Database:
    """The CiA 402 traffic of ``cfg`` as a cantools database (see the module docstring).

    KeyError / ValueError from :func:`~dad_hil.wire.cia402.planned_pdos` for an EDS without a
    mapped object or with one that cannot be packed.
    """
    drives = w.planned_pdos(cfg)
    lsb = w.current_lsb_a(cfg)
    motor = cfg.rig.motor
    rated = w.emulated_rated_torque_mnm(motor.torque_constant_nm_per_a, cfg.rig.drive.current_limit_a)
    messages = [
        Message(
            0x000,
            "NMT",
            2,
            [
                _signal("nmt_command", 0, 8, choices=_NMT_COMMANDS),
                _signal("nmt_node", 8, 8, comment="node id, 0 = all nodes"),
            ],
            senders=[MASTER_NODE_NAME],
        ),
        Message(w.SYNC_COB_ID, "SYNC", 0, [], senders=[MASTER_NODE_NAME], comment="cycle start, no counter"),
        Message(
            w.MASTER_HEARTBEAT_COB_ID,
            "MASTER_HEARTBEAT",
            1,
            [_signal("master_nmt_state", 0, 8, choices=_NMT_STATES)],
            senders=[MASTER_NODE_NAME],
        ),
    ]
    for i, d in enumerate(drives):
        shipped = not cfg.drives[i].eds  # the emulated drive's 0x6076 is known from the config
        note = _torque_note(rated if shipped else None, lsb if shipped else None)
        messages.append(_pdo_message("RPDO1", d.rpdo1, d.name, MASTER_NODE_NAME, d.name, note))
        messages.append(_pdo_message("TPDO1", d.tpdo1, d.name, d.name, MASTER_NODE_NAME, note))
        if d.tpdo2 is not None:
            messages.append(_pdo_message("TPDO2", d.tpdo2, d.name, d.name, MASTER_NODE_NAME, note))
        messages.extend(_service_messages(d.name, d.node_id))
    nodes = [Node(MASTER_NODE_NAME)] + [Node(d.name) for d in drives]
    encoder = w.encoder_tpdo(cfg)
    if encoder is not None:
        enc = ENCODER_NODE_NAME
        messages.append(_pdo_message("TPDO1", encoder, enc, enc, MASTER_NODE_NAME, ""))
        messages.extend(_service_messages(enc, cfg.load_encoder.node_id))
        nodes.append(Node(enc))
    db = Database(messages=messages, nodes=nodes)
    db.refresh()
    return db


def dbc_text(cfg: Config) -> str:
    """The DBC text for ``cfg``'s drive profile (native: the protocol's database)."""
    from dad_hil.config import DriveProfile

    if cfg.profile is DriveProfile.CIA402:
        return str(cia402_database(cfg).as_dbc_string())
    if cfg.profile is DriveProfile.ODRIVE:  # CAN Simple, as in config/odrive.dbc, for the configured axes
        from dad_hil.wire.odrive import odrive_database

        enc = cfg.load_encoder.node_id if cfg.load_encoder.present else None
        return str(odrive_database([d.node_id for d in cfg.drives], MASTER_NODE_NAME, enc).as_dbc_string())
    from dad_hil.wire.protocol import Protocol

    text = str(Protocol.from_config(cfg).database.as_dbc_string())
    if not cfg.load_encoder.present:
        return text
    # Native + CiA 406: the protocol's messages (a fresh copy) and the encoder's, its SYNC the native one.
    from dad_hil.wire.odrive import encoder_messages

    db = Database()
    db.add_dbc_string(text)
    names = [n.name for n in db.nodes]
    master = "CONTROLLER" if "CONTROLLER" in names else MASTER_NODE_NAME
    db.messages.extend(encoder_messages(cfg.load_encoder.node_id, master, sync=False))
    db.nodes.append(Node(f"CiA406_Encoder{cfg.load_encoder.node_id}"))
    db.refresh()
    return str(db.as_dbc_string())


def export_dbc(cfg: Config, out: Path, *, force: bool = False) -> Path:
    """Write :func:`dbc_text` of ``cfg`` to ``out``; FileExistsError unless ``force``."""
    text = dbc_text(cfg)
    with open(out, "w" if force else "x", encoding="utf-8") as f:
        f.write(text)
    return out
