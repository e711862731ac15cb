"""Cycle reconstruction: the decoded frames of a recorded run -> one row per control cycle.

**Reconstruct** (:class:`CycleBuilder`): a jitted state machine over the decoded frames in log
order rebuilds the controller's view of every cycle (docs/design.md §2, :mod:`dad_hil.loop.controller`):

* SYNC opens cycle k. The run numbers its cycles from 0 and SYNC carries k mod 256, so the
  first SYNC's counter is its k (cycles the run skipped before it included); from there k
  follows the SYNC counter with its wrap (Δk = Δcounter mod 256, plus whole wraps when the SYNC
  timestamps say that many periods passed), so cycles the run skipped after an overrun keep
  their true time t = k·period. A SYNC repeating the previous counter with no time gap is a
  duplicate and ignored.
* FEEDBACK of drive j is used for cycle k when it arrives after SYNC k and before the first
  SETPOINT answering k, carries cycle = k mod 16, and not both drives have answered yet (the
  loop stops collecting then); any other feedback is stale (counted).
* the first SETPOINT per drive with cycle = k mod 16 is what the controller sent for cycle k.
  The controller zeroes both setpoints before disabling the drives, so when DRIVE_COMMAND
  DISABLE follows, the last zero setpoint before it belongs to the shutdown, not to the cycle.
* a cycle is recorded when it was answered by a setpoint; the last cycle of a log (or the one
  interrupted by the shutdown) without a setpoint for every drive is one the run never
  completed (a safety stop, or the damage in a truncated file) and is dropped, as the run
  drops it.
* on each recorded cycle the positions of the drives that answered are unwrapped with the
  :class:`~dad_hil.wire.protocol.Unwrapper` rule; when both answered, the law ran: θ and r(t) are
  those of this cycle, otherwise they, the setpoints and the measured currents hold their last
  values -- exactly what the real-time loop records.

So for a log of our own the rebuilt series equal the run's recorded ones value for value, and
``compute_metrics`` gives the run's numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from dad_hil.control.reference import reference
from dad_hil.errors import LogError
from dad_hil.jit import njit
from dad_hil.logs.decode import DecodedChunk, FrameDecoder
from dad_hil.logs.spill import ColumnFile, SpillDir
from dad_hil.wire.layout import SignalLayout
from dad_hil.wire.protocol import Command, MessageKind

__all__ = ["BOTH_DRIVES", "SERIES_BLOCK", "CycleBuilder", "CycleRows"]

# --- cycle reconstruction -------------------------------------------------------------------------

# Event types fed to the kernel (index 0/1 = the first/second configured drive).
EV_NONE, EV_SYNC, EV_FB0, EV_FB1, EV_SP0, EV_SP1, EV_CMD0, EV_CMD1 = -1, 0, 1, 2, 3, 4, 5, 6

BOTH_DRIVES: Final = 3
"""``fb_mask`` / ``sp_mask`` value when both drives' frames are there (bits 0 and 1)."""
_SYNC_COUNTER_MOD: Final = 256
_RAW_CURRENT_BITS: Final = 32
"""Raw currents are kept as int32 per cycle (the DBC's are 16 bits)."""
_CYCLE_MOD: Final = 16

# Integer state of the kernel (carried from chunk to chunk).
(
    I_STARTED,
    I_K,
    I_COUNTER,
    I_CYC,
    I_WINDOW,
    I_DISABLE,
    I_FB_HAVE0,
    I_FB_HAVE1,
    I_FB_LOAD0,
    I_FB_LOAD1,
    I_FB_MOTOR0,
    I_FB_MOTOR1,
    I_FB_CUR0,
    I_FB_CUR1,
    I_FB_STATE0,
    I_FB_STATE1,
    I_SP_N0,
    I_SP_N1,
    I_SP_VAL0,
    I_SP_VAL1,
    I_SP_LAST_OK0,
    I_SP_LAST_OK1,
    I_SP_LAST_VAL0,
    I_SP_LAST_VAL1,
    I_U0,
    I_U1,
    I_IM0,
    I_IM1,
    I_ST0,
    I_ST1,
    I_UNW_LOAD_INIT0,
    I_UNW_LOAD_INIT1,
    I_UNW_LOAD_LAST0,
    I_UNW_LOAD_LAST1,
    I_UNW_LOAD0,
    I_UNW_LOAD1,
    I_UNW_MOT_INIT0,
    I_UNW_MOT_INIT1,
    I_UNW_MOT_LAST0,
    I_UNW_MOT_LAST1,
    I_UNW_MOT0,
    I_UNW_MOT1,
    I_LAW_K,
    I_THETA,
    # counters reported to the user
    I_STALE,
    I_DUP_FB,
    I_DUP_SYNC,
    I_SKIPPED,
    I_MISSED0,
    I_MISSED1,
    I_NO_SP,
    I_SP_MISMATCH,
    I_BEFORE,
    I_DROPPED,
    I_SYNCS,
    N_ISTATE,
) = range(56)
F_SYNC_TS, F_FB_TS0, F_FB_TS1, N_FSTATE = range(4)

