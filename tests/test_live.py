"""The live view without a browser: the loop's feed never blocks, the stream carries the run
(decimated, lateness as the maximum of each group, skipped slots left out), a run with the live
view records what one without it records (native and CiA 402, lockstep), and a bad ``--live``
is one line. The page in a real browser: tests/test_live_browser.py."""

from __future__ import annotations

import io
import json
import socket
import urllib.request
from typing import Any

import numpy as np
import pytest

from dad_hil import cli
from dad_hil.config import Config
from dad_hil.liveview import LiveFeed, LiveServer
from dad_hil.liveview.feed import QUEUE_CHUNKS
from dad_hil.loop.controller import LoopStats
from dad_hil.loop.run import run_rig
from dad_hil.loop.status import Observers, ProgressLines
from dad_hil.series import LATENESS_S, LOOP_SIGNALS, THETA, T


def _record(n: int) -> np.ndarray:
    rec = np.zeros((len(LOOP_SIGNALS), n))
    rec[T] = np.arange(n) * 1e-3
    rec[THETA] = np.arange(n) * 1e-4
    rec[LATENESS_S] = 1e-5
    return rec


def _events(url: str, count: int) -> list[dict[str, Any]]:
    """The first ``count`` messages of the server's stream."""
    out: list[dict[str, Any]] = []
    with urllib.request.urlopen(url + "events", timeout=10) as stream:
        for raw in stream:
            line = raw.decode().strip()
            if line.startswith("data: "):
                out.append(json.loads(line.removeprefix("data: ")))
                if len(out) == count:
                    break
    return out


def test_a_full_queue_drops_and_counts_and_never_blocks() -> None:
    feed = LiveFeed()  # nobody drains it
    rec, stats = _record(QUEUE_CHUNKS + 10), LoopStats(missed_feedback={"drive1": 0, "drive2": 0})
    for k in range(QUEUE_CHUNKS + 10):
        feed.update(rec, k, stats)
    assert feed.chunks.qsize() == QUEUE_CHUNKS
    assert feed.dropped == 10


def test_the_stream_is_decimated_keeps_late_cycles_and_leaves_out_skipped_slots() -> None:
    feed, rec = LiveFeed(), _record(12)
    rec[LATENESS_S, 5] = 3e-3  # one late cycle inside a group of four
    rec[:, 8] = np.nan  # a skipped slot: no cycle ran there
    stats = LoopStats(skipped_cycles=1, missed_feedback={"drive1": 2, "drive2": 0})
    with LiveServer(feed, ["drive1", "drive2"], period_s=1e-3, port=0) as server:
        feed.update(rec, 11, stats)
        feed.close()
        server.finish("completed", {"drive1": "zeroed and disabled", "drive2": "zeroed and disabled"}, "x")
        data, end, stop = _events(server.url, 3)
    assert data["type"] == "data" and end["type"] == "end" and stop["type"] == "stop"
    # 11 cycles ran (slot 8 skipped), every 4th of them drawn; lateness the max of its group of 4.
    assert data["series"]["t"] == [0.0, 0.004, 0.009]
    assert data["series"]["lateness_s"] == [1e-5, 3e-3, 1e-5]
    assert data["skipped"] == 1 and data["missed"] == {"drive1": 2, "drive2": 0}
    assert data["states"]["drive1"] == "ENABLED, missed feedback 2"
    assert stop["states"] == {"drive1": "zeroed and disabled", "drive2": "zeroed and disabled"}


def test_the_page_and_the_vendored_plot_library_are_served() -> None:
    with LiveServer(LiveFeed(), ["drive1", "drive2"], period_s=1e-3, port=0) as server:
        page = urllib.request.urlopen(server.url, timeout=10).read().decode()
        lib = urllib.request.urlopen(server.url + "uPlot.iife.min.js", timeout=10).read().decode()
        licence = urllib.request.urlopen(server.url + "uPlot.LICENSE", timeout=10).read().decode()
        with pytest.raises(urllib.error.HTTPError):
            urllib.request.urlopen(server.url + "nosuch", timeout=10)
    assert 'src="uPlot.iife.min.js"' in page and 'src="live.js"' in page
    assert lib.startswith("/*! https://github.com/leeoniya/uPlot")
    assert "MIT License" in licence


def _metrics(report: dict[str, Any]) -> dict[str, Any]:
    """The run's results: the metrics, measured and in plant truth (not the loop's timing)."""
    return {k: v for k, v in report.items() if k not in ("loop", "emulator")}


@pytest.mark.parametrize("profile", ["native", "cia402"])
def test_a_lockstep_run_with_the_live_view_records_what_one_without_it_records(
    profile: str, default_cfg: Config, cia402_cfg: Config
) -> None:
    cfg = cia402_cfg if profile == "cia402" else default_cfg
    plain = run_rig(cfg, lockstep=True, duration=0.4)
    feed = LiveFeed(interval_s=0.0)  # a chunk after every cycle: the most the loop can be disturbed
    with LiveServer(feed, [d.name for d in cfg.drives], cfg.control.period_s, port=0) as server:
        live = run_rig(cfg, lockstep=True, duration=0.4, status=Observers(feed, ProgressLines(io.StringIO())))
        server.finish(live.result.stop_reason, live.result.shutdown, "shutdown line")
    assert _metrics(live.report) == _metrics(plain.report)
    assert live.result.stats.cycles == plain.result.stats.cycles == 400
    for name in ("theta", "error", "i1_cmd", "i2_cmd", "i1_meas", "i2_meas"):
        assert np.array_equal(live.result.series[name], plain.result.series[name]), name
    # Every chunk offered is accounted for: one per cycle (the last one too: no tail), the end;
    # then the stop.
    assert server.hub.seq + feed.dropped == 400 + 1 + 1


def test_a_port_that_is_taken_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert cli.main(["run", "--lockstep", "--duration", "0.1", "--live", str(port)]) == cli.EXIT_ERROR
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"dad-hil: error: --live {port}: cannot listen on 127.0.0.1:{port}: ")


def test_a_bad_port_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        cli.main(["run", "--live", "70000"])
    assert info.value.code == cli.EXIT_USAGE
    assert "expected a TCP port 0..65535, got '70000'" in capsys.readouterr().err
