"""The real-time loop: lockstep over the bus equals the offline simulator; safety against a scripted
fake drive; a real-time smoke run whose log reads back. All on real python-can virtual buses."""

from __future__ import annotations

import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
import pytest

from dad_hil.config import Config
from dad_hil.errors import SafetyStop
from dad_hil.loop.controller import Controller, loop_link
from dad_hil.loop.run import run_rig
from dad_hil.results.metrics import MetricSpec, truth_metrics
from dad_hil.sim.offline import SIGNALS, simulate
from dad_hil.wire.protocol import Protocol

# --- the central integration test -----------------------------------------------------------


@pytest.mark.parametrize("allocation", ["dad-constant", "single"])
def test_lockstep_over_the_bus_equals_the_offline_simulator(default_cfg: Config, allocation: str) -> None:
    seconds = 3.0
    result, report = run_rig(default_cfg, lockstep=True, duration=seconds, allocation=allocation)
    assert result.error is None, result.error
    assert result.stop_reason == "completed"
    offline = simulate(default_cfg, allocation=allocation, duration_s=seconds)
    lsb = Protocol.from_config(default_cfg).current_lsb_a
    n = round(seconds / default_cfg.control.period_s)
    assert len(result.series["t"]) == n
    # Point by point, within the protocol's quantisation (counts are integers, currents LSBs).
    for name in ("load_counts", "motor1_counts", "motor2_counts"):
        np.testing.assert_array_equal(result.series[name], offline[name], err_msg=name)
    for name in ("i1_cmd", "i2_cmd", "i1_meas", "i2_meas"):
        np.testing.assert_allclose(result.series[name], offline[name], atol=lsb / 2, rtol=0, err_msg=name)
    np.testing.assert_allclose(result.series["theta"], offline["theta"], atol=1e-12)
    np.testing.assert_allclose(result.series["r"], offline["r"], atol=1e-12)
    assert report["loop"]["missed_feedback"] == {"drive1": 0, "drive2": 0}
    assert report["loop"]["error_frames"] == 0
    # The plant truth the emulator recorded is the simulator's, sample for sample (same instants:
    # the state at each latch; the period figures over the period after it), and so are its metrics.
    for name in (n for n in SIGNALS if n.startswith("true_")):
        np.testing.assert_allclose(result.series[name], offline[name], rtol=0, atol=1e-12, err_msg=name)
    spec = MetricSpec.from_config(default_cfg, allocation, lsb)
    want = truth_metrics(offline.as_dict(), spec)
    assert report["truth"]["available"] is True and "missing_cycles" not in report["truth"]
    for key in ("rms_error_steady_rad", "settling_time_5pct_s", "gap_open_time_s", "iae"):
        assert report["truth"][key] == pytest.approx(want[key], rel=1e-9, abs=1e-12), key


# --- a scripted fake drive pair (encoded with cantools, independent of our encoder) ----------


class FakeDrives:
    """Answers like two drives on a virtual bus; the test scripts when it misbehaves."""

    def __init__(self, cfg: Config, channel: str) -> None:
        self.db = cantools.database.load_file(str(Protocol.from_config(cfg).dbc_path))
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.seen: list[can.Message] = []
        self.syncs = 0
        self.silent_after: dict[int, int] = {}  # node -> stop answering SYNC after this many
        self.fault_at: tuple[int, int, str] | None = None  # (sync count, node, fault name)
        self.error_frames_every = 0
        self.error_frames_sent = 0
        self.state = {1: "DISABLED", 2: "DISABLED"}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> FakeDrives:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)
        self.bus.shutdown()

    def _send(self, name: str, data: dict[str, Any]) -> None:
        m = self.db.get_message_by_name(name)
        self.bus.send(can.Message(arbitration_id=m.frame_id, data=m.encode(data), is_extended_id=False))

    def _status(self, node: int, fault: str = "NONE") -> None:
        self._send(f"STATUS_DRIVE{node}", {"state": self.state[node], "fault_code": fault, "rx_errors": 0})

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is None:
                continue
            self.seen.append(msg)
            m = self.db.get_message_by_frame_id(msg.arbitration_id)
            sig = m.decode(msg.data, decode_choices=False)
            if m.name.startswith("DRIVE_COMMAND_DRIVE"):
                node = int(m.name[-1])
                if sig["command"] == 1:
                    self.state[node] = "ENABLED"
                elif sig["command"] == 2:
                    self.state[node] = "DISABLED"
                self._status(node)
            elif m.name == "SYNC":
                self.syncs += 1
                if self.fault_at and self.syncs == self.fault_at[0]:
                    node = self.fault_at[1]
                    self.state[node] = "FAULT"
                    self._status(node, self.fault_at[2])
                if self.error_frames_every and self.syncs % self.error_frames_every == 0:
                    self.bus.send(
                        can.Message(arbitration_id=0x20000004, is_error_frame=True, dlc=8, data=bytes(8))
                    )
                    self.error_frames_sent += 1
                for node in (1, 2):
                    if self.syncs > self.silent_after.get(node, 10**9):
                        continue
                    self._send(
                        f"FEEDBACK_DRIVE{node}",
                        {
                            "load_position": 0,
                            "motor_position": 0,
                            "current_measured": 0.0,
                            "cycle": sig["counter"] % 16,
                            "state": self.state[node],
                        },
                    )

    def decoded(self) -> list[tuple[str, dict[str, Any]]]:
        out = []
        for msg in self.seen:
            m = self.db.get_message_by_frame_id(msg.arbitration_id)
            out.append((m.name, m.decode(msg.data, decode_choices=False)))
        return out


