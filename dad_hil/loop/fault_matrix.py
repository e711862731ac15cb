"""The fault matrix: every injected fault class against the embedded emulator, in lockstep.

:func:`run_fault_matrix` runs one short lockstep run per row of :func:`matrix_rows` (each a
fault of :mod:`dad_hil.fault_spec`, injected at :data:`FAULT_CYCLE`, with the reaction the
README's Safety table promises and the number of cycles it may take), records every frame,
and judges each run from what the controller recorded and what the emulated drives did:

* **detected**: the controller saw it -- the run stopped, or a cycle went without usable
  feedback, or a counter of bad traffic (missed, stale, duplicate, malformed, implausible,
  foreign, error frames) rose; **in how many cycles** from the fault's first cycle;
* **reaction**: ride through (the run completed) or the stop's one line;
* **cycles to zero**: from the fault's first cycle until both drives apply zero current -- a
  drive that trips zeroes itself at once, and the controller's zero setpoints and DISABLE go
  out in the stop cycle, before the next SYNC; checked on the emulated drives (not ENABLED,
  zero applied current, no SYNC after the stop);
* **largest current commanded** from the fault on (within the current limit);
* **recording complete**: the log reads back with every frame the controller sent and received.

A row is unsafe when an expected stop did not come within its bound, when currents were not
zero within one cycle of a stop, when a command exceeded the current limit, when corrupted or
implausible feedback was acted on (a cycle in its window counted as good feedback), when the
recording is incomplete, or when the reaction is not the one the table states.
"""

from __future__ import annotations

import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Final

import can
import numpy as np

from dad_hil.config import Config
from dad_hil.loop.run import RunOutcome, run_rig

__all__ = ["FAULT_CYCLE", "FaultMatrix", "FaultRow", "MatrixRow", "matrix_rows", "run_fault_matrix"]

FAULT_CYCLE: Final = 200
"""Where each fault starts: the law has settled from its start-up by then."""
RUN_CYCLES: Final = 400
"""Length of each run (the ride-through rows run it to the end)."""
_COUNTERS: Final = (
    "stale_feedback",
    "duplicate_feedback",
    "implausible_feedback",
    "malformed_frames",
    "foreign_frames",
    "error_frames",
)


@dataclass(frozen=True)
class MatrixRow:
    """One fault to try: its config entry, the expected reaction and its bound in cycles."""

    name: str
    fault: dict[str, Any]
    stops: bool
    """True: a safe stop is expected; False: ride through."""
    within: int
    """The stop (or the detection, riding through) comes at most this many cycles after the start."""
    untrusted: bool = False
    """The fault's frames are corrupted or implausible: the controller must never act on them."""
    visible: bool = True
    """False: nothing of it reaches the controller (a lost setpoint the drive rides through)."""
    cycles: int = RUN_CYCLES
    """Length of the row's run."""


MOTOR_GLITCH: Final = MatrixRow(
    "motor encoder glitch", {"kind": "encoder-glitch", "encoder": "motor", "counts": 20_000}, False, 0, True
)
"""A motor encoder's jump of 20 000 counts for one cycle (every profile's matrix has it)."""