# Columns of the kernel's per-cycle output.
(
    C_K,
    C_FB_MASK,
    C_SP_MASK,
    C_LOAD0,
    C_MOTOR0,
    C_MOTOR1,
    C_LAW_K,
    C_THETA,
    C_U0,
    C_U1,
    C_IM0,
    C_IM1,
    C_ST0,
    C_ST1,
    N_COLS_I,
) = range(15)
C_SYNC_TS, C_LATENCY, N_COLS_F = range(3)


@njit(cache=True)
def _unwrap(ist: NDArray[np.int64], i_init: int, i_last: int, i_val: int, raw: int, bits: int) -> int:
    """Unwrapper.update with reference 0 (the wire value is the first count), on kernel state."""
    mod = np.int64(1) << bits
    half = mod >> 1
    mask = mod - 1
    if ist[i_init] == 0:
        val = ((raw + half) & mask) - half
        ist[i_init] = 1
    else:
        val = ist[i_val] + (((raw - ist[i_last] + half) & mask) - half)
    ist[i_last] = raw
    ist[i_val] = val
    return int(val)


# numba compiles a kernel called from another once per argument *type*, and a literal constant
# is a type of its own (``Literal[bool](True)``, ``Literal[int](0)``): the calls below with
# literals compiled ``_close_cycle`` three times (1.9 s of a cold ``analyze`` instead of 0.8 s).
# Typed values (np.bool_, np.int64) are plain ``boolean`` / ``int64``: one signature for all.
_AT_END: Final = np.bool_(True)
_NOT_AT_END: Final = np.bool_(False)


@njit(cache=True)
def _close_cycle(
    ist: NDArray[np.int64],
    fst: NDArray[np.float64],
    out_i: NDArray[np.int64],
    out_f: NDArray[np.float64],
    n_out: Any,
    at_end: bool | np.bool_,
    load_bits: int,
    motor_bits: int,
) -> Any:
    """Finish the open cycle: record it as the real-time loop did, or drop it if never answered.

    The last cycle of a log (or the one the shutdown interrupted) counts only with a setpoint for
    every drive: a truncated file may stop between them, and that cycle was never completed.
    """
    final = at_end or ist[I_DISABLE] != 0
    # int(): numba adds booleans as integers, numpy (DAD_HIL_NO_JIT) as a logical or (True + True is True)
    n_answered = int(ist[I_SP_N0] > 0) + int(ist[I_SP_N1] > 0)
    answered = n_answered == 2 if final else n_answered > 0
    if not answered and final:
        ist[I_DROPPED] += 1
        return n_out
    if not answered:
        ist[I_NO_SP] += 1
    fb_mask = 0
    for j in range(2):
        if ist[I_FB_HAVE0 + j] != 0:
            fb_mask |= 1 << j
            _unwrap(
                ist,
                I_UNW_LOAD_INIT0 + j,
                I_UNW_LOAD_LAST0 + j,
                I_UNW_LOAD0 + j,
                ist[I_FB_LOAD0 + j],
                load_bits,
            )
            _unwrap(
                ist,
                I_UNW_MOT_INIT0 + j,
                I_UNW_MOT_LAST0 + j,
                I_UNW_MOT0 + j,
                ist[I_FB_MOTOR0 + j],
                motor_bits,
            )
            ist[I_IM0 + j] = ist[I_FB_CUR0 + j]
            ist[I_ST0 + j] = ist[I_FB_STATE0 + j]
        else:
            ist[I_MISSED0 + j] += 1
    latency = np.nan
    if fb_mask == BOTH_DRIVES:  # the law ran on drive 1's load counts at t = k·T
        ist[I_LAW_K] = ist[I_K]
        ist[I_THETA] = ist[I_UNW_LOAD0]
        latency = max(fst[F_FB_TS0], fst[F_FB_TS1]) - fst[F_SYNC_TS]
    sp_mask = 0
    for j in range(2):
        if ist[I_SP_N0 + j] > 0:
            sp_mask |= 1 << j
            ist[I_U0 + j] = ist[I_SP_VAL0 + j]
    out_i[n_out, C_K] = ist[I_K]
    out_i[n_out, C_FB_MASK] = fb_mask
    out_i[n_out, C_SP_MASK] = sp_mask
    out_i[n_out, C_LOAD0] = ist[I_UNW_LOAD0]
    out_i[n_out, C_MOTOR0] = ist[I_UNW_MOT0]
    out_i[n_out, C_MOTOR1] = ist[I_UNW_MOT1]
    out_i[n_out, C_LAW_K] = ist[I_LAW_K]
    out_i[n_out, C_THETA] = ist[I_THETA]
    out_i[n_out, C_U0] = ist[I_U0]
    out_i[n_out, C_U1] = ist[I_U1]
    out_i[n_out, C_IM0] = ist[I_IM0]
    out_i[n_out, C_IM1] = ist[I_IM1]
    out_i[n_out, C_ST0] = ist[I_ST0]
    out_i[n_out, C_ST1] = ist[I_ST1]
    out_f[n_out, C_SYNC_TS] = fst[F_SYNC_TS]
    out_f[n_out, C_LATENCY] = latency
    return n_out + 1


