"""The proposed controller under model error (docs/model.md 7.6, docs/campaign.md "Model error"):
a robot whose true wheel radius is smaller and whose COM is higher than the controller's model
balanced on flat ground, with the lean reference of Eq. 12 as the paper states it (the default)
and with the opt-in for model error (the pitch row low-passed 0.5 s, |theta_ref| <= 0.45 rad)."""

from dataclasses import replace

import numpy as np
import pytest

from firmware_py.params import ControllerParams
from sim_bus.plant import PlantParams
from sim_bus.scenarios import PayloadEvent, build
from tools import inprocess

pytestmark = pytest.mark.slow


def _worst_case_robot():
    """frontier.toml's case 616 (seed 2026): wheel radius -18 %, COM +7.8 %, body mass -15 %, pitch
    inertia -9.8 % against the model, 2.74 kg put on 0.32 m above the axle."""
    pp = PlantParams()
    plant = replace(
        pp,
        r_wheel_m=pp.r_wheel_m * 0.82,
        l_com_m=pp.l_com_m * 1.078,
        m_body_kg=pp.m_body_kg * 0.85,
        i2_kgm2=pp.i2_kgm2 * 0.902,
    )
    sc = replace(
        build("ramp-climb", slope_deg=14.0, speed_mps=1.5),
        duration_s=6.0,  # the ramp begins at 10.5 m: flat ground all along
        payload_events=(PayloadEvent(0.0, 2.74, forward_m=-0.03, height_m=0.32),),
    )
    return sc, plant


#: the opt-in of docs/model.md 7.6 (the defaults are the paper's law: 0 s, 0.6 rad)
ROBUST_LEAN = ControllerParams(theta_ref_pitch_row_tau_s=0.5, theta_ref_limit_rad=0.45)


def _pitch_swing_deg(params: ControllerParams) -> tuple[bool, float]:
    sc, plant = _worst_case_robot()
    rec = inprocess.run(sc, "ndob-pitchref", params=params, plant_params=plant)
    t, th = rec["t_s"], rec["theta_rad"]
    late = t > 3.0
    return rec.fell, float(np.degrees(th[late].std())) if late.any() else float("inf")


def test_the_papers_lean_reference_oscillates_with_a_small_wheel_and_a_high_com():
    # the defaults: Eq. 12 as the paper states it
    assert ControllerParams().theta_ref_pitch_row_tau_s == 0.0
    fell, swing = _pitch_swing_deg(ControllerParams())
    # the growing oscillation of docs/campaign.md "Model error" (+-40 deg by 5 s, a fall at 10.9 s)
    assert fell or swing > 10.0, swing


def test_the_opt_in_low_passed_pitch_row_holds_the_same_robot_steady():
    fell, swing = _pitch_swing_deg(ROBUST_LEAN)
    assert not fell and swing < 2.0, swing