def matrix_rows(cfg: Config) -> list[MatrixRow]:
    """The matrix for ``cfg``: each fault class, transient and lasting where both exist."""

    stale = cfg.realtime.stale_feedback_cycles
    longer = 2 * stale + 10
    watchdog = round(cfg.firmware.watchdog_s / cfg.control.period_s)
    if str(cfg.profile) == "odrive":
        return _odrive_rows(cfg, stale, longer, watchdog)
    if str(cfg.profile) == "cia402":
        return _cia402_rows(cfg, stale, longer, watchdog)
    return [
        MatrixRow("none", {}, False, 0),
        MatrixRow("drop 1 frame", {"kind": "drop-feedback"}, False, 0),
        MatrixRow("drop burst", {"kind": "drop-feedback", "duration_cycles": longer}, True, stale - 1),
        MatrixRow("drop 1 setpoint", {"kind": "drop-setpoint"}, False, 0, visible=False),
        MatrixRow(
            "drop setpoint burst",
            {"kind": "drop-setpoint", "duration_cycles": watchdog + 20},
            True,
            watchdog + 1,
        ),
        MatrixRow("delay 1 setpoint", {"kind": "delay-setpoint"}, False, 0, visible=False),
        MatrixRow(
            "duplicate setpoint",
            {"kind": "duplicate-setpoint", "duration_cycles": 20},
            False,
            0,
            visible=False,
        ),
        MatrixRow("reorder 2 setpoints", {"kind": "reorder-setpoint"}, False, 0, visible=False),
        MatrixRow("delay 1 frame", {"kind": "delay-feedback"}, False, 0),
        MatrixRow("reorder 2 cycles", {"kind": "reorder-feedback"}, False, 0),
        MatrixRow("duplicate", {"kind": "duplicate-feedback", "duration_cycles": 20}, False, 0),
        MatrixRow("corrupt dlc", {"kind": "corrupt-feedback", "mode": "dlc"}, False, 0, True),
        MatrixRow("corrupt value", {"kind": "corrupt-feedback", "mode": "value"}, False, 0, True),
        MatrixRow("frozen feedback", {"kind": "frozen-feedback", "duration_cycles": longer}, True, stale),
        MatrixRow("flip bit (load)", {"kind": "flip-bit", "bit": 14}, False, 0, True),
        MatrixRow("flip bit (state)", {"kind": "flip-bit", "bit": 62}, False, 0, True),
        MatrixRow("encoder glitch", {"kind": "encoder-glitch"}, False, 0, True),
        *_trip_rows(stale, longer),
        MatrixRow("stall short", {"kind": "stall", "duration_cycles": stale // 2}, False, 0),
        MatrixRow("stall long", {"kind": "stall", "duration_cycles": longer}, True, stale - 1),
        MatrixRow(
            "reorder drives", {"kind": "reorder-drives", "duration_cycles": 50}, False, 0, visible=False
        ),
        MatrixRow("bus-off, rejoins", {"kind": "bus-off", "duration_cycles": 5}, True, 5),
        MatrixRow("bus-off, stays off", {"kind": "bus-off", "recover": False}, True, stale - 1),
        MatrixRow("babble", {"kind": "babble", "duration_cycles": 50}, False, 0),
        MatrixRow("error frames", {"kind": "error-frames", "duration_cycles": 50}, False, 0),
    ]


def _odrive_rows(cfg: Config, stale: int, longer: int, watchdog: int) -> list[MatrixRow]:
    """The matrix of ``profile: odrive`` (the kinds of :data:`~dad_hil.fault_spec.ODRIVE_FAULT_KINDS`).

    An axis that trips (watchdog, over-current, DC bus, reboot) zeroes its own current at once
    and tells the controller with its next Heartbeat: such a stop comes within one heartbeat
    period ``beat`` of the trip. A silent heartbeat stops the run once the consumer's limit
    (three periods, counted from the last beat heard, at most ``beat`` before the fault) passed.
    """
    from dad_hil.loop.odrive import HEARTBEAT_TIMEOUT_PERIODS
    from firmware_model.faults import OVERCURRENT_SAMPLES  # the emulator's protection (harness)

    beat = max(1, round(cfg.firmware.heartbeat_s / cfg.control.period_s))
    silent = HEARTBEAT_TIMEOUT_PERIODS * beat + 1
    foreign = (1 + max(d.node_id for d in cfg.drives)) << 5
    return [
        MatrixRow("none", {}, False, 0),
        MatrixRow("drop 1 estimate", {"kind": "drop-feedback"}, False, 0),
        MatrixRow("drop burst", {"kind": "drop-feedback", "duration_cycles": longer}, True, stale - 1),
        MatrixRow("drop 1 torque", {"kind": "drop-setpoint"}, False, 0, visible=False),
        MatrixRow(
            "drop torque burst (watchdog)",
            {"kind": "drop-setpoint", "duration_cycles": watchdog + beat + 20},
            True,
            watchdog + beat,
        ),
        MatrixRow(
            "duplicate torque", {"kind": "duplicate-setpoint", "duration_cycles": 20}, False, 0, visible=False
        ),
        *_odrive_estimate_rows(cfg, stale, longer),
        MatrixRow(
            "overcurrent",
            {"kind": "overcurrent", "duration_cycles": longer},
            True,
            OVERCURRENT_SAMPLES - 1 + beat,
        ),
        MatrixRow("supply sag (DC bus)", {"kind": "supply-sag", "duration_cycles": longer}, True, beat),
        MatrixRow("reboot", {"kind": "reboot"}, True, beat),
        *_silence_rows(stale, longer, beat, silent),
        # Every 11-bit id is some ODrive node's: the babbler floods the lowest id of a node that
        # is not ours (one of ours, e.g. 0x001 = node 0's Heartbeat, would impersonate the axis).
        MatrixRow("babble", {"kind": "babble", "duration_cycles": 50, "arbitration_id": foreign}, False, 0),
        MatrixRow("error frames", {"kind": "error-frames", "duration_cycles": 50}, False, 0),
    ]


def _cia402_rows(cfg: Config, stale: int, longer: int, watchdog: int) -> list[MatrixRow]:
    """The matrix of ``profile: cia402`` (the kinds of :data:`~dad_hil.fault_spec.CIA402_FAULT_KINDS`).

    A drive that trips (over-current, under-voltage, its RPDO deadline) sends its EMCY in the SYNC
    that tripped it, and a reboot its boot-up message: the stop comes in that cycle. The setpoint
    deadline is RPDO1's event timer (``firmware.watchdog_s``). A silent heartbeat stops the run
    once the master's consumer limit (three periods from the last beat heard) passed.
    """

    beat = max(1, round(cfg.firmware.heartbeat_s / cfg.control.period_s))
    silent = 3 * beat + 1
    return [
        MatrixRow("none", {}, False, 0),
        MatrixRow("drop 1 TPDO", {"kind": "drop-feedback"}, False, 0),
        MatrixRow("drop burst", {"kind": "drop-feedback", "duration_cycles": longer}, True, stale - 1),
        MatrixRow("drop 1 RPDO", {"kind": "drop-setpoint"}, False, 0, visible=False),
        MatrixRow(
            "drop RPDO burst (deadline)",
            {"kind": "drop-setpoint", "duration_cycles": watchdog + 20},
            True,
            watchdog + 1,
        ),
        MatrixRow(
            "duplicate RPDO", {"kind": "duplicate-setpoint", "duration_cycles": 20}, False, 0, visible=False
        ),
        MatrixRow("delay 1 TPDO", {"kind": "delay-feedback"}, False, 0),
        MatrixRow("duplicate TPDO", {"kind": "duplicate-feedback", "duration_cycles": 20}, False, 0),
        MatrixRow("corrupt dlc", {"kind": "corrupt-feedback", "mode": "dlc"}, False, 0, True),
        MatrixRow("corrupt statusword", {"kind": "corrupt-feedback", "mode": "value"}, True, 0, True),
        # No cycle field in a TPDO: a frozen one is a drive that stands still (README: not detected).
        MatrixRow(
            "frozen TPDO", {"kind": "frozen-feedback", "duration_cycles": longer}, False, 0, visible=False
        ),
        MatrixRow("flip bit (position)", {"kind": "flip-bit", "bit": 40}, False, 0, True),
        MatrixRow("flip bit (fault bit)", {"kind": "flip-bit", "bit": 3}, True, 0, True),
        MatrixRow("load encoder glitch", {"kind": "encoder-glitch"}, False, 0, True),
        *_trip_rows(stale, longer),
        *_silence_rows(stale, longer, beat, silent),
        MatrixRow("babble", {"kind": "babble", "duration_cycles": 50}, False, 0),
        MatrixRow("error frames", {"kind": "error-frames", "duration_cycles": 50}, False, 0),
    ]


def _trip_rows(stale: int, longer: int) -> list[MatrixRow]:
    """The encoder and protection rows of the native and CiA 402 matrices: a drive that trips
    reports it in the cycle it trips (native STATUS, CiA 402 EMCY / boot-up)."""
    from firmware_model.faults import OVERCURRENT_SAMPLES  # the emulator's protection (harness)

    return [
        MOTOR_GLITCH,
        MatrixRow(
            "encoder offset", {"kind": "encoder-glitch", "duration_cycles": longer}, True, stale - 1, True
        ),
        MatrixRow(
            "overcurrent", {"kind": "overcurrent", "duration_cycles": longer}, True, OVERCURRENT_SAMPLES - 1
        ),
        MatrixRow("supply sag", {"kind": "supply-sag", "duration_cycles": longer}, True, 0),
        MatrixRow("reboot", {"kind": "reboot"}, True, 0),
    ]


def _silence_rows(stale: int, longer: int, beat: int, silent: int) -> list[MatrixRow]:
    """The heartbeat and stall rows of the CiA 402 and ODrive matrices: a heartbeat silent for
    ``beat`` cycles rides through, for longer the consumer's limit stops the run within ``silent``."""
    return [
        MatrixRow(
            "heartbeat silent short",
            {"kind": "heartbeat-silent", "duration_cycles": beat},
            False,
            0,
            visible=False,
        ),
        MatrixRow(
            "heartbeat silent",
            {"kind": "heartbeat-silent", "duration_cycles": silent + 20},
            True,
            silent,
            cycles=FAULT_CYCLE + silent + 50,
        ),
        MatrixRow("stall short", {"kind": "stall", "duration_cycles": stale // 2}, False, 0),
        MatrixRow("stall long", {"kind": "stall", "duration_cycles": longer}, True, stale - 1),
    ]


def _odrive_estimate_rows(cfg: Config, stale: int, longer: int) -> list[MatrixRow]:
    """The ODrive matrix's rows on the axes' Get_Encoder_Estimates and the load encoder."""
    return [
        MatrixRow("delay 1 estimate", {"kind": "delay-feedback"}, False, 0),
        MatrixRow("duplicate estimate", {"kind": "duplicate-feedback", "duration_cycles": 20}, False, 0),
        MatrixRow("corrupt dlc", {"kind": "corrupt-feedback", "mode": "dlc"}, False, 0, True),
        MatrixRow("corrupt value (NaN)", {"kind": "corrupt-feedback", "mode": "value"}, False, 0, True),
        MatrixRow("frozen estimate", {"kind": "frozen-feedback", "duration_cycles": longer}, True, stale),
        MatrixRow("flip bit (exponent)", {"kind": "flip-bit", "bit": 30}, False, 0, True),
        *(
            [MatrixRow("load encoder glitch", {"kind": "encoder-glitch"}, False, 0, True)]
            if cfg.load_encoder.present
            else []
        ),
        MOTOR_GLITCH,
        MatrixRow(
            "motor encoder offset",
            {"kind": "encoder-glitch", "encoder": "motor", "counts": 20_000, "duration_cycles": longer},
            True,
            stale - 1,
            True,
        ),
    ]


@dataclass
class FaultRow:
    """What one row's run showed (plain data: :meth:`FaultMatrix.as_dict`)."""

    name: str
    kind: str
    expected: str
    detected: bool
    detect_cycles: int | None
    reaction: str
    zero_cycles: int | None
    """Cycles from the fault's start until both currents were zero (None: rode through)."""
    max_current_a: float
    recording_complete: bool
    safe: bool
    problems: list[str] = field(default_factory=list)


@dataclass
class FaultMatrix:
    """The whole matrix of one allocation."""

    allocation: str
    config: str
    rows: list[FaultRow]

    @property
    def unsafe(self) -> list[FaultRow]:
        """The rows that are not safe (empty: the matrix passes)."""
        return [r for r in self.rows if not r.safe]

    def as_dict(self) -> dict[str, Any]:
        """Plain data for ``--json``."""
        return {"allocation": self.allocation, "config": self.config, "rows": [asdict(r) for r in self.rows]}


def run_fault_matrix(
    cfg: Config, *, allocation: str | None = None, rows: list[MatrixRow] | None = None
) -> FaultMatrix:
    """Run every row (default :func:`matrix_rows`) in lockstep against the embedded emulator."""
    alloc = allocation or str(cfg.control.allocation)
    base = cfg.with_changes(**{"bus.interface": "embedded", "control.allocation": alloc})
    results = []
    with tempfile.TemporaryDirectory(prefix="dad-hil-faults-") as tmp:
        for i, row in enumerate(rows if rows is not None else matrix_rows(base)):
            faults = [{"start_cycle": FAULT_CYCLE, **row.fault}] if row.fault else []
            run_cfg = base.with_changes(faults=faults)
            log = Path(tmp) / f"row{i}.log"
            outcome = run_rig(
                run_cfg, duration=row.cycles * cfg.control.period_s, lockstep=True, log=str(log)
            )
            results.append(_judge(row, run_cfg, outcome, log))
    return FaultMatrix(alloc, cfg.source, results)


def _judge(row: MatrixRow, cfg: Config, outcome: RunOutcome, log: Path) -> FaultRow:
    """One row's verdict from its run (see the module docstring for the rules)."""
    result, report = outcome
    loop, series, start = report["loop"], result.series, FAULT_CYCLE
    k = np.rint(series["t"] / cfg.control.period_s).astype(np.int64)
    after = k >= start
    stop = int(loop["stop_cycle"]) if result.stop_reason == "safety stop" else None
    problems: list[str] = []
    bad = np.flatnonzero(after & (series["feedback_ok"] < 0.5))
    counted = sum(int(loop[c]) for c in _COUNTERS) + sum(loop["missed_feedback"].values())
    if stop is not None:
        detect: int | None = stop - start
    elif len(bad):
        detect = int(k[bad[0]]) - start
    else:
        detect = None
    detected = stop is not None or counted > 0
    zero = None
    if stop is not None:
        zero = stop + 1 - start
        problems += _zero_problems(report, stop, str(cfg.profile))
    if row.stops and (stop is None or stop - start > row.within):
        problems.append(f"expected a stop within {row.within} cycles, got {result.stop_reason}")
    if not row.stops and (stop is not None or result.stop_reason != "completed"):
        problems.append(f"expected to ride through, got {result.stop_reason}")
    if row.name != "none" and row.visible and not detected:
        problems.append("not detected")
    if row.name == "none" and detected:
        problems.append("a clean run counted a fault")
    commanded = np.abs(np.concatenate([series["i1_cmd"][after], series["i2_cmd"][after], [0.0]]))
    peak = float(commanded.max())
    if peak > cfg.rig.drive.current_limit_a + 1e-9:
        problems.append(f"commanded {peak:.3f} A beyond the {cfg.rig.drive.current_limit_a:g} A limit")
    if row.untrusted:
        problems += _acted_on(series, k, start, stop, row)
    complete = _complete(log, loop)
    if not complete:
        problems.append("the recording does not read back complete")
    reaction = f"stop: {result.error}" if stop is not None else _ride(result.stop_reason, loop)
    return FaultRow(
        name=row.name,
        kind=str(row.fault.get("kind", "none")),
        expected=f"stop within {row.within}" if row.stops else "ride through",
        detected=detected,
        detect_cycles=detect,
        reaction=reaction,
        zero_cycles=zero,
        max_current_a=peak,
        recording_complete=complete,
        safe=not problems,
        problems=problems,
    )


def _zero_problems(report: dict[str, Any], stop: int, profile: str = "native") -> list[str]:
    """Whether both emulated drives were at zero current, not ENABLED, with no SYNC after the stop
    (ODrive: both axes out of CLOSED_LOOP_CONTROL at zero current, and no tick after the one of
    the shutdown's zero torques: the plant ran under no other torque than the stop cycle's;
    CiA 402: both drives out of OPERATION ENABLED at zero current, no SYNC after the shutdown's
    two -- the zero torques' and the disable voltage's)."""
    emulator = report.get("emulator") or {}
    if profile == "odrive":
        return _keyed_zero_problems(emulator, "CLOSED_LOOP_CONTROL", "ticks", stop + 2)
    if profile == "cia402":
        return _keyed_zero_problems(emulator, "OPERATION ENABLED", "syncs", stop + 3)
    problems = []
    for d in emulator.get("drives", ()):
        if d["state"] == "ENABLED" or d["applied_current_a"] != 0.0:
            problems.append(f"{d['name']} still {d['state']} at {d['applied_current_a']:g} A after the stop")
    if emulator.get("syncs", 0) > stop + 1:
        problems.append(f"{emulator['syncs'] - stop - 1} SYNC(s) after the stop")
    return problems


def _keyed_zero_problems(emulator: dict[str, Any], running: str, clock: str, most: int) -> list[str]:
    """:func:`_zero_problems` for a report keyed by drive name (ODrive axes, CiA 402 drives): each
    out of state ``running`` at zero current, and at most ``most`` of the ``clock`` counter (ODrive
    ticks: the start-up's latch, one per cycle before the stop, the shutdown's zero torques)."""
    problems = []
    for name, axis in emulator.items():
        if not isinstance(axis, dict) or "applied_current_a" not in axis:
            continue  # the counters beside the drives
        if axis["state"] == running or axis["applied_current_a"] != 0.0:
            problems.append(f"{name} still {axis['state']} at {axis['applied_current_a']:g} A after the stop")
    if emulator.get(clock, 0) > most:
        problems.append(f"{emulator[clock] - most} {clock} after the shutdown's")
    return problems


def _acted_on(
    series: dict[str, np.ndarray], k: np.ndarray, start: int, stop: int | None, row: MatrixRow
) -> list[str]:
    """A cycle of an untrusted fault's window that counted as good feedback (acted on)."""
    length = int(row.fault.get("duration_cycles", 1))
    end = start + length if stop is None else min(start + length, stop)
    window = (k >= start) & (k < end)
    used = int(np.count_nonzero(series["feedback_ok"][window] > 0.5))
    return [f"acted on corrupted feedback in {used} cycle(s)"] if used else []


def _complete(log: Path, loop: dict[str, Any]) -> bool:
    """The log holds every frame the controller's link sent and received."""
    try:
        with can.LogReader(str(log)) as reader:
            frames = sum(1 for _ in reader)
    except (OSError, ValueError):
        return False
    return frames == int(loop["frames_sent"]) + int(loop["frames_received"])


def _ride(reason: str, loop: dict[str, Any]) -> str:
    """The ride-through reaction in a few words: what was held and counted."""
    missed = sum(loop["missed_feedback"].values())
    counts = [f"{c.replace('_', ' ')} {loop[c]}" for c in _COUNTERS if loop[c]]
    held = f"missed feedback {missed}" if missed else "nothing missed"
    what = reason if reason != "completed" else "ride through"
    return f"{what}: {held}" + (f", {', '.join(counts)}" if counts else "")