@njit(cache=True, refcount=False)
def _cycle_kernel(
    ev: NDArray[np.int8],
    a: NDArray[np.int64],
    b: NDArray[np.int64],
    c: NDArray[np.int64],
    cyc: NDArray[np.int64],
    st: NDArray[np.int64],
    ts: NDArray[np.float64],
    period: float,
    load_bits: int,
    motor_bits: int,
    cmd_disable: int,
    ist: NDArray[np.int64],
    fst: NDArray[np.float64],
    out_i: NDArray[np.int64],
    out_f: NDArray[np.float64],
) -> int:
    """Walk one chunk's events in log order; append finished cycles to out_*; return how many.

    One step per event type; they share the kernel state ``ist``/``fst`` (carried from chunk to
    chunk). Compiled without reference counts (see :func:`dad_hil.jit.njit`): it allocates nothing.
    """
    n_out: Any = np.int64(0)  # not the literal 0: see _NOT_AT_END
    for row in range(len(ev)):
        e = ev[row]
        if e == EV_NONE:
            continue
        if e == EV_SYNC:
            n_out = _on_sync(a[row], ts[row], period, ist, fst, out_i, out_f, n_out, load_bits, motor_bits)
        elif ist[I_STARTED] == 0:
            ist[I_BEFORE] += 1
        elif e in (EV_FB0, EV_FB1):
            _on_feedback(e - EV_FB0, a[row], b[row], c[row], cyc[row], st[row], ts[row], ist, fst)
        elif e in (EV_SP0, EV_SP1):
            _on_setpoint(e - EV_SP0, a[row], cyc[row], ist)
        elif a[row] == cmd_disable and ist[I_DISABLE] == 0:
            _on_disable(ist)
    return n_out


@njit(cache=True, inline=True)
def _on_sync(counter, t, period, ist, fst, out_i, out_f, n_out, load_bits, motor_bits):
    """A SYNC: close the open cycle and open the next (k from the counter); returns the rows out."""
    if ist[I_STARTED] != 0:
        dk = (counter - ist[I_COUNTER]) & (_SYNC_COUNTER_MOD - 1)
        # Whole counter wraps only when the timestamps say that many periods passed.
        # Δcounter = 1 is always the next cycle: a lockstep run never skips and may
        # run far slower than the period (a loaded machine, a VM), and the real-time
        # loop never skips a multiple of 256 slots (realtime.py), so it cannot be 257.
        elapsed = (t - fst[F_SYNC_TS]) / period
        wraps = 0
        if dk != 1 and elapsed - dk > 0.5 * _SYNC_COUNTER_MOD:
            wraps = math.floor((elapsed - dk) / _SYNC_COUNTER_MOD + 0.5)
        if dk == 0 and wraps == 0:
            ist[I_DUP_SYNC] += 1
            return n_out
        n_out = _close_cycle(ist, fst, out_i, out_f, n_out, _NOT_AT_END, load_bits, motor_bits)
        dk += wraps * _SYNC_COUNTER_MOD
        ist[I_SKIPPED] += dk - 1
        ist[I_K] += dk
    else:
        # The run numbers its cycles from 0 and SYNC carries k mod 256, so the first
        # SYNC's counter is its cycle index (cycles skipped before it included).
        ist[I_STARTED] = 1
        ist[I_K] = counter
        ist[I_LAW_K] = -1
    ist[I_SYNCS] += 1
    ist[I_COUNTER] = counter
    ist[I_CYC] = ist[I_K] & (_CYCLE_MOD - 1)
    ist[I_WINDOW] = 1
    ist[I_DISABLE] = 0
    for j in range(2):
        ist[I_FB_HAVE0 + j] = 0
        ist[I_SP_N0 + j] = 0
        ist[I_SP_LAST_OK0 + j] = 0
    fst[F_SYNC_TS] = t
    return n_out


