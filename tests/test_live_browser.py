"""The live view in a real headless browser: Debian's chromium, driven by selenium through
chromium-driver (both installed by .ci/run). A ``dad-hil run --lockstep --live 0`` in a process
of its own; the page loads, draws five uPlot charts, its data points grow between two reads,
closing the browser mid-run does not disturb the run, and the run's results equal those of the
same run without ``--live`` (lockstep: deterministic)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from dad_hil.commands._shared import json_safe
from dad_hil.config import Config
from dad_hil.loop.run import run_rig

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver") or (
    "/usr/bin/chromedriver" if Path("/usr/bin/chromedriver").exists() else None
)
pytestmark = pytest.mark.skipif(
    CHROMIUM is None or CHROMEDRIVER is None,
    reason="needs Debian's chromium and chromium-driver (apt-get install chromium chromium-driver; .ci/run does)",
)
SCRIPT = Path(sys.executable).with_name("dad-hil")
DURATION_S = 12.0
"""Loop seconds of the run: lockstep runs about as fast as real time here, long enough for the
browser to load the page and see it grow while the run goes on."""
CHROMIUM_ARGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",
)


def _browser(profile: Path) -> Any:
    """A headless chromium under selenium, with a fresh profile."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = str(CHROMIUM)
    for arg in (*CHROMIUM_ARGS, f"--user-data-dir={profile}"):
        opts.add_argument(arg)
    return webdriver.Chrome(service=Service(executable_path=str(CHROMEDRIVER)), options=opts)


def _wait(what: str, predicate: Any, timeout_s: float = 60.0) -> Any:
    """Poll ``predicate`` until it returns something true (its value), or fail naming ``what``."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    pytest.fail(f"timed out waiting for {what}")


def _start_run(tmp_path: Path) -> tuple[subprocess.Popen[str], list[str]]:
    """``dad-hil run --lockstep --live 0 --json`` in its own process; its stderr lines as they come."""
    proc = subprocess.Popen(
        [str(SCRIPT), "run", "--lockstep", "--duration", str(DURATION_S), "--live", "0", "--json"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    lines: list[str] = []
    assert proc.stderr is not None
    threading.Thread(target=lambda: lines.extend(proc.stderr or []), daemon=True).start()
    return proc, lines


def _results(report: dict[str, Any]) -> dict[str, Any]:
    """The run's results: the metrics, measured and in plant truth (not the loop's timing)."""
    return {k: v for k, v in report.items() if k not in ("loop", "emulator")}


def test_the_live_page_loads_updates_and_closing_it_leaves_the_run_alone(
    tmp_path: Path, default_cfg: Config
) -> None:
    browser = _browser(tmp_path / "profile")  # before the run: chromium's start is not the run's
    proc, err = _start_run(tmp_path)
    try:
        url = _wait(
            "the live view's address",
            lambda: next((ln.split()[-1] for ln in err if "live view on" in ln), None),
        )
        browser.get(url)
        assert browser.title == "dad-hil run: live view"
        assert browser.execute_script("return document.querySelectorAll('.uplot').length") == 5
        first = _wait("the first points", lambda: browser.execute_script("return window.dadHilLive.points"))
        second = _wait(
            "more points",
            lambda: (n := browser.execute_script("return window.dadHilLive.points")) > first and n,
        )
        assert second > first
        state = browser.execute_script("return document.querySelector('#drives tbody').innerText")
        assert "drive1" in state and "ENABLED" in state
        assert proc.poll() is None, "the run ended before the page was closed: the test proves nothing"
    finally:
        browser.quit()  # the page goes away in the middle of the run
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    live = json.loads(out)
    assert live["loop"]["stop_reason"] == "completed"
    # The same run without --live, as --json prints it (the results, not the loop's timing).
    plain = json.loads(json.dumps(json_safe(run_rig(default_cfg, lockstep=True, duration=DURATION_S).report)))
    assert _results(live) == _results(plain)
    assert live["loop"]["cycles"] == plain["loop"]["cycles"] == round(DURATION_S * 1000)
