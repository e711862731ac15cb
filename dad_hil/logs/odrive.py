"""Reading an ODrive CAN Simple recording: its frames -> the cycle events of :mod:`dad_hil.logs.cycles`.

:class:`OdriveDecoder` stands where :class:`~dad_hil.logs.cia402.Cia402Decoder` stands for a
CiA 402 recording (same interface: ``decode``, ``flush``, ``layout``, ``stats``, ``proto``), so
:func:`dad_hil.logs.analysis.reconstruct`, ``analyze`` and ``replay --controller`` read a
recording of ``profile: odrive`` unchanged. The frame ids and lengths are those of the exported
DBC (:func:`dad_hil.wire.odrive.odrive_database`), the payloads those of :mod:`dad_hil.wire.odrive`.

ODrive has no SYNC and no cycle counter, so the reader follows the controller's own rules
(:mod:`dad_hil.loop.odrive`, docs/design.md §13):

* **Where a cycle begins.** With a CiA 406 load encoder the controller sends a SYNC (0x080) at
  each slot: it opens the cycle. Without one, a cycle is delimited by the pair of
  Set_Input_Torque frames: once both axes' torques of a cycle (or the start-up's zero torques)
  are in the log, the next cycle opens. The shutdown's pair (zero torques followed by
  Set_Axis_State) opens none; a Set_Axis_State after the first cycle is the shutdown: the native
  DRIVE_COMMAND DISABLE, and every frame after it is ignored.
* **The cycle index.** The next cycle, or, once the recording shows a real-time run, as many
  periods as passed -- the rule of :mod:`dad_hil.logs.cia402` on the SYNC timestamps, or, without
  an encoder, on the timestamps of each cycle's first Set_Input_Torque (the controller sends it a
  compute time after its slot, so the intervals are the slots' up to that jitter).
* **Feedback** of an axis is complete, as the controller completes it, when its
  Get_Encoder_Estimates of the cycle is in (one that arrived since the previous cycle took its
  own), in a Get_Iq polling cycle (every :data:`~dad_hil.wire.odrive.IQ_POLL_CYCLES`-th) also its
  Get_Iq answer, and for drive 1 with an encoder also the encoder's TPDO. The position is
  ``round(turns · cpr)``; without an encoder the load angle is motor 1's through the gear
  (:func:`~dad_hil.wire.odrive.load_counts_from_motor`); the measured current is the last Get_Iq
  answer (held between polls); the drive state is ENABLED while the last heartbeat says
  CLOSED_LOOP_CONTROL with no axis error.
* **Currents** are float32 on the wire. The raw value kept per cycle is the float32's bit
  pattern (as int32), and the current signals here (:class:`Float32Signal`) turn it into
  ``float32 torque / K_t`` (setpoint) or the float32 Iq (measured): the run's values exactly.
  ``replay --controller`` compares the recomputed torque's float32 with the recorded one, so a
  difference is counted in float32 steps (ulps) of the torque.

Not read: the real-time stale rule (an estimate older than one period at the cycle's start is
stale for the controller; a recording does not show when the controller's cycle began).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from dad_hil.config import Config
from dad_hil.errors import LogError
from dad_hil.jit import njit
from dad_hil.logs.chunk import FrameChunk
from dad_hil.logs.cia402 import _after_carry, _kernel_messages, _Rows, _virtual, cycle_index
from dad_hil.logs.cycles import EV_CMD0, EV_FB0, EV_NONE, EV_SP0, EV_SYNC
from dad_hil.logs.decode import (
    CODE_FOREIGN,
    CODE_MALFORMED,
    RESERVED_CODE_NAMES,
    DecodedChunk,
    DecodeStats,
    MessageLayout,
    mark_rejected,
    payload_head,
)
from dad_hil.wire import odrive as w
from dad_hil.wire.layout import SignalLayout
from dad_hil.wire.protocol import SYNC_NODE, Command, DriveState, MessageKind

__all__ = ["Float32Signal", "OdriveDecoder", "OdriveWire"]

_STD_ID_SPACE: Final = 1 << 11
# Row codes beyond the decoder's three shared ones (foreign, error frame, malformed).
C_SYNC, C_NMT, C_ENC_TPDO, C_ENC_EMCY, C_ENC_HB, C_ENC_SDO = 3, 4, 5, 6, 7, 8
_FIRST_AXIS_CODE: Final = 9
_PER_AXIS: Final = 7
A_HB, A_EST, A_IQ, A_IQ_RTR, A_TQ, A_STATE, A_OTHER = range(_PER_AXIS)
_N_CODES: Final = _FIRST_AXIS_CODE + 2 * _PER_AXIS
_SLOTS: Final = 4
"""Output rows per log row: its own event, a cycle opened after it, the two axes' feedback
completed by that opening (an estimate that came before the cycle began)."""
_MAX_CARRY: Final = 1 << 16
"""Rows held back waiting for the commands that decide a cycle's start, at most."""
_CMD_LOOKAHEAD: Final = 3
"""Commands after a pair of torques that decide whether a cycle opens (the next pair and the one after)."""
_VIRTUAL_CODE: Final = 100