@njit(cache=True, inline=True)
def _on_feedback(j, load, motor, current, cycle, state, t, ist, fst):
    """Drive j's FEEDBACK: used for the open cycle, or counted stale / duplicate."""
    if cycle != ist[I_CYC] or ist[I_WINDOW] == 0:
        ist[I_STALE] += 1
    elif ist[I_FB_HAVE0] != 0 and ist[I_FB_HAVE1] != 0:
        ist[I_DUP_FB] += 1  # the loop stopped collecting once both drives had answered
    else:
        ist[I_FB_HAVE0 + j] = 1
        ist[I_FB_LOAD0 + j] = load
        ist[I_FB_MOTOR0 + j] = motor
        ist[I_FB_CUR0 + j] = current
        ist[I_FB_STATE0 + j] = state
        fst[F_FB_TS0 + j] = t


@njit(cache=True, inline=True)
def _on_setpoint(j, value, cycle, ist):
    """Drive j's SETPOINT: the first for the open cycle is what the controller sent for it."""
    if cycle != ist[I_CYC]:
        ist[I_SP_MISMATCH] += 1
        ist[I_SP_LAST_OK0 + j] = 0
    else:
        if ist[I_SP_N0 + j] == 0:
            ist[I_SP_VAL0 + j] = value
        ist[I_SP_N0 + j] += 1
        ist[I_SP_LAST_OK0 + j] = 1
        ist[I_SP_LAST_VAL0 + j] = value
        ist[I_WINDOW] = 0  # the controller decided: feedback after this is not used


@njit(cache=True, inline=True)
def _on_disable(ist):
    """The first DISABLE of a cycle: the shutdown, not the cycle, owns the zero setpoints before it.

    The controller zeroes the setpoints just before DISABLE.
    """
    ist[I_DISABLE] = 1
    for j in range(2):
        if ist[I_SP_LAST_OK0 + j] != 0 and ist[I_SP_LAST_VAL0 + j] == 0 and ist[I_SP_N0 + j] > 0:
            ist[I_SP_N0 + j] -= 1


@njit(cache=True)
def _finish_kernel(
    ist: NDArray[np.int64],
    fst: NDArray[np.float64],
    out_i: NDArray[np.int64],
    out_f: NDArray[np.float64],
    load_bits: int,
    motor_bits: int,
) -> int:
    """Close the last open cycle at the end of the log (dropped when never answered)."""
    if ist[I_STARTED] == 0:
        return 0
    n = _close_cycle(ist, fst, out_i, out_f, np.int64(0), _AT_END, load_bits, motor_bits)
    ist[I_STARTED] = 0
    return n


@njit(cache=True)
def _references(q: NDArray[np.float64], law_k: NDArray[np.int64], period: float) -> NDArray[np.float64]:
    """r at the time of the last law step of each cycle (0 before the first), with the law's own generator."""
    r = np.zeros(len(law_k))
    for i in range(len(law_k)):
        if law_k[i] >= 0:
            r[i] = reference(q, law_k[i] * period)[0]
    return r


SERIES_BLOCK: Final = 1 << 18
"""Cycles turned into series at a time when the series go to disk."""
_METRIC_SERIES: Final = (
    "t", "r", "theta", "i1_cmd", "i2_cmd", "i1_meas", "i2_meas", "motor1_counts", "motor2_counts",
)  # fmt: skip
_FULL_SERIES: Final = (
    "error", "load_counts", "feedback_ok", "state1", "state2", "sync_time_s", "feedback_latency_s",
)  # fmt: skip


