"""Log analysis: a recorded run turns back into the run's series and metrics, whatever the log format.

Real parts throughout: lockstep runs over the in-process emulator (deterministic) recorded by
python-can's own writers, read back by our readers / python-can's, decoded with our DBC; cantools
and :meth:`Protocol.parse` are the references the vectorized decoder is checked against. Damaged
files (truncated, corrupt, a garbage line) must give the metrics of the part before the damage
plus a one-line error with the position, and a non-zero exit from the CLI.
"""

from __future__ import annotations

import importlib.util
import json
import math
import random
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
import pytest

from dad_hil import cli
from dad_hil.config import Config
from dad_hil.errors import LogError
from dad_hil.logs.analysis import analyze_log, analyze_logs, read_chunks, reconstruct
from dad_hil.logs.decode import (
    CODE_ERROR_FRAME,
    CODE_FOREIGN,
    CODE_MALFORMED,
    VectorDecoder,
    decode_signals,
)
from dad_hil.logs.frames import frames_from_messages
from dad_hil.loop.run import run_rig
from dad_hil.results.metrics import METRIC_KEYS, MetricSpec, compute_metrics
from dad_hil.wire.protocol import (
    Command,
    DriveState,
    FaultCode,
    MessageKind,
    Protocol,
    ProtocolError,
)

HAVE_ASAMMDF = importlib.util.find_spec("asammdf") is not None
FORMATS = [
    ".blf",
    ".asc",
    ".log",
    ".csv",
    ".trc",
    pytest.param(
        ".mf4", marks=pytest.mark.skipif(not HAVE_ASAMMDF, reason="python-can's .mf4 support needs asammdf")
    ),
]
TEXT_FORMATS = [".asc", ".log", ".csv", ".trc"]
RUN_S = 2.0
GARBAGE = "garbage !!! this is not a CAN frame\n"


# --- helpers ------------------------------------------------------------------------------------


def assert_metrics_equal(got: dict[str, Any], want: dict[str, Any]) -> None:
    """Same keys and values (floats to pytest.approx's default rel 1e-6: sums may differ in the last bit)."""
    for key in METRIC_KEYS:
        g, w = got[key], want[key]
        if w is None or isinstance(w, bool):
            assert g == w, key
        else:
            assert g == pytest.approx(w), key


def record(cfg: Config, path: Path) -> tuple[Any, dict[str, Any]]:
    """A deterministic 2 s lockstep run over the embedded emulator, every frame recorded to ``path``."""
    result, report = run_rig(cfg, lockstep=True, duration=RUN_S, log=str(path))
    assert result.error is None and report["cycles"] == round(RUN_S / cfg.control.period_s)
    return result, report


def read_all(path: Path) -> list[can.Message]:
    """Every frame as python-can reads it (the reference reader)."""
    with can.LogReader(str(path)) as reader:
        return list(reader)


def write_all(path: Path, msgs: list[can.Message]) -> Path:
    """Write frames with python-can's writer for the suffix."""
    with can.Logger(str(path)) as writer:
        for m in msgs:
            writer.on_message_received(m)
    return path


def prefix_metrics(cfg: Config, series: dict[str, np.ndarray], n: int) -> dict[str, Any]:
    """The metrics of the first ``n`` cycles of a run (what a log cut after them must report)."""
    part = {k: np.asarray(v)[:n] for k, v in series.items()}
    return compute_metrics(part, MetricSpec.from_config(cfg, None, Protocol.from_config(cfg).current_lsb_a))


def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = cli.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.fixture(scope="module")
def cfg() -> Config:
    from dad_hil.config import load_config

    return load_config()


Recording = tuple[Path, Any, dict[str, Any]]


@pytest.fixture(scope="module")
def runs(cfg: Config, tmp_path_factory: pytest.TempPathFactory) -> Callable[[str], Recording]:
    """Recorded lockstep runs by log suffix, made once per module: (path, RunResult, run report)."""
    base = tmp_path_factory.mktemp("runs")
    cache: dict[str, Recording] = {}

    def get(suffix: str) -> Recording:
        if suffix not in cache:
            path = base / f"run{suffix}"
            result, report = record(cfg, path)
            cache[suffix] = (path, result, report)
        return cache[suffix]

    return get