@dataclass(frozen=True)
class Float32Signal(SignalLayout):
    """A current signal whose raw value is a float32's bit pattern (as int32): physical is the
    float32 divided by ``divisor`` (K_t for a torque setpoint, 1 for Iq)."""

    divisor: float = 1.0

    def physical(self, raw: NDArray[np.signedinteger[Any]]) -> NDArray[np.float64]:
        """The float32 of each bit pattern over ``divisor``, in float64 (the run's arithmetic)."""
        bits = np.asarray(raw).astype(np.int64).astype(np.int32)
        return bits.view(np.float32).astype(np.float64) / self.divisor

    def raw_of(self, value: NDArray[np.float64]) -> NDArray[np.int64]:
        """The bit pattern of ``float32(value · divisor)``: what the controller would send."""
        f = (np.asarray(value, np.float64) * self.divisor).astype(np.float32)
        return f.view(np.int32).astype(np.int64)


@dataclass
class OdriveWire:
    """What the log layer asks of a protocol (``decoder.proto``), for an ODrive recording."""

    node_ids: tuple[int, ...]
    load_position_bits: int = 32
    motor_position_bits: int = 32
    dbc_path: Path = Path("ODrive CAN Simple (dad-hil export-dbc)")
    current_lsb_a: float = 0.0
    """The law's setpoint quantisation: 0.0, a float32 torque (as the controller's)."""


def _float_signal(s: SignalLayout, divisor: float) -> Float32Signal:
    fields = {f.name: getattr(s, f.name) for f in dataclasses.fields(SignalLayout) if f.init}
    return Float32Signal(**fields, divisor=divisor)


class _ServiceFrames:
    """What an ODrive recording shows besides the cycles: each axis's heartbeats (last state,
    axis errors) for the report (a part of :class:`OdriveDecoder`)."""

    cfg: Config
    encoder: int | None
    _heard: list[dict[str, Any]]
    _axis_errors: list[list[dict[str, Any]]]

    def _services(self, codes: NDArray[np.int16], ts: NDArray[np.float64], values: NDArray[np.int64]) -> None:
        """Each axis's last heartbeat and the heartbeats with an axis error (for the report)."""
        for j in range(2):
            rows = np.flatnonzero(codes == _FIRST_AXIS_CODE + _PER_AXIS * j + A_HB)
            if not len(rows):
                continue
            last = rows[-1]
            self._heard[j] = {"axis_error": int(values[last, 0]), "axis_state": int(values[last, 1])}
            for r in rows[values[rows, 0] != 0][: max(0, _MAX_ERRORS - len(self._axis_errors[j]))].tolist():
                bits = int(values[r, 0])
                self._axis_errors[j].append(
                    {
                        "timestamp": float(ts[r]),
                        "axis_error": f"0x{bits:X}",
                        "names": w.error_names(bits, w.AXIS_ERRORS),
                    }
                )

    def report(self) -> dict[str, Any]:
        """What only an ODrive recording shows, per drive: the last heartbeat's axis state and
        error, and the heartbeats that carried an axis error (the first :data:`_MAX_ERRORS`)."""
        out: dict[str, Any] = {}
        for j, d in enumerate(self.cfg.drives):
            h = self._heard[j]
            state = h.get("axis_state")
            out[d.name] = {
                "node_id": d.node_id,
                "last_axis_state": None if state is None else _state_name(state),
                "last_axis_error": None if not h else f"0x{h['axis_error']:X}",
                "axis_errors": self._axis_errors[j],
            }
        out["load_encoder"] = None if self.encoder is None else {"profile": "cia406", "node_id": self.encoder}
        return out

    def warnings(self) -> list[str]:
        """One line per drive whose heartbeat reported an axis error."""
        return [
            f"{d.name}: heartbeat with axis error {e[0]['names']} ({e[0]['axis_error']})"
            for d, e in zip(self.cfg.drives, self._axis_errors, strict=True)
            if e
        ]