@dataclass(frozen=True)
class CycleRows:
    """The rebuilt control cycles, one row per recorded cycle (compact columns: ~92 bytes a cycle)."""

    k: NDArray[np.int64]
    """The run's cycle index (t = k·period), from the SYNC counter (see the module docstring)."""
    fb_mask: NDArray[np.int8]
    """Bit j set when drive j's feedback was used this cycle (BOTH_DRIVES: the law ran)."""
    sp_mask: NDArray[np.int8]
    """Bit j set when the log holds drive j's setpoint for this cycle (else it was held)."""
    load0: NDArray[np.int64]
    """Drive 1's unwrapped load counts (held when it did not answer)."""
    motor: NDArray[np.int64]
    """(n, 2) unwrapped motor counts per drive (held)."""
    law_k: NDArray[np.int64]
    """Cycle of the last law step (-1 before the first): θ and r(t) are those of that step."""
    theta_counts: NDArray[np.int64]
    """Load counts the last law step ran on."""
    setpoint_raw: NDArray[np.int32]
    """(n, 2) raw SETPOINT current per drive, as sent (held when no frame)."""
    measured_raw: NDArray[np.int32]
    """(n, 2) raw FEEDBACK current per drive (held)."""
    state: NDArray[np.int8]
    """(n, 2) FEEDBACK drive state per drive (held)."""
    sync_time: NDArray[np.float64]
    """SYNC timestamp of the cycle (log clock, s)."""
    feedback_latency: NDArray[np.float64]
    """Later feedback minus SYNC timestamp (s), NaN when not both drives answered."""

    def __len__(self) -> int:
        return len(self.k)

    @staticmethod
    def concat(parts: list[dict[str, NDArray[Any]]]) -> CycleRows:
        """Join blocks of columns (as :func:`_columns` makes them) in order, emptying ``parts``.

        Column by column, each block's array is dropped as soon as it is copied, so the peak is
        the result plus one column, not twice the rows.
        """
        if not parts:
            parts.append(_columns(np.zeros((0, N_COLS_I), np.int64), np.zeros((0, N_COLS_F))))
        cols = {}
        for name in CycleRows.__dataclass_fields__:
            blocks = [p.pop(name) for p in parts]
            cols[name] = blocks[0] if len(blocks) == 1 else np.concatenate(blocks)
            del blocks
        parts.clear()
        return CycleRows(**cols)


def _columns(out_i: NDArray[np.int64], out_f: NDArray[np.float64]) -> dict[str, NDArray[Any]]:
    """The kernel's output block as CycleRows columns (compact dtypes, own memory)."""
    return {
        "k": out_i[:, C_K].copy(),
        "fb_mask": out_i[:, C_FB_MASK].astype(np.int8),
        "sp_mask": out_i[:, C_SP_MASK].astype(np.int8),
        "load0": out_i[:, C_LOAD0].copy(),
        "motor": out_i[:, C_MOTOR0 : C_MOTOR1 + 1].copy(),
        "law_k": out_i[:, C_LAW_K].copy(),
        "theta_counts": out_i[:, C_THETA].copy(),
        "setpoint_raw": out_i[:, C_U0 : C_U1 + 1].astype(np.int32),
        "measured_raw": out_i[:, C_IM0 : C_IM1 + 1].astype(np.int32),
        "state": out_i[:, C_ST0 : C_ST1 + 1].astype(np.int8),
        "sync_time": out_f[:, C_SYNC_TS].copy(),
        "feedback_latency": out_f[:, C_LATENCY].copy(),
    }