@pytest.fixture
def slow_cfg(cfg_with: Callable[..., Config]) -> Config:
    """A 100 Hz loop: generous deadlines for a fake drive written in plain Python."""
    return cfg_with(
        **{
            "control.period_s": 0.01,
            "control.velocity_filter_hz": 10.0,
            "firmware.watchdog_s": 0.1,
            "realtime.gc_freeze": False,
        }
    )


def _controller(cfg: Config, channel: str) -> tuple[Controller, can.BusABC]:
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    return Controller(cfg, loop_link(bus, cfg, name="test bus", peer_in_process=True)), bus


def test_stale_feedback_zeroes_both_setpoints_within_one_cycle_and_disables(
    slow_cfg: Config, channel: str
) -> None:
    with FakeDrives(slow_cfg, channel) as fake:
        fake.silent_after = {2: 20}
        ctl, bus = _controller(slow_cfg, channel)
        try:
            result = ctl.run(5.0)
        finally:
            bus.shutdown()
    assert isinstance(result.error, SafetyStop)
    limit = slow_cfg.realtime.stale_feedback_cycles
    assert "drive2 (node 2)" in str(result.error) and f"for {limit} cycles" in str(result.error)
    frames = fake.decoded()
    syncs = [i for i, (n, _) in enumerate(frames) if n == "SYNC"]
    last_sync = syncs[-1]
    # The limit-th silent cycle is the last SYNC; right after it come zero setpoints, then DISABLE.
    assert len(syncs) == 20 + limit
    after = frames[last_sync + 1 :]
    setpoints = [(n, s) for n, s in after if n.startswith("SETPOINT")]
    assert {n for n, _ in setpoints} == {"SETPOINT_DRIVE1", "SETPOINT_DRIVE2"}
    assert all(s["current_setpoint"] == 0.0 for _, s in setpoints)
    disables = [n for n, s in after if n.startswith("DRIVE_COMMAND") and s["command"] == 2]
    assert sorted(disables) == ["DRIVE_COMMAND_DRIVE1", "DRIVE_COMMAND_DRIVE2"]
    assert fake.state == {1: "DISABLED", 2: "DISABLED"}


def test_drive_fault_stops_safely_naming_drive_and_fault(slow_cfg: Config, channel: str) -> None:
    with FakeDrives(slow_cfg, channel) as fake:
        fake.fault_at = (15, 2, "OVERCURRENT")
        ctl, bus = _controller(slow_cfg, channel)
        try:
            result = ctl.run(5.0)
        finally:
            bus.shutdown()
    assert isinstance(result.error, SafetyStop)
    assert "drive2 (node 2) reported fault OVERCURRENT" in str(result.error)
    names = [n for n, _ in fake.decoded()]
    assert names.count("SYNC") <= 16
    assert fake.state[1] == "DISABLED"


def test_error_frames_are_counted_never_decoded(slow_cfg: Config, channel: str) -> None:
    with FakeDrives(slow_cfg, channel) as fake:
        fake.error_frames_every = 5
        ctl, bus = _controller(slow_cfg, channel)
        try:
            result = ctl.run(0.5)
        finally:
            bus.shutdown()
    assert result.error is None, result.error
    assert result.stats.cycles > 0
    assert fake.error_frames_sent > 0
    # every error frame the drive side sent was counted, none was taken for data
    assert result.stats.error_frames == fake.error_frames_sent
    assert result.stats.malformed_frames == 0
    assert result.stats.foreign_frames == 0


def test_missing_drive_at_startup_is_named(slow_cfg: Config, channel: str) -> None:
    ctl, bus = _controller(slow_cfg.with_changes(**{"realtime.startup_timeout_s": 0.3}), channel)
    try:
        result = ctl.run(1.0)
    finally:
        bus.shutdown()
    assert isinstance(result.error, SafetyStop)
    assert "drive1 (node 1), drive2 (node 2)" in str(result.error)


# --- real time against the embedded emulator -------------------------------------------------