class OdriveDecoder(_ServiceFrames):
    """Decodes the chunks of an ODrive recording into the native cycle events (module docstring)."""

    def __init__(self, cfg: Config) -> None:
        if len(cfg.drives) != 2:
            raise LogError(f"log reconstruction needs exactly 2 drives, the config has {len(cfg.drives)}")
        self.cfg = cfg
        self.period = float(cfg.control.period_s)
        nodes = tuple(d.node_id for d in cfg.drives)
        enc = cfg.load_encoder
        self.encoder: int | None = enc.node_id if enc.present else None
        self.proto = OdriveWire(nodes)
        self.stats = DecodeStats()
        db = w.odrive_database(nodes, encoder=self.encoder)
        self._lut = np.full(_STD_ID_SPACE + 1, CODE_FOREIGN, np.int16)
        self._rtr_lut = np.full(_STD_ID_SPACE + 1, CODE_MALFORMED, np.int16)
        self._dlc = np.full(_N_CODES, -1, np.int16)  # -1: any length
        self._names = [*RESERVED_CODE_NAMES] + [""] * (_N_CODES - len(RESERVED_CODE_NAMES))
        self.wire: dict[int, MessageLayout] = {}

        def add(name: str, fid: int, code: int, *, dlc: int | None = None) -> None:
            length = db.get_message_by_name(name).length if dlc is None else dlc
            self.wire[code] = MessageLayout(name, fid, length, (), kind=MessageKind.SYNC, node=0, code=code)
            self._lut[fid] = code
            self._dlc[code] = length
            self._names[code] = name

        if self.encoder is not None:
            e = self.encoder
            add("SYNC", 0x080, C_SYNC)
            add("NMT", 0x000, C_NMT)
            add(f"Encoder{e}_TPDO1", 0x180 + e, C_ENC_TPDO)
            add(f"Encoder{e}_EMCY", 0x080 + e, C_ENC_EMCY)
            add(f"Encoder{e}_Heartbeat", 0x700 + e, C_ENC_HB)
            self._names[C_ENC_SDO] = f"Encoder{e}_SDO"  # its start-up (request and response: one code)
            self._lut[0x580 + e] = self._lut[0x600 + e] = C_ENC_SDO
        per_cmd = {
            w.HEARTBEAT: A_HB,
            w.ENCODER_ESTIMATES: A_EST,
            w.GET_IQ: A_IQ,
            w.SET_INPUT_TORQUE: A_TQ,
            w.SET_AXIS_STATE: A_STATE,
        }
        for j, n in enumerate(nodes):
            base = _FIRST_AXIS_CODE + _PER_AXIS * j
            for cmd in w.USED_COMMANDS:
                off = per_cmd.get(cmd, A_OTHER)
                add(
                    w.message_name(n, cmd), w.frame_id(n, cmd), base + off, dlc=None if off != A_OTHER else -1
                )
                if cmd in (w.GET_IQ, w.ENCODER_ESTIMATES, w.GET_MOTOR_ERROR, w.GET_ENCODER_ERROR):
                    self._rtr_lut[w.frame_id(n, cmd)] = base + (A_IQ_RTR if cmd == w.GET_IQ else A_OTHER)
            self._names[base + A_OTHER] = f"Axis{n}_other"
            self._names[base + A_IQ_RTR] = f"{w.message_name(n, w.GET_IQ)}_RTR"
        self._virtual_layouts()
        self._heard: list[dict[str, Any]] = [{}, {}]
        self._axis_errors: list[list[dict[str, Any]]] = [[], []]
        self._ist = np.zeros(_N_ISTATE, np.int64)
        self._fst = np.full(_N_FSTATE, np.nan)
        self._carry: _Rows | None = None

    def _virtual_layouts(self) -> None:
        """The native kernel's messages; the current signals read float32 bit patterns."""
        kt = self.cfg.rig.motor.torque_constant_nm_per_a
        code = _VIRTUAL_CODE
        self.layouts: list[MessageLayout] = [
            _virtual("SYNC", MessageKind.SYNC, SYNC_NODE, code, [("counter", 1)])
        ]
        for j, d in enumerate(self.cfg.drives):
            n = d.node_id
            fb = _virtual(f"{d.name}_feedback", MessageKind.FEEDBACK, n, code + 1 + 4 * j,
                          [("load_position", 1), ("motor_position", 1), ("current_measured", 1),
                           ("cycle", 1), ("state", 1)])  # fmt: skip
            sp = _virtual(f"{d.name}_setpoint", MessageKind.SETPOINT, n, code + 2 + 4 * j,
                          [("current_setpoint", 1), ("cycle", 1)])  # fmt: skip
            fb = dataclasses.replace(
                fb, signals=(*fb.signals[:2], _float_signal(fb.signals[2], 1.0), *fb.signals[3:])
            )
            sp = dataclasses.replace(sp, signals=(_float_signal(sp.signals[0], kt), sp.signals[1]))
            self.layouts += [
                fb,
                sp,
                _virtual(f"{d.name}_command", MessageKind.COMMAND, n, code + 3 + 4 * j, [("command", 1)]),
                _virtual(f"{d.name}_status", MessageKind.STATUS, n, code + 4 + 4 * j, []),
            ]
        self.by_name: dict[str, MessageLayout] = {m.name: m for m in self.layouts}
        self.by_name.update({m.name: m for m in self.wire.values()})

    def layout(self, kind: MessageKind, node: int = SYNC_NODE) -> MessageLayout:
        """The (virtual) message of ``kind`` for drive ``node``; SYNC's frame id is 0x080."""
        if kind is MessageKind.SYNC:
            return dataclasses.replace(self.layouts[0], frame_id=0x080)
        return next(m for m in self.layouts if m.kind is kind and m.node == node)

    # --- decoding ---------------------------------------------------------------------------------

    def decode(self, chunk: FrameChunk, *, count: bool = True) -> DecodedChunk:
        """Classify and count ``chunk``'s frames, then translate the rows whose cycle is decided:
        the rows from the third-last command (torque or axis state) wait for the next chunk."""
        codes, ts, values = _after_carry(self._carry, *self._rows(chunk, count), chunk.timestamp)
        cmds = np.flatnonzero(_is_command(codes))
        cut = int(cmds[-_CMD_LOOKAHEAD]) if len(cmds) >= _CMD_LOOKAHEAD else 0
        if len(codes) - cut >= _MAX_CARRY:  # bounded: a recording without commands decides nothing
            cut = len(codes)
        out = self._translate(codes, ts, values, cut)
        self._carry = (codes[cut:], ts[cut:], values[cut:]) if cut < len(codes) else None
        return out

    def flush(self) -> DecodedChunk | None:
        """The rows still waiting at the end of the log."""
        if self._carry is None:
            return None
        codes, ts, values = self._carry
        self._carry = None
        return self._translate(codes, ts, values, len(codes))

    def _rows(self, chunk: FrameChunk, count: bool) -> tuple[NDArray[np.int16], NDArray[np.int64]]:
        """Row codes and up to two values per row (see :func:`_row_values`)."""
        aid = np.minimum(chunk.arbitration_id, _STD_ID_SPACE)
        by_id = self._lut[aid]  # a remote frame is counted under its id's data frame
        codes = np.where(chunk.is_remote, self._rtr_lut[aid], by_id)
        codes = np.where(chunk.is_remote & (by_id == CODE_FOREIGN), np.int16(CODE_FOREIGN), codes)
        ours = (codes != CODE_FOREIGN) & ~chunk.is_error
        want = self._dlc[codes]
        reasons = [
            ours & chunk.is_extended,
            ours & chunk.is_remote & (codes == CODE_MALFORMED),
            ours & ~chunk.is_remote & (want >= 0) & (chunk.length != want),
        ]
        if count:
            self.stats.count_malformed(by_id, reasons, chunk.length, self._names)
        codes = mark_rejected(codes, reasons[0] | reasons[1] | reasons[2], chunk.is_error)
        values = self._row_values(codes, payload_head(chunk.data))
        self._services(codes, chunk.timestamp, values)
        if count:
            self.stats.count(chunk, codes, self._names)
        return codes, values

    def _row_values(self, codes: NDArray[np.int16], head: NDArray[np.uint8]) -> NDArray[np.int64]:
        """Estimates: motor counts, load counts through the gear; Get_Iq: Iq measured's float32
        bits; torque: its float32 bits; heartbeat: axis error, axis state; axis state: the state
        asked for; encoder TPDO: the position value; EMCY: code, register; its heartbeat: state."""
        n = len(codes)
        lo = np.ascontiguousarray(head[:, :4]).view("<u4").reshape(n).astype(np.int64)
        hi = np.ascontiguousarray(head[:, 4:8]).view("<u4").reshape(n).astype(np.int64)
        lo_f = np.ascontiguousarray(head[:, :4]).view("<f4").reshape(n).astype(np.float64)
        as_i32 = lo.astype(np.int32).astype(np.int64)
        values = np.zeros((n, 2), np.int64)
        rig = self.cfg.rig
        cpr_m, cpr_l, ratio = rig.sensors.motor_encoder_cpr, rig.sensors.load_encoder_cpr, rig.gear.ratio
        kinds = np.where(codes >= _FIRST_AXIS_CODE, (codes - _FIRST_AXIS_CODE) % _PER_AXIS, -1)
        axis = codes >= _FIRST_AXIS_CODE
        est = axis & (kinds == A_EST)
        if est.any():
            with np.errstate(invalid="ignore"):
                motor = np.rint(lo_f[est] * float(cpr_m))
            motor = np.where(np.isfinite(motor), motor, 0.0)
            values[est, 0] = motor.astype(np.int64)
            values[est, 1] = np.floor(motor * float(cpr_l) / (float(cpr_m) * float(ratio))).astype(np.int64)
        iq = axis & (kinds == A_IQ)
        values[iq, 0] = hi[iq].astype(np.int32).astype(np.int64)
        tq = axis & (kinds == A_TQ)
        values[tq, 0] = as_i32[tq]
        hb = axis & (kinds == A_HB)
        values[hb, 0], values[hb, 1] = lo[hb], hi[hb] & 0xFF
        st = axis & (kinds == A_STATE)
        values[st, 0] = lo[st]
        tpdo = codes == C_ENC_TPDO
        values[tpdo, 0] = lo[tpdo]  # 0x6004 is UNSIGNED32: the cycle kernel unwraps it modulo 2^32
        emcy = codes == C_ENC_EMCY
        values[emcy, 0], values[emcy, 1] = lo[emcy] & 0xFFFF, (lo[emcy] >> 16) & 0xFF
        ehb = codes == C_ENC_HB
        values[ehb, 0] = lo[ehb] & 0xFF
        return values

    def _translate(
        self, codes: NDArray[np.int16], ts: NDArray[np.float64], values: NDArray[np.int64], cut: int
    ) -> DecodedChunk:
        """The native cycle kernel's messages of rows [0, cut) (the module docstring), with
        :data:`_SLOTS` output rows per log row; the rows after ``cut`` are only looked ahead at."""
        ev = np.full(_SLOTS * cut, EV_NONE, np.int8)
        out = np.zeros((_SLOTS * cut, 5), np.int64)
        _translate_kernel(
            codes, ts, values, cut, self.period, int(Command.DISABLE), self.encoder is not None,
            self._ist, self._fst, ev, out,
        )  # fmt: skip
        ts_out = np.repeat(ts[:cut], _SLOTS)
        messages = _kernel_messages(self.layouts, ev, out, ts_out)
        return DecodedChunk(np.repeat(codes[:cut], _SLOTS).astype(np.int8), ts_out, messages)


