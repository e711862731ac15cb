"""D-AD without a load encoder (odrive, ``load_encoder.profile: none``): the known-flank estimate, in plant truth.

With no load encoder the only angles are the motors'. Under D-AD's preload motor 1 always pushes on
its positive flank and motor 2 on its negative one, so each motor sits at θ_m/N = θ_L ± α + τ/k: the
fused estimator's flank model gives the load angle from the motor encoders alone, with their zero
as the load's (``C_NO_LOAD_ENC``: no load-encoder edges to calibrate on, since the "load count" is
motor 1's own). Before, the estimator calibrated the motors on motor 1's own edges and the load sat
half a gap α off in truth (8.7 mrad on the default rig) while the encoders reported ~1 mrad.

Checked in plant truth (the offline simulator's ``true_theta``; the simulator equals a lockstep run
over the bus, tests/test_odrive_loop.py) across gaps from 0.3° to 2°: the steady-state error no
longer grows with the gap. The single drive has no preload to hold a flank, so it keeps α (the
README says so).
"""

from __future__ import annotations

import pytest

from dad_hil.config import Config, load_config, shipped_file
from dad_hil.control import law
from dad_hil.sim.studies import simulate_run

GAPS_DEG = (0.3, 1.0, 2.0)


@pytest.fixture(scope="module")
def no_encoder() -> Config:
    return load_config(shipped_file("odrive.yaml")).with_changes(**{"load_encoder.profile": "none"})


@pytest.mark.parametrize("gap_deg", GAPS_DEG)
@pytest.mark.parametrize("allocation", ["dad-constant", "dad-fading"])
def test_dad_without_a_load_encoder_holds_the_load_well_inside_the_half_gap_in_truth(
    no_encoder: Config, gap_deg: float, allocation: str
) -> None:
    cfg = no_encoder.with_changes(**{"rig.gear.backlash_deg": gap_deg})
    alpha = cfg.rig.gear.half_gap_rad
    truth = simulate_run(cfg, allocation, 10.0).metrics["truth"]
    # Measured 0.59-0.75 mrad rms, 0.83-0.91 mrad max for every gap here (α = 2.6 to 17.5 mrad).
    assert truth["rms_error_steady_rad"] < 1.0e-3, truth["rms_error_steady_rad"]
    assert truth["max_abs_error_steady_rad"] < 1.5e-3
    assert truth["max_abs_error_steady_rad"] < 0.6 * alpha  # less than the half gap even at 0.3°


def test_the_single_drive_without_a_load_encoder_still_sits_half_a_gap_off(no_encoder: Config) -> None:
    """No preload, no known flank: the estimate is motor 1 through the gear and the load lies
    α behind it -- the limitation the README states for single drives without a load encoder."""
    alpha = no_encoder.rig.gear.half_gap_rad
    truth = simulate_run(no_encoder, "single", 10.0).metrics["truth"]
    assert truth["rms_error_steady_rad"] > 0.8 * alpha


def test_the_flag_is_set_only_where_the_load_angle_is_motor_1s() -> None:
    odrive = load_config(shipped_file("odrive.yaml"))
    assert odrive.load_encoder.present and not odrive.load_from_motor
    assert law.make_controller_params(odrive, 0.0)[law.C_NO_LOAD_ENC] == 0.0
    none = odrive.with_changes(**{"load_encoder.profile": "none"})
    assert none.load_from_motor and law.make_controller_params(none, 0.0)[law.C_NO_LOAD_ENC] == 1.0
    native = load_config()
    assert not native.load_from_motor and law.make_controller_params(native, 0.001)[law.C_NO_LOAD_ENC] == 0.0
