"""``dad-hil identify`` against a separate ``dad-hil emulate`` process on vcan0, as against hardware.

The emulator process simulates a rig that differs from the default (backlash 0.6°, Coulomb
friction ×2, mass 0.4 kg, hanging); ``identify --bus vcan0 --lockstep --tests backlash`` sees it
only through the kernel's CAN stack. The estimate is checked against the emulator's true value
(the config it simulates): within one load-encoder count, as the in-process test over a virtual
bus (tests/test_identify.py) asks. At 500 Hz, not the other VM tests' 100 Hz: the backlash
experiment's servo finds no encoder edge with the motor at 200 Hz or slower (seen on the host),
and 6500 cycles of 2 ms are a few minutes in the VM.

Waits are bounded (hang guards), never timing assertions.
"""

from __future__ import annotations

import signal
from pathlib import Path

import pytest
from rig_processes import CHANNEL, PROCESS_WAIT_S, frame_watcher, rig_session, write_rig_config

from dad_hil.wire.protocol import Protocol

pytestmark = pytest.mark.socketcan

TEST_RIG = {
    "control.period_s": 0.002,
    "rig.pendulum.configuration": "hanging",
    "rig.pendulum.initial_angle_rad": 0.0,
    "rig.pendulum.mass_kg": 0.4,
    "rig.gear.backlash_deg": 0.6,
    "rig.motor.coulomb_friction_nm": 0.6e-3,
    # Twice the default's speed: half the rig time (as the in-process separate-emulator test).
    "identify.backlash_speed_rad_s": 0.04,
}


def test_identify_backlash_against_an_emulator_process_on_vcan0(tmp_path: Path) -> None:
    cfg_path = tmp_path / "rig.yaml"
    cfg = write_rig_config(cfg_path, **TEST_RIG)
    proto = Protocol.from_config(cfg)
    out = tmp_path / "out"
    args = ["identify", "--bus", CHANNEL, "--lockstep", "--json", "--config", str(cfg_path)]
    args += ["--tests", "backlash", "--out", str(out)]
    with frame_watcher() as watcher, rig_session(cfg_path, tmp_path, watcher, proto, args) as (emu, ctl):
        # After the experiments, the fits, the CSVs and the figure: minutes in the VM without numba.
        assert ctl.wait(timeout=3 * PROCESS_WAIT_S) == 0, ctl.describe()
        assert emu.running, f"the emulator must outlive the controller\n{emu.describe()}"
        assert emu.stop(signal.SIGTERM) == 0, emu.describe()
        report = ctl.json()
    assert "Traceback" not in ctl.stderr(), ctl.describe()
    est = report["estimates"]["backlash"]
    one_count_deg = 360.0 / cfg.rig.sensors.load_encoder_cpr
    for key in ("mesh1_backlash_deg", "mesh2_backlash_deg", "backlash_deg"):
        got = est[key]["value"]
        assert abs(got - cfg.rig.gear.backlash_deg) <= max(0.05 * cfg.rig.gear.backlash_deg, one_count_deg), (
            key,
            got,
        )
    print(
        f"identify over vcan0: backlash {est['backlash_deg']['value']:.4f} deg (true {cfg.rig.gear.backlash_deg})"
    )
    assert (out / "identify.json").is_file() and (out / "identify.backlash.png").is_file()
