"""The CiA 402 stop line names each drive's shutdown outcome, in the native words, from the bus's
answer: the statusword of the TPDO1 that answered the disable-voltage SYNC (checked against the
emulated drives' true state), a drive that does not answer is not claimed disabled, and the
statusword's words (fault bit, still OPERATION ENABLED)."""

from __future__ import annotations

import pytest

from dad_hil import cli
from dad_hil.config import load_config, shipped_file
from dad_hil.loop.cia402 import _outcome
from dad_hil.loop.drives import ZEROED_AND_DISABLED
from dad_hil.loop.run import run_rig

CIA402_YAML = shipped_file("cia402.yaml")


def test_a_completed_cia402_run_says_both_drives_were_zeroed_and_disabled(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert cli.main(["run", "--config", str(CIA402_YAML), "--lockstep", "--duration", "0.2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "shutdown (completed): both drives zeroed and disabled (drive1, drive2)" in lines


def test_after_a_safety_stop_the_reported_outcome_is_what_the_drives_really_did() -> None:
    cfg = load_config(CIA402_YAML).with_changes(
        faults=[{"kind": "heartbeat-silent", "drive": "drive2", "start_cycle": 50, "duration_cycles": 5000}]
    )
    outcome = run_rig(cfg, lockstep=True, duration=1.0)
    assert outcome.result.stop_reason == "safety stop"
    assert outcome.report["loop"]["shutdown"] == {
        "drive1": ZEROED_AND_DISABLED,
        "drive2": ZEROED_AND_DISABLED,
    }
    for d in ("drive1", "drive2"):  # the emulated drives' own state (truth, not the master's view)
        assert outcome.report["emulator"][d]["state"] == "SWITCH ON DISABLED"


def test_drives_that_never_answer_are_not_claimed_disabled(channel: str) -> None:
    # Nobody on the bus: the start-up fails on its first SDO, the shutdown goes out by SDO, unanswered.
    outcome = run_rig(load_config(CIA402_YAML), interface="virtual", bus=channel, duration=0.1)
    assert outcome.result.stop_reason == "error"
    assert outcome.result.shutdown == {
        "drive1": "zero and DISABLE sent, no answer",
        "drive2": "zero and DISABLE sent, no answer",
    }


def test_the_statusword_words() -> None:
    assert _outcome(None, 0x0040) == ZEROED_AND_DISABLED  # SWITCH ON DISABLED
    assert _outcome(None, 0x0021) == ZEROED_AND_DISABLED  # READY TO SWITCH ON
    assert _outcome(None, 0x0008) == "in FAULT (output off)"
    assert _outcome(None, 0x0027) == "still OPERATION ENABLED after disable voltage (statusword 0x0027)"
    assert _outcome(None, None) == "zero and DISABLE sent, no answer"
    assert _outcome("CanOperationError: down", 0x0040) == "not reached: CanOperationError: down"