_MAX_ERRORS: Final = 200
"""Heartbeats with an axis error listed per drive in a report."""


def _state_name(state: int) -> str:
    try:
        return w.AxisState(state).name
    except ValueError:
        return f"{state}"


def _is_command(codes: NDArray[np.int16]) -> NDArray[np.bool_]:
    """Set_Input_Torque and Set_Axis_State rows (the frames that decide where cycles are)."""
    kinds = (codes - _FIRST_AXIS_CODE) % _PER_AXIS
    return (codes >= _FIRST_AXIS_CODE) & ((kinds == A_TQ) | (kinds == A_STATE))


# Kernel state (carried from chunk to chunk).
(
    S_STARTED, S_SHUT, S_K, S_TQ0, S_TQ1, S_EST0, S_EST1, S_MOT0, S_MOT1, S_LG0, S_LG1,
    S_IQ0, S_IQ1, S_DUE0, S_DUE1, S_LOAD_HAVE, S_LOAD, S_HB_ERR0, S_HB_ERR1, S_HB_ST0, S_HB_ST1,
    S_INTERVALS, S_ON_PERIOD, S_ON_GRID, _N_ISTATE,
) = range(25)  # fmt: skip
F_LAST, F_FIRST, _N_FSTATE = range(3)
_ENABLED, _FAULT = int(DriveState.ENABLED), int(DriveState.FAULT)
_CLOSED_LOOP: Final = int(w.AxisState.CLOSED_LOOP_CONTROL)
_IQ_POLL: Final = w.IQ_POLL_CYCLES
_FIRST: Final = _FIRST_AXIS_CODE
_PER: Final = _PER_AXIS