class CycleBuilder:
    """Feeds decoded chunks through the reconstruction kernel; :meth:`finish` gives all cycles.

    With a ``spill`` directory the rows go to its files as they are rebuilt and :meth:`finish`
    returns them as read-only memmaps: the memory used no longer grows with the log (~92 bytes
    a cycle otherwise).
    """

    def __init__(self, decoder: FrameDecoder, period_s: float, spill: SpillDir | None = None) -> None:
        proto = decoder.proto
        if len(proto.node_ids) != 2:
            raise LogError(f"log reconstruction needs exactly 2 drives, the config has {len(proto.node_ids)}")
        self.decoder = decoder
        self.period = float(period_s)
        self.load_bits = proto.load_position_bits
        self.motor_bits = proto.motor_position_bits
        n1, n2 = proto.node_ids
        sync = decoder.layout(MessageKind.SYNC)
        fb = [decoder.layout(MessageKind.FEEDBACK, n) for n in (n1, n2)]
        sp = [decoder.layout(MessageKind.SETPOINT, n) for n in (n1, n2)]
        cmd = [decoder.layout(MessageKind.COMMAND, n) for n in (n1, n2)]
        # (message name, event type, [(signal, slot)]) — slots a, b, c, cyc, st of the kernel
        self._plan: list[tuple[str, int, list[tuple[str, str]]]] = [(sync.name, EV_SYNC, [("counter", "a")])]
        for j in range(2):
            self._plan.append(
                (
                    fb[j].name,
                    EV_FB0 + j,
                    [
                        ("load_position", "a"),
                        ("motor_position", "b"),
                        ("current_measured", "c"),
                        ("cycle", "cyc"),
                        ("state", "st"),
                    ],
                )
            )
            self._plan.append((sp[j].name, EV_SP0 + j, [("current_setpoint", "a"), ("cycle", "cyc")]))
            self._plan.append((cmd[j].name, EV_CMD0 + j, [("command", "a")]))
        for sig in (*self.setpoint_signals, *self.measured_signals):
            if sig.length > _RAW_CURRENT_BITS:
                raise LogError(f"signal {sig.name}: more than {_RAW_CURRENT_BITS} bits is not supported")
        self.sync_name = sync.name
        self._ist = np.zeros(N_ISTATE, np.int64)
        self._fst = np.full(N_FSTATE, np.nan)
        self._parts: list[dict[str, NDArray[Any]]] = []
        self._rows: CycleRows | None = None
        self._spill = spill
        self._files: dict[str, ColumnFile] = {}

    # The current signals are looked up when used: a CiA 402 decoder learns each drive's scale
    # (its rated torque 0x6076) from the log's SDO answers while it reads.
    @property
    def setpoint_signals(self) -> tuple[SignalLayout, SignalLayout]:
        """Per drive, the signal whose raw values ``setpoint_raw`` holds (its scale: A per LSB)."""
        n1, n2 = self.decoder.proto.node_ids
        a, b = (self.decoder.layout(MessageKind.SETPOINT, n).signal("current_setpoint") for n in (n1, n2))
        return a, b

    @property
    def measured_signals(self) -> tuple[SignalLayout, SignalLayout]:
        """Per drive, the signal whose raw values ``measured_raw`` holds."""
        n1, n2 = self.decoder.proto.node_ids
        a, b = (self.decoder.layout(MessageKind.FEEDBACK, n).signal("current_measured") for n in (n1, n2))
        return a, b

    @property
    def setpoint_signal(self) -> SignalLayout:
        """Drive 1's setpoint signal (both drives share it on the native protocol)."""
        return self.setpoint_signals[0]

    def _keep(self, cols: dict[str, NDArray[Any]]) -> None:
        if self._spill is None:
            self._parts.append(cols)
            return
        for name, block in cols.items():
            if name not in self._files:
                self._files[name] = self._spill.column(name, block.dtype, block.shape[1:])
            self._files[name].append(block)

    def feed(self, dc: DecodedChunk) -> None:
        """Run one decoded chunk through the kernel."""
        n = len(dc)
        if n == 0:
            return
        ev = np.full(n, EV_NONE, np.int8)
        slots = {s: np.zeros(n, np.int64) for s in ("a", "b", "c", "cyc", "st")}
        for name, event, mapping in self._plan:
            dm = dc.messages.get(name)
            if dm is None:
                continue
            ev[dm.rows] = event
            for signal, slot in mapping:
                slots[slot][dm.rows] = dm.raw[signal]
        sync = dc.messages.get(self.sync_name)
        cap = (len(sync) if sync is not None else 0) + 1
        out_i = np.empty((cap, N_COLS_I), np.int64)
        out_f = np.empty((cap, N_COLS_F), np.float64)
        m = _cycle_kernel(
            ev, slots["a"], slots["b"], slots["c"], slots["cyc"], slots["st"], dc.timestamp,
            self.period, self.load_bits, self.motor_bits, int(Command.DISABLE),
            self._ist, self._fst, out_i, out_f,
        )  # fmt: skip
        if m:
            self._keep(_columns(out_i[:m], out_f[:m]))

    def finish(self) -> CycleRows:
        """Close the last cycle and return every recorded cycle (call once, at the end of the log)."""
        out_i = np.empty((1, N_COLS_I), np.int64)
        out_f = np.empty((1, N_COLS_F), np.float64)
        m = _finish_kernel(self._ist, self._fst, out_i, out_f, self.load_bits, self.motor_bits)
        if m:
            self._keep(_columns(out_i[:m], out_f[:m]))
        if self._rows is None:
            if self._files:
                self._rows = CycleRows(**{name: f.array() for name, f in self._files.items()})
                self._files.clear()
            else:
                self._rows = CycleRows.concat(self._parts)
        return self._rows

    @property
    def syncs(self) -> int:
        """SYNC frames that opened a cycle so far (duplicates excluded)."""
        return int(self._ist[I_SYNCS])

    def counters(self) -> dict[str, Any]:
        """What the reconstruction counted (JSON-able)."""
        ist = self._ist
        return {
            "syncs": int(ist[I_SYNCS]),
            "skipped_cycles": int(ist[I_SKIPPED]),
            "duplicate_syncs": int(ist[I_DUP_SYNC]),
            "missed_feedback": [int(ist[I_MISSED0]), int(ist[I_MISSED1])],
            "stale_feedback": int(ist[I_STALE]),
            "duplicate_feedback": int(ist[I_DUP_FB]),
            "cycles_without_setpoint": int(ist[I_NO_SP]),
            "setpoints_for_other_cycles": int(ist[I_SP_MISMATCH]),
            "frames_before_first_sync": int(ist[I_BEFORE]),
            "unanswered_cycles_dropped": int(ist[I_DROPPED]),
        }

    def series(
        self,
        rows: CycleRows,
        rad_per_count: float,
        q: NDArray[np.float64],
        *,
        full: bool = True,
        spill: SpillDir | None = None,
        block: int = SERIES_BLOCK,
    ) -> dict[str, NDArray[np.float64]]:
        """Named float series, value for value what the real-time loop records.

        ``rad_per_count`` is radians per load count (2π / counts per rev, computed as the law
        does); ``q`` the packed reference parameters of the config. Without ``full`` only the
        series the metrics need (t, r, theta, currents, motor counts), to save memory on long logs.
        With ``spill`` every series is a memmap in that directory, filled ``block`` rows at a
        time (the same elementwise arithmetic, so the same values).
        """
        n = len(rows)
        names = list(_METRIC_SERIES) + (list(_FULL_SERIES) if full else [])
        if spill is None:
            return self._series_block(rows, 0, n, rad_per_count, q, full)
        out = {name: spill.array(name, (n,)) for name in names}
        for s in range(0, n, block):
            e = min(n, s + block)
            for name, values in self._series_block(rows, s, e, rad_per_count, q, full).items():
                out[name][s:e] = values
        return out

    def _series_block(
        self, rows: CycleRows, s: int, e: int, rad_per_count: float, q: NDArray[np.float64], full: bool
    ) -> dict[str, NDArray[np.float64]]:
        """The series of rows [s, e)."""
        (sp1, sp2), (fb1, fb2) = self.setpoint_signals, self.measured_signals
        law_k = np.asarray(rows.law_k[s:e])
        ran = law_k >= 0
        theta = np.where(ran, rows.theta_counts[s:e].astype(np.float64) * rad_per_count, 0.0)
        out = {
            "t": rows.k[s:e].astype(np.float64) * self.period,
            "r": _references(q, law_k, self.period),
            "theta": theta,
            "i1_cmd": sp1.physical(rows.setpoint_raw[s:e, 0]),
            "i2_cmd": sp2.physical(rows.setpoint_raw[s:e, 1]),
            "i1_meas": fb1.physical(rows.measured_raw[s:e, 0]),
            "i2_meas": fb2.physical(rows.measured_raw[s:e, 1]),
            "motor1_counts": rows.motor[s:e, 0].astype(np.float64),
            "motor2_counts": rows.motor[s:e, 1].astype(np.float64),
        }
        if full:
            out["error"] = out["theta"] - out["r"]
            out["load_counts"] = rows.load0[s:e].astype(np.float64)
            out["feedback_ok"] = (rows.fb_mask[s:e] == BOTH_DRIVES).astype(np.float64)
            out["state1"] = rows.state[s:e, 0].astype(np.float64)
            out["state2"] = rows.state[s:e, 1].astype(np.float64)
            out["sync_time_s"] = np.asarray(rows.sync_time[s:e])
            out["feedback_latency_s"] = np.asarray(rows.feedback_latency[s:e])
        return out