@pytest.fixture(scope="module")
def blf_run(runs: Callable[[str], Recording]) -> Recording:
    """The recorded run in BLF, shared by the tests that damage or edit a log."""
    return runs(".blf")


# --- round trip ---------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", FORMATS)
def test_round_trip_run_log_analyze_gives_the_run_metrics(
    cfg: Config, runs: Callable[[str], Recording], suffix: str
) -> None:
    path, result, report = runs(suffix)
    a = analyze_log(path, cfg)
    assert a.ok and a.report["error"] is None
    assert_metrics_equal(a.report, report)
    assert a.report["allocation"] == report["allocation"]
    # Not only the metrics: the rebuilt series are the run's, value for value.
    for key in (
        "t",
        "r",
        "theta",
        "i1_cmd",
        "i2_cmd",
        "i1_meas",
        "i2_meas",
        "motor1_counts",
        "motor2_counts",
    ):
        np.testing.assert_array_equal(a.series[key], result.series[key], err_msg=key)
    cyc = a.report["cycle_stats"]
    assert cyc["recorded"] == report["cycles"] and cyc["skipped_cycles"] == 0
    assert cyc["missed_feedback"] == {"drive1": 0, "drive2": 0}
    assert a.report["log"]["malformed_frames"] == 0 and a.report["log"]["foreign_frames"] == 0
    assert a.report["timing"]["period_s"]["p50"] is not None