@njit(cache=True)
def _complete(
    j: int, slot: int, encoder: bool, ist: NDArray[np.int64], ev: NDArray[np.int8], out: NDArray[np.int64]
) -> None:
    """Axis ``j``'s feedback as output row ``slot`` once everything of its cycle is in."""
    if ist[S_STARTED] == 0 or ist[S_EST0 + j] == 0 or ist[S_DUE0 + j] != 0:
        return
    if encoder and j == 0 and ist[S_LOAD_HAVE] == 0:
        return  # the encoder's TPDO of this cycle first
    ev[slot] = EV_FB0 + j
    out[slot, 0] = ist[S_LOAD] if encoder and j == 0 else ist[S_LG0 + j]
    out[slot, 1] = ist[S_MOT0 + j]
    out[slot, 2] = ist[S_IQ0 + j]
    out[slot, 3] = ist[S_K] & 15
    ok = ist[S_HB_ERR0 + j] == 0 and ist[S_HB_ST0 + j] == _CLOSED_LOOP
    out[slot, 4] = _ENABLED if ok else _FAULT
    ist[S_EST0 + j] = 0


@njit(cache=True)
def _open(
    row: int,
    t: float,
    period: float,
    encoder: bool,
    ist: NDArray[np.int64],
    fst: NDArray[np.float64],
    ev: NDArray[np.int8],
    out: NDArray[np.int64],
) -> None:
    """A cycle begins after log row ``row`` (its index from ``t``): a virtual SYNC, then the
    feedback already complete (estimates that came before the cycle began)."""
    k = cycle_index(t, period, ist, fst, S_STARTED, S_K, S_INTERVALS, F_LAST, F_FIRST)
    ev[_SLOTS * row + 1] = EV_SYNC
    out[_SLOTS * row + 1, 0] = k & 255
    ist[S_LOAD_HAVE] = 0
    ist[S_TQ0] = 0
    ist[S_TQ1] = 0
    due = 1 if k % _IQ_POLL == 0 else 0
    ist[S_DUE0] = due
    ist[S_DUE1] = due
    for j in range(2):
        _complete(j, _SLOTS * row + 2 + j, encoder, ist, ev, out)