def test_realtime_smoke_run_and_its_log_reads_back(default_cfg: Config, tmp_path: Path) -> None:
    log = tmp_path / "run.blf"
    result, report = run_rig(default_cfg, duration=5.0, log=str(log))
    assert result.error is None, result.error
    assert result.stop_reason == "completed"
    cycles = report["cycles"]
    # every 1 ms slot either ran or was skipped as an overrun (a busy machine may skip some)
    assert cycles + report["loop"]["skipped_cycles"] == 5000
    assert cycles > 2500
    tim = report["loop"]["timing"]
    assert (tim["scheduled_cycles"], tim["executed_cycles"]) == (5000, cycles)
    assert tim["skipped_slots"] == report["loop"]["skipped_cycles"]
    assert (tim["warning"] is not None) == tim["broke_control"]  # either may be, on a busy machine
    # The plant truth came from the emulator, at the latch that gave each cycle's load counts.
    assert report["truth"]["available"] is True
    # D-AD keeps the load in mesh after start-up; the last cycle's truth ends when the drives are
    # disabled, not with the rig coasting free after the run.
    assert report["truth"]["last_gap_open_s"] < 1.0
    cpr = default_cfg.rig.sensors.load_encoder_cpr
    fresh = result.series["feedback_ok"] == 1.0  # a missed feedback holds the previous counts
    np.testing.assert_array_equal(
        np.floor(result.series["true_theta"][fresh] * cpr / (2 * np.pi)), result.series["load_counts"][fresh]
    )
    proto = Protocol.from_config(default_cfg)
    db = proto.database
    kinds: dict[str, int] = {}
    for msg in can.LogReader(str(log)):
        m = db.get_message_by_frame_id(msg.arbitration_id)
        m.decode(msg.data)  # every recorded frame decodes with cantools and our DBC
        kinds[m.name] = kinds.get(m.name, 0) + 1
    assert kinds["SYNC"] == cycles
    assert kinds["FEEDBACK_DRIVE1"] >= cycles - report["loop"]["missed_feedback"]["drive1"]
    assert kinds["SETPOINT_DRIVE2"] >= cycles
    assert kinds["STATUS_DRIVE1"] >= 1


# --- the command line ----------------------------------------------------------------------


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "dad_hil", *args], capture_output=True, text=True, timeout=120
    )


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (("run", "--duration", "-1"), "--duration"),
        (("run", "--duration", "abc"), "--duration"),
        (("run", "--allocation", "triple"), "--allocation"),
        (("run", "--bus", "nosuchcan0", "--duration", "1"), "nosuchcan0"),
        (("run", "--interface", "no-such-interface", "--bus", "x", "--duration", "1"), "no-such-interface"),
        (("run", "--config", "/nonexistent.yaml"), "no such config file"),
        (("simulate", "--duration", "0"), "--duration"),
        (("frobnicate",), "invalid choice"),
    ],
)
def test_bad_cli_input_is_one_line_and_nonzero(args: tuple[str, ...], fragment: str) -> None:
    res = _cli(*args)
    assert res.returncode != 0
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert fragment in lines[0]
    assert "Traceback" not in res.stderr


def test_bus_load_that_cannot_fit_is_refused(tmp_path: Path, default_cfg: Config) -> None:
    import yaml

    from dad_hil.config import default_config_path

    raw = yaml.safe_load(default_config_path().read_text())
    raw["bus"] = {"bitrate": 500000}
    path = tmp_path / "slow-bus.yaml"
    path.write_text(yaml.safe_dump(raw))
    res = _cli("run", "--config", str(path), "--duration", "1")
    assert res.returncode != 0
    assert "500 kbit/s" in res.stderr and "%" in res.stderr


@pytest.mark.parametrize("suffix", [".blf", ".log", ".asc"])
def test_log_of_a_run_killed_with_sigkill_reads_back(tmp_path: Path, suffix: str) -> None:
    """The recorder flushes as it goes: a controller killed mid-run leaves a readable log."""
    import signal
    import time

    log = tmp_path / f"killed{suffix}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "dad_hil", "run", "--duration", "120", "--log", str(log)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        # Wait (bounded: a hang guard, not a timing assertion) until a good part is on disk.
        for _ in range(1200):
            if log.exists() and log.stat().st_size > 50_000:
                break
            assert proc.poll() is None, "the run ended before it could be killed"
            time.sleep(0.05)
        else:
            pytest.fail("the log never grew")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    frames = list(can.LogReader(str(log)))
    assert len(frames) > 100
    db = Protocol.from_config(load_default()).database
    names = {db.get_message_by_frame_id(m.arbitration_id).name for m in frames}
    assert {"SYNC", "FEEDBACK_DRIVE1", "SETPOINT_DRIVE2"} <= names


def load_default() -> Config:
    from dad_hil.config import load_config

    return load_config()