def test_cli_analyze_json_has_the_run_keys_and_writes_figures(
    cfg: Config, blf_run: Recording, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, _, report = blf_run
    rc, out, err = run_cli(
        ["analyze", str(path), "--json", "--out", str(tmp_path / "out")],
        capsys,
    )
    assert rc == 0, err
    got = json.loads(out)
    assert set(METRIC_KEYS) <= set(got)
    assert_metrics_equal(got, report)
    for name in ("run.position.png", "run.torques.png", "run.bus.png"):  # one --out: figures too
        assert (tmp_path / "out" / name).stat().st_size > 0
    # --json keeps stdout JSON: the one line of what was written goes to stderr, with the folder.
    assert f"dad-hil: wrote 6 files to {tmp_path / 'out'} (" in err
    saved = np.load(tmp_path / "out" / "run.npz")
    assert len(saved["t"]) == report["cycles"]
    assert {"theta", "i1_cmd", "state1", "sync_time_s", "tau_d"} <= set(saved.files)
    bus = np.load(tmp_path / "out" / "run-busload.npz")
    assert len(bus["t"]) == len(bus["nominal"]) > 0
    assert json.loads((tmp_path / "out" / "run.metrics.json").read_text())["iae"] == pytest.approx(
        report["iae"]
    )


def test_analyze_plot_is_a_deprecated_alias_that_says_so(
    blf_run: Recording, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, _, _ = blf_run
    rc, out, err = run_cli(["analyze", str(path), "--plot", str(tmp_path / "fig")], capsys)
    assert rc == 0, err
    assert "dad-hil: warning: --plot is deprecated; use --out DIR" in err
    assert sorted(p.name for p in (tmp_path / "fig").iterdir()) == [
        "run.bus.png",
        "run.position.png",
        "run.torques.png",
    ]
    assert out.splitlines()[-1].startswith(f"wrote 3 files to {tmp_path / 'fig'} (")


def test_realtime_run_with_whatever_it_skipped_analyzes_to_its_metrics(cfg: Config, tmp_path: Path) -> None:
    """A real-time run on this noisy machine may overrun, skip cycles or miss feedback: the log still
    rebuilds exactly what the loop recorded (no timing is asserted, only equality)."""
    path = tmp_path / "rt.blf"
    result, report = run_rig(cfg, lockstep=False, duration=1.0, log=str(path))
    if not result.stats.cycles:
        pytest.skip(f"the real-time run recorded no cycle on this machine ({result.error})")
    a = analyze_log(path, cfg)
    assert_metrics_equal(a.report, report)
    np.testing.assert_array_equal(a.series["t"], result.series["t"])
    np.testing.assert_array_equal(a.series["i1_cmd"], result.series["i1_cmd"])


# --- the decoder against cantools and the protocol ------------------------------------------------


def random_frames(proto: Protocol, n: int, seed: int) -> list[can.Message]:
    """Frames of our ids (mostly well-formed, some with a wrong DLC / flags / random bytes), foreign
    ids and error frames."""
    rnd = random.Random(seed)
    ours = [
        (kind, node)
        for kind in MessageKind
        for node in ((0,) if kind == MessageKind.SYNC else proto.node_ids)
    ]
    msgs = []
    for i in range(n):
        t = 1000.0 + i * 1e-4
        u = rnd.random()
        if u < 0.03:
            msgs.append(can.Message(timestamp=t, is_error_frame=True, arbitration_id=0))
            continue
        if u < 0.10:
            ext = rnd.random() < 0.5
            fid = rnd.randrange(1 << 29) if ext else rnd.choice([0x123, 0x7FF, 0x000, 0x183, 0x203])
            size = rnd.randrange(9)
            msgs.append(
                can.Message(timestamp=t, arbitration_id=fid, is_extended_id=ext, data=rnd.randbytes(size))
            )
            continue
        kind, node = rnd.choice(ours)
        fid = proto.frame_id(kind, node)
        dlc = proto.dlc(kind)
        w = rnd.random()
        if w < 0.05:
            msgs.append(can.Message(timestamp=t, arbitration_id=fid, data=rnd.randbytes(rnd.randrange(9))))
        elif w < 0.08:
            msgs.append(can.Message(timestamp=t, arbitration_id=fid, is_remote_frame=True, dlc=dlc))
        elif w < 0.10:
            msgs.append(
                can.Message(timestamp=t, arbitration_id=fid, is_extended_id=True, data=rnd.randbytes(dlc))
            )
        elif w < 0.40:
            msgs.append(can.Message(timestamp=t, arbitration_id=fid, data=rnd.randbytes(dlc)))
        else:
            msg = valid_frame(proto, kind, node, rnd)
            msg.timestamp = t
            msgs.append(msg)
    return msgs


def valid_frame(proto: Protocol, kind: MessageKind, node: int, rnd: random.Random) -> can.Message:
    """A frame with random in-range values (extremes included), built by the protocol's own builders."""
    if kind == MessageKind.SYNC:
        return proto.sync(rnd.randrange(256))
    if kind == MessageKind.COMMAND:
        return proto.command(node, rnd.choice(list(Command)))
    if kind == MessageKind.SETPOINT:
        lo, hi = proto.setpoint_range_a
        current = rnd.choice([lo, hi, 0.0, rnd.uniform(lo, hi)])
        return proto.setpoint(node, current, rnd.randrange(16))
    if kind == MessageKind.FEEDBACK:
        return proto.feedback(
            node,
            rnd.randrange(-(1 << 40), 1 << 40),  # any count: it wraps on the wire
            rnd.randrange(-(1 << 40), 1 << 40),
            rnd.choice([-32.768, 32.767, rnd.uniform(-32.7, 32.7)]),
            rnd.randrange(16),
            rnd.choice(list(DriveState)),
        )
    return proto.status(
        node, rnd.choice(list(DriveState)), rnd.choice(list(FaultCode)), rnd.randrange(1 << 20)
    )


def test_vectorized_decode_equals_cantools_and_protocol_on_the_same_frames(
    cfg: Config, blf_run: Recording
) -> None:
    proto = Protocol.from_config(cfg)
    db: Any = cantools.database.load_file(str(proto.dbc_path))
    msgs = random_frames(proto, 20_000, seed=7) + read_all(blf_run[0])
    decoder = VectorDecoder(proto)
    dc = decoder.decode(frames_from_messages(msgs))
    n_checked = 0
    for i, m in enumerate(msgs):
        code = int(dc.codes[i])
        try:
            parsed = proto.parse(m)
        except ProtocolError:
            assert code in (CODE_MALFORMED, CODE_ERROR_FRAME), (i, m)
            assert (code == CODE_ERROR_FRAME) == m.is_error_frame
            continue
        if parsed is None:
            assert code == CODE_FOREIGN, (i, m)
            continue
        assert code >= 3 and decoder.by_code[code].frame_id == m.arbitration_id
    # Every accepted frame decodes to exactly what cantools gives for it.
    for name, dm in dc.messages.items():
        values = dm.named_signals()
        for pos, row in enumerate(dm.rows.tolist()):
            want = db.decode_message(msgs[row].arbitration_id, bytes(msgs[row].data), decode_choices=False)
            for sig, v in want.items():
                assert values[sig][pos] == v, (name, sig, row)
            assert values["timestamp"][pos] == msgs[row].timestamp
            n_checked += 1
    assert n_checked > 18_000  # ~9,000 random + every frame of the run


def test_decode_signals_names_every_message(cfg: Config, blf_run: Recording) -> None:
    proto = Protocol.from_config(cfg)
    signals = decode_signals(VectorDecoder(proto), read_chunks(blf_run[0], 3000))  # several chunks
    assert set(signals["FEEDBACK_DRIVE1"]) == {
        "timestamp",
        "load_position",
        "motor_position",
        "current_measured",
        "cycle",
        "state",
    }
    assert len(signals["SYNC"]["counter"]) == blf_run[2]["cycles"]
    assert np.all(signals["FEEDBACK_DRIVE2"]["state"] == DriveState.ENABLED)


# --- reconstruction rules on a hand-made log -------------------------------------------------------


def test_reconstruction_follows_the_loop_unwraps_and_handles_skips_wraps_misses_and_shutdown(
    cfg: Config, tmp_path: Path
) -> None:
    """A synthetic real-time log built with the protocol's own builders: skipped cycles (one gap longer
    than the 256-cycle SYNC counter), a missing and a stale feedback, positions that wrap on the wire,
    start-up and shutdown frames, and a last SYNC the run never answered."""
    proto = Protocol.from_config(cfg)
    n1, n2 = proto.node_ids
    period = cfg.control.period_s
    t0 = 1_700_000_000.0
    cycles = [
        k for k in range(3, 720) if not 300 <= k < 310 and not 420 <= k < 700
    ]  # gaps: 10 and 280 cycles
    msgs: list[can.Message] = []

    def add(msg: can.Message, t: float) -> None:
        msg.timestamp = t
        msgs.append(msg)

    add(proto.command(n1, Command.ENABLE), t0 - 0.01)
    add(proto.command(n2, Command.ENABLE), t0 - 0.01)
    add(proto.setpoint(n1, 0.0, 0), t0 - 0.005)
    add(proto.status(n1, DriveState.ENABLED, FaultCode.NONE, 0), t0 - 0.004)
    load = {n1: 30_000, n2: -30_000}
    motor = {n1: 8_000_000, n2: -8_000_000}
    expected: list[dict[str, Any]] = []
    unwrap_load = {n: proto.load_unwrapper() for n in (n1, n2)}
    unwrap_motor = {n: proto.motor_unwrapper() for n in (n1, n2)}
    held: dict[str, Any] = {"u": [0, 0], "im": [0, 0], "motor": [0, 0], "load0": 0, "law_k": -1, "theta": 0}
    for k in cycles:
        ts = t0 + k * period
        add(proto.sync(k & 0xFF), ts)
        answered = []
        for j, n in enumerate((n1, n2)):
            load[n] += 4_321 * (1 if j == 0 else -1)
            motor[n] += 2_345_678 * (1 if j == 0 else -1)
            if k == 50 and j == 1:
                continue  # drive 2 misses this cycle
            if k == 60 and j == 0:  # a late answer to the previous cycle, then nothing: stale + missing
                add(proto.feedback(n, load[n], motor[n], 0.5, (k - 1) & 0xF, DriveState.ENABLED), ts + 2e-4)
                continue
            cur = ((k * 7 + j) % 200 - 100) * 0.01
            add(proto.feedback(n, load[n], motor[n], cur, k & 0xF, DriveState.ENABLED), ts + 1e-4 * (j + 1))
            answered.append((j, n, cur))
        if k == 719:
            break  # the last SYNC: the run stopped before answering it (then shut down below)
        sp = [((k * 13) % 4000 - 2000) * 1e-3, -((k * 17) % 3000) * 1e-3]
        for j, n in enumerate((n1, n2)):
            add(proto.setpoint(n, sp[j], k & 0xF), ts + 5e-4 + j * 1e-5)
        for j, n, cur in answered:
            held["motor"][j] = unwrap_motor[n].update(((motor[n] + (1 << 23)) % (1 << 24)) - (1 << 23))
            lc = unwrap_load[n].update(((load[n] + (1 << 15)) % (1 << 16)) - (1 << 15))
            if j == 0:
                held["load0"] = lc
            held["im"][j] = round(cur * 1000)
        if len(answered) == 2:
            held["law_k"], held["theta"] = k, held["load0"]
        held["u"] = [round(s * 1000) for s in sp]
        snapshot = {key: list(v) if isinstance(v, list) else v for key, v in held.items()}
        expected.append({"k": k, "ok": len(answered) == 2, **snapshot})
    # shutdown as the controller does it: zero setpoints (cycle 0), then DISABLE
    for n in (n1, n2):
        add(proto.setpoint(n, 0.0, 0), t0 + 720 * period)
    for n in (n1, n2):
        add(proto.command(n, Command.DISABLE), t0 + 720 * period)
    add(can.Message(arbitration_id=0x123, data=b"\x01\x02"), t0 + 0.0005)  # foreign, anywhere
    msgs.sort(key=lambda m: m.timestamp)
    path = write_all(tmp_path / "synthetic.log", msgs)

    rows = reconstruct(path, cfg).rows
    assert rows.k.tolist() == [e["k"] for e in expected]
    assert (rows.fb_mask == 3).tolist() == [e["ok"] for e in expected]
    assert rows.motor.tolist() == [e["motor"] for e in expected]  # Unwrapper semantics, 24-bit wraps
    assert rows.load0.tolist() == [e["load0"] for e in expected]  # 16-bit wraps
    assert rows.law_k.tolist() == [e["law_k"] for e in expected]
    assert rows.theta_counts.tolist() == [e["theta"] for e in expected]
    assert rows.setpoint_raw.tolist() == [e["u"] for e in expected]
    assert rows.measured_raw.tolist() == [e["im"] for e in expected]
    a = analyze_log(path, cfg)
    cyc = a.report["cycle_stats"]
    assert cyc["skipped_cycles"] == 10 + 280
    assert cyc["missed_feedback"] == {"drive1": 1, "drive2": 1}
    assert cyc["stale_feedback"] == 1
    assert cyc["unanswered_cycles_dropped"] == 1
    assert a.report["log"]["foreign_ids"] == {"0x123": 1}
    np.testing.assert_array_equal(a.series["t"], rows.k * period)
    assert a.report["timing"]["gaps"] == 2
    assert a.report["timing"]["period_s"]["p50"] == pytest.approx(period, abs=2e-6)  # µs timestamps
    # The period is between consecutive counters only; the longest interval includes the gaps.
    assert a.report["timing"]["period_s"]["max"] == pytest.approx(period, abs=2e-6)
    assert a.report["timing"]["sync_interval_max_s"] == pytest.approx(281 * period, abs=2e-6)
    assert a.report["timing"]["sync_interval_max_counter_steps"] == 281


def test_shutdown_setpoints_are_not_taken_for_an_unanswered_cycle_with_cycle_0(
    cfg: Config, tmp_path: Path
) -> None:
    """Safety stop in a cycle with k mod 16 = 0: the shutdown's zero setpoints (cycle 0) must not make
    that cycle look answered -- the run never recorded it."""
    proto = Protocol.from_config(cfg)
    n1, n2 = proto.node_ids
    msgs = []
    for k in range(17):
        msgs.append(proto.sync(k))
        for n in (n1, n2):
            msgs.append(proto.feedback(n, k, k, 0.0, k & 0xF, DriveState.ENABLED))
        if k < 16:
            msgs += [proto.setpoint(n1, 0.1, k & 0xF), proto.setpoint(n2, -0.1, k & 0xF)]
    msgs += [proto.setpoint(n1, 0.0, 0), proto.setpoint(n2, 0.0, 0)]
    msgs += [proto.command(n1, Command.DISABLE), proto.command(n2, Command.DISABLE)]
    for i, m in enumerate(msgs):
        m.timestamp = 100.0 + i * 1e-5
    rows = reconstruct(write_all(tmp_path / "stop.blf", msgs), cfg).rows
    assert rows.k.tolist() == list(range(16))


# --- damaged and foreign input ----------------------------------------------------------------------


def _check_partial(
    cfg: Config, path: Path, result: Any, position_text: str, capsys: pytest.CaptureFixture[str]
) -> int:
    """Analysis of a damaged log: error with position, metrics of the part before; CLI exit 1, one line."""
    a = analyze_log(path, cfg)
    assert a.error is not None and position_text in str(a.error)
    n = a.report["cycles"]
    assert 0 < n < len(result.series["t"])
    assert_metrics_equal(a.report, prefix_metrics(cfg, result.series, n))
    rc, out, err = run_cli(["analyze", str(path)], capsys)
    assert rc == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dad-hil: error: ") and position_text in lines[0]
    assert "iae" in out  # the metrics of the part before the damage are printed too
    return n


def test_truncated_blf_reports_the_part_before_and_the_byte_position(
    cfg: Config, blf_run: Recording, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, result, _ = blf_run
    data = path.read_bytes()
    cut = tmp_path / "cut.blf"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    _check_partial(cfg, cut, result, "byte ", capsys)


def test_corrupt_blf_is_read_past_the_damaged_container_and_strict_stops_there(
    cfg: Config, blf_run: Recording, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, result, _ = blf_run
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = bytes(64)  # zeros inside a compressed container
    bad = tmp_path / "corrupt.blf"
    bad.write_bytes(bytes(data))
    full = len(result.series["t"])
    strict = analyze_log(bad, cfg, strict=True)
    assert strict.error is not None and strict.error.unit == "byte"
    n = strict.report["cycles"]
    assert 0 < n < full
    assert_metrics_equal(strict.report, prefix_metrics(cfg, result.series, n))
    # Tolerant (the default): the damaged container is skipped and the read goes on at the next
    # object, so the cycles after it are analysed too; only the damaged container's are missing.
    a = analyze_log(bad, cfg)
    assert a.error is not None and a.error.position == strict.error.position
    assert n < a.report["cycles"] < full
    assert a.report["log"]["damage"]["read_ended_early"] is False
    assert a.report["cycle_stats"]["skipped_cycles"] > 0  # the gap the damage left
    rc, out, err = run_cli(["analyze", str(bad)], capsys)
    assert rc == 1 and "iae" in out
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "the metrics are of the readable part around the damage" in lines[0]


@pytest.mark.skipif(not HAVE_ASAMMDF, reason="python-can's .mf4 support needs asammdf")
@pytest.mark.parametrize("damage", ["truncated", "corrupt"])
def test_damaged_mf4_is_a_one_line_error_not_a_crash(
    cfg: Config, runs: Callable[[str], Recording], tmp_path: Path, damage: str
) -> None:
    """asammdf may read an MF4 whole before yielding a frame: then nothing precedes the damage and
    the error is the whole answer; otherwise the report holds the part before it."""
    data = bytearray(runs(".mf4")[0].read_bytes())
    if damage == "truncated":
        data = data[: len(data) // 2]
    else:
        mid = len(data) // 2
        data[mid : mid + 256] = bytes(256)
    bad = tmp_path / f"{damage}.mf4"
    bad.write_bytes(bytes(data))
    try:
        a = analyze_log(bad, cfg)
    except LogError as exc:
        assert str(exc) and "\n" not in str(exc)
    else:
        assert a.error is not None or a.report["cycles"] > 0


@pytest.mark.parametrize("suffix", TEXT_FORMATS)
def test_text_log_with_a_garbage_line_reports_the_line_and_reads_past_it(
    cfg: Config,
    runs: Callable[[str], Recording],
    tmp_path: Path,
    suffix: str,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The line is skipped and named, every frame on both sides is analysed (the metrics equal the
    whole run's); python-can's CSV reader raises on the line and cannot go on, so a CSV is analysed
    up to it. ``strict`` stops at the line for every format."""
    path, result, _ = runs(suffix)
    lines = path.read_text().splitlines(keepends=True)
    at = len(lines) // 2
    bad = tmp_path / f"garbage{suffix}"
    bad.write_text("".join([*lines[:at], GARBAGE, *lines[at:]]))
    full = len(result.series["t"])
    strict = analyze_log(bad, cfg, strict=True)
    assert strict.error is not None and f"line {at + 1}" in str(strict.error)
    assert 0 < strict.report["cycles"] < full
    assert_metrics_equal(strict.report, prefix_metrics(cfg, result.series, strict.report["cycles"]))
    if suffix == ".csv":
        assert analyze_log(bad, cfg).report["log"]["damage"]["read_ended_early"]
        _check_partial(cfg, bad, result, f"line {at + 1}", capsys)
        return
    a = analyze_log(bad, cfg)
    assert a.error is not None and f"line {at + 1}" in str(a.error)
    assert a.report["log"]["damage"]["damaged_units"] == 1
    assert a.report["cycles"] == full
    assert_metrics_equal(a.report, prefix_metrics(cfg, result.series, full))
    rc, out, err = run_cli(["analyze", str(bad)], capsys)
    assert rc == 1
    err_lines = err.strip().splitlines()
    assert len(err_lines) == 1 and f"line {at + 1}" in err_lines[0]
    assert "the metrics are of the readable part around the damage" in err_lines[0]
    assert "iae" in out


@pytest.mark.parametrize("suffix", TEXT_FORMATS)
def test_text_log_cut_inside_a_line_reports_truncation(
    cfg: Config,
    runs: Callable[[str], Recording],
    tmp_path: Path,
    suffix: str,
    capsys: pytest.CaptureFixture[str],
) -> None:
    path, result, _ = runs(suffix)
    text = path.read_text()
    lines = text.splitlines(keepends=True)
    at = len(lines) // 2
    cut_text = "".join(lines[:at]) + lines[at][: max(3, len(lines[at]) // 2)]
    cut = tmp_path / f"cut{suffix}"
    cut.write_text(cut_text)
    _check_partial(cfg, cut, result, f"line {at + 1}", capsys)


def test_unknown_ids_and_error_frames_are_counted_not_fatal(
    cfg: Config, blf_run: Recording, tmp_path: Path
) -> None:
    path, _, report = blf_run
    msgs = read_all(path)
    mixed = []
    for i, m in enumerate(msgs):
        mixed.append(m)
        if i % 10 == 0:
            mixed.append(can.Message(timestamp=m.timestamp, arbitration_id=0x123, data=b"\xaa\xbb"))
            mixed.append(
                can.Message(
                    timestamp=m.timestamp, arbitration_id=0x18FF0001, is_extended_id=True, data=bytes(8)
                )
            )
        if i % 100 == 0:
            mixed.append(can.Message(timestamp=m.timestamp, is_error_frame=True))
    out = write_all(tmp_path / "mixed.blf", mixed)
    a = analyze_log(out, cfg)
    assert_metrics_equal(a.report, report)
    n_extra = len(range(0, len(msgs), 10))
    log = a.report["log"]
    assert log["foreign_frames"] == 2 * n_extra
    assert log["foreign_ids"] == {"0x123": n_extra, "0x18FF0001": n_extra}
    assert log["error_frames"] == len(range(0, len(msgs), 100))


def test_a_log_that_does_not_match_the_dbc_is_refused(
    cfg: Config, blf_run: Recording, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, _, _ = blf_run
    proto = Protocol.from_config(cfg)
    fb = proto.frame_id(MessageKind.FEEDBACK, proto.node_ids[0])
    msgs = read_all(path)
    for m in msgs:
        if m.arbitration_id == fb:
            m.data = m.data[:4]
            m.dlc = 4
    wrong = write_all(tmp_path / "wrong.blf", msgs)
    with pytest.raises(
        LogError, match=r"does not match the CAN database.*FEEDBACK_DRIVE1 \(id 0x181\) has 4 bytes"
    ):
        analyze_log(wrong, cfg)
    rc, _, err = run_cli(["analyze", str(wrong)], capsys)
    assert rc == 1 and len(err.strip().splitlines()) == 1 and "does not match" in err


def test_a_log_without_sync_is_refused(cfg: Config, blf_run: Recording, tmp_path: Path) -> None:
    proto = Protocol.from_config(cfg)
    sync = proto.frame_id(MessageKind.SYNC)
    msgs = [m for m in read_all(blf_run[0]) if m.arbitration_id != sync]
    with pytest.raises(LogError, match=r"no SYNC frame \(id 0x080\)"):
        analyze_log(write_all(tmp_path / "nosync.log", msgs), cfg)


def test_missing_file_and_unknown_format_are_one_line_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc, _, err = run_cli(["analyze", str(tmp_path / "nope.blf")], capsys)
    assert rc == 1 and "no such log file" in err and len(err.strip().splitlines()) == 1
    odd = tmp_path / "x.xyz"
    odd.write_text("hello\n")
    rc, _, err = run_cli(["analyze", str(odd)], capsys)
    assert rc == 1 and "x.xyz" in err and len(err.strip().splitlines()) == 1


# --- several logs ------------------------------------------------------------------------------------


def test_several_logs_in_parallel_equal_one_by_one(
    cfg: Config,
    blf_run: Recording,
    runs: Callable[[str], Recording],
    capsys: pytest.CaptureFixture[str],
) -> None:
    paths = [blf_run[0], runs(".log")[0], runs(".asc")[0]]
    seen: list[float] = []
    parallel = analyze_logs(paths, cfg, jobs=2, progress=seen.append)
    serial = analyze_logs(paths, cfg, jobs=1)
    assert [r["log"]["path"] for r in parallel] == [str(p) for p in paths]
    for p, s in zip(parallel, serial, strict=True):
        assert_metrics_equal(p, s)
    assert seen and seen[-1] == pytest.approx(1.0)
    rc, out, err = run_cli(["analyze", *map(str, paths), "--jobs", "2", "--json"], capsys)
    assert rc == 0, err
    got = json.loads(out)
    assert isinstance(got, list) and len(got) == 3
    assert_metrics_equal(got[0], blf_run[2])


def test_progress_estimate_is_sane(blf_run: Recording) -> None:
    from dad_hil.logs.analysis import estimate_frames

    n = len(read_all(blf_run[0]))
    assert math.isclose(estimate_frames(blf_run[0]), n, rel_tol=0.01)


def test_progress_bar_only_on_a_terminal(
    cfg: Config, blf_run: Recording, monkeypatch: pytest.MonkeyPatch
) -> None:
    import io
    import sys

    from dad_hil.logs.analysis import stderr_progress

    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    tty = Terminal()
    monkeypatch.setattr(sys, "stderr", tty)
    bar = stderr_progress("analyze")
    assert bar is not None
    analyze_log(blf_run[0], cfg, progress=bar)
    assert "100.0%" in tty.getvalue()
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    assert stderr_progress("analyze") is None