@njit(cache=True)
def _next_commands(codes: NDArray[np.int16]) -> NDArray[np.int64]:
    """Per row, the next command row after it (-1: none in these rows)."""
    n = len(codes)
    nxt = np.full(n, -1, np.int64)
    after = -1
    for row in range(n - 1, -1, -1):
        nxt[row] = after
        c = codes[row]
        if c >= _FIRST and ((c - _FIRST) % _PER == A_TQ or (c - _FIRST) % _PER == A_STATE):
            after = row
    return nxt


@njit(cache=True)
def _kind(codes: NDArray[np.int16], row: int) -> int:
    if row < 0:
        return -1
    c = codes[row]
    return (c - _FIRST) % _PER if c >= _FIRST else -1


@njit(cache=True)
def _is_shutdown_pair(
    codes: NDArray[np.int16], values: NDArray[np.int64], nxt: NDArray[np.int64], row: int
) -> bool:
    """Whether the commands after ``row`` are the shutdown's: zero torques, then Set_Axis_State."""
    r1 = nxt[row]
    if _kind(codes, r1) == A_STATE:
        return True
    r2 = nxt[r1] if r1 >= 0 else -1
    r3 = nxt[r2] if r2 >= 0 else -1
    return (
        _kind(codes, r2) == A_TQ and _kind(codes, r3) == A_STATE and values[r1, 0] == 0 and values[r2, 0] == 0
    )


