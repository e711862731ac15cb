"""``replay --loop`` ends only by a signal, and says so in its exit status (128 + the signal).

A looping replay used to return 0 on Ctrl-C, as if it had finished. This runs the real command
in a child process on a python-can ``virtual`` bus (the replay is its only user), lets it loop,
and sends SIGINT or SIGTERM. Nothing here asserts a time: the pause only lets the replay start.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import can
import pytest


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_looping_replay_stopped_by_a_signal_exits_with_128_plus_it(
    tmp_path: Path, sig: signal.Signals
) -> None:
    log = tmp_path / "frames.log"
    with can.Logger(str(log)) as writer:
        for k in range(200):
            writer.on_message_received(can.Message(timestamp=k * 1e-3, arbitration_id=0x80, data=[k % 256]))
    bus = f"replay-{uuid.uuid4().hex[:8]}-x"
    argv = ["replay", str(log), "--interface", "virtual", "--bus", bus, "--loop", "--json"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "dad_hil", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(4.0)  # start-up (imports) and a few passes; a signal during start-up also ends it
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert "Traceback" not in err, err
    assert proc.returncode == 128 + sig, (proc.returncode, err)
