"""The CiA 406 load encoder with the native drive profile (``profile: native`` +
``load_encoder.profile: cia406``): the law's load angle from the encoder's TPDO1 (0x6004) on the
native SYNC, in place of drive 1's FEEDBACK load field.

Real python-can virtual buses, the encoder a real canopen LocalNode inside the native emulator,
real log files read back with the exported DBC in cantools. No mocks; nothing is timed.
"""

from __future__ import annotations

import json
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from dad_hil import cli
from dad_hil.config import Config, load_config, shipped_file
from dad_hil.logs.analysis import analyze_log
from dad_hil.logs.controller_check import check_controller
from dad_hil.loop.run import run_rig
from dad_hil.sim.offline import simulate
from dad_hil.wire.busload import frame_time_s, schedule_load_from_config
from dad_hil.wire.dbc_export import dbc_text

DEFAULT_YAML = shipped_file("default.yaml")
ENC = 16
WITH_ENCODER = {"load_encoder.profile": "cia406", "load_encoder.node_id": ENC}
SET = ["--set", "load_encoder.profile=cia406", "--set", f"load_encoder.node_id={ENC}"]
SIGNALS = ("theta", "i1_cmd", "i2_cmd", "i1_meas", "i2_meas", "load_counts", "motor1_counts", "motor2_counts")


@pytest.fixture(scope="module")
def enc_cfg() -> Config:
    return load_config(DEFAULT_YAML).with_changes(**WITH_ENCODER)


@pytest.mark.parametrize("allocation", ["dad-constant", "single"])
def test_lockstep_run_equals_simulate_bit_for_bit(enc_cfg: Config, allocation: str) -> None:
    cfg = enc_cfg.with_changes(**{"control.allocation": allocation})
    out = run_rig(cfg, lockstep=True, duration=2.0)
    assert out.result.error is None and out.result.stop_reason == "completed", out.result.error
    assert out.result.stats.cycles == 2000 and out.result.stats.stale_feedback == 0
    sim = simulate(cfg, duration_s=2.0).as_dict()
    for name in (*SIGNALS, "true_theta"):
        np.testing.assert_array_equal(out.result.series[name], sim[name], err_msg=name)
    assert np.any(out.result.series["i1_cmd"] != 0.0)  # the law drove the motors
    assert np.any(out.result.series["load_counts"] < 0)  # the load swung below the encoder's zero