@njit(cache=True)
def _translate_kernel(
    codes: NDArray[np.int16],
    ts: NDArray[np.float64],
    values: NDArray[np.int64],
    cut: int,
    period: float,
    cmd_disable: int,
    encoder: bool,
    ist: NDArray[np.int64],
    fst: NDArray[np.float64],
    ev: NDArray[np.int8],
    out: NDArray[np.int64],
) -> None:
    """Rows [0, cut) in log order -> native cycle events, :data:`_SLOTS` output rows per log row."""
    nxt = _next_commands(codes)
    for row in range(cut):
        if ist[S_SHUT] != 0:
            return  # after the shutdown's Set_Axis_State: nothing belongs to a cycle
        c = codes[row]
        slot = _SLOTS * row
        if c == C_SYNC:
            _open(row, ts[row], period, encoder, ist, fst, ev, out)  # the controller's slot
            continue
        if c == C_ENC_TPDO:
            if ist[S_STARTED] != 0:
                ist[S_LOAD_HAVE] = 1
                ist[S_LOAD] = values[row, 0]
                _complete(0, slot, encoder, ist, ev, out)
            continue
        if c < _FIRST:
            continue
        j = (c - _FIRST) // _PER
        kind = (c - _FIRST) % _PER
        if kind == A_HB:
            ist[S_HB_ERR0 + j] = values[row, 0]
            ist[S_HB_ST0 + j] = values[row, 1]
        elif kind == A_IQ:
            ist[S_IQ0 + j] = values[row, 0]
            ist[S_DUE0 + j] = 0
            _complete(j, slot, encoder, ist, ev, out)
        elif kind == A_EST and ist[S_STARTED] != 0:
            ist[S_EST0 + j] = 1
            ist[S_MOT0 + j] = values[row, 0]
            ist[S_LG0 + j] = values[row, 1]
            _complete(j, slot, encoder, ist, ev, out)
        elif kind == A_STATE and ist[S_STARTED] != 0:
            ev[slot] = EV_CMD0 + j
            out[slot, 0] = cmd_disable
            ist[S_SHUT] = 1
        elif kind == A_TQ:
            if ist[S_STARTED] != 0:
                ev[slot] = EV_SP0 + j
                out[slot, 0] = values[row, 0]
                out[slot, 1] = ist[S_K] & 15
            ist[S_TQ0 + j] = 1
            if not encoder and ist[S_TQ0] != 0 and ist[S_TQ1] != 0:
                ist[S_TQ0] = 0
                ist[S_TQ1] = 0
                r1 = nxt[row]
                if r1 >= 0 and not _is_shutdown_pair(codes, values, nxt, row):
                    _open(row, ts[r1], period, encoder, ist, fst, ev, out)
