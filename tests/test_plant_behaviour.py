"""Signs, frames and the non-ideal parts of the plant (motor, friction, payload, terrain)."""

from __future__ import annotations

import math

import pytest

from sim_bus.plant import Payload, Plant, PlantParams, composite_body, dynamics_terms
from sim_bus.terrain import Terrain

IDEAL = PlantParams(friction_enabled=False, motor_lag_s=0.0)


def _applied(plant, tr, tl, dt=1e-7):
    plant.command_torque(tr, tl)
    plant.advance(dt)
    return plant.xdd_mps2, plant.thetadd_rps2, plant.psidd_rps2


# -- signs and frames ---------------------------------------------------------------------------
def test_equal_positive_torques_drive_forward_and_pitch_back():
    plant = Plant(IDEAL)
    xdd, thdd, psdd = _applied(plant, 1.0, 1.0)
    assert xdd > 0.5 and thdd < -2.0 and psdd == 0.0


def test_right_torque_larger_turns_ccw():
    plant = Plant(IDEAL)
    _, _, psdd = _applied(plant, 1.0, -1.0)
    # psi'' = (d/2r)(T_R - T_L)/m33 at upright (docs/model.md)
    assert psdd == pytest.approx((0.47 / (2 * 0.127)) * 2.0 / 0.57695, rel=1e-4)
    for _ in range(50):
        plant.advance(0.002)
    assert plant.yaw_rate_rps > 0 and plant.psi_rad > 0
    assert plant.wheel_rate_rel_r_rps > 0 > plant.wheel_rate_rel_l_rps  # right wheel forward


def test_ground_track_follows_heading():
    plant = Plant(IDEAL)
    plant.reset(v_mps=1.0, theta_rad=0.0, psi_rad=math.pi / 2)  # heading along +Y (left of uphill)
    plant.advance(0.01)
    assert plant.y_m == pytest.approx(0.01, rel=1e-2)
    assert abs(plant.s_m) < 1e-6
    assert plant.x_m == pytest.approx(plant.y_m, rel=1e-9)


def test_wheel_relative_angles_integrate_the_formula():
    """phi_rel' = (x' +/- (d/2) psi')/r - ths', integrated independently (trapezoid) from the
    truth trajectory, against the plant's own encoder truth, over a manoeuvre with pitch, yaw and a
    slope change under the wheels."""
    terrain = Terrain.from_segments([(0.0, 0.0), (0.3, 8.0)], transition_m=0.3)
    plant = Plant(PlantParams(), terrain)
    plant.reset(v_mps=1.0, theta_rad=0.05)
    p = plant.params
    hd, r = p.d_track_m / 2, p.r_wheel_m
    phi_r = phi_l = 0.0
    prev = None
    dt = 0.0005
    for k in range(1600):
        # a bang-bang-ish torque pattern keeps pitch, speed and yaw moving
        plant.command_torque(2.0 * math.sin(7 * plant.t_s) + 0.4, 1.5 * math.cos(5 * plant.t_s))
        ths = plant.theta_rad + terrain.slope_rad(plant.s_m)
        cur = ((plant.v_mps + hd * plant.yaw_rate_rps) / r, (plant.v_mps - hd * plant.yaw_rate_rps) / r, ths)
        if prev is not None:
            phi_r += 0.5 * (prev[0] + cur[0]) * dt
            phi_l += 0.5 * (prev[1] + cur[1]) * dt
        prev = cur
        if k == 0:
            ths0 = ths
        plant.advance(dt)
    ths = plant.theta_rad + terrain.slope_rad(plant.s_m)
    cur = ((plant.v_mps + hd * plant.yaw_rate_rps) / r, (plant.v_mps - hd * plant.yaw_rate_rps) / r, ths)
    phi_r += 0.5 * (prev[0] + cur[0]) * dt - (ths - ths0)
    phi_l += 0.5 * (prev[1] + cur[1]) * dt - (ths - ths0)
    assert plant.s_m > 0.5  # crossed the slope change
    assert abs(plant.phi_rel_r_rad - plant.phi_rel_l_rad) > 0.1  # turned
    assert plant.phi_rel_r_rad == pytest.approx(phi_r, abs=1e-4)
    assert plant.phi_rel_l_rad == pytest.approx(phi_l, abs=1e-4)
    # rates: same formula at the final state
    a, da = terrain.slope_and_gradient(plant.s_m)
    ths_d = plant.theta_rate_rps + da * plant.v_mps * math.cos(plant.psi_rad)
    assert plant.wheel_rate_rel_r_rps == pytest.approx(cur[0] - ths_d, abs=1e-12)
    assert plant.wheel_rate_rel_l_rps == pytest.approx(cur[1] - ths_d, abs=1e-12)


def test_uphill_zero_torque_rolls_back_at_upright():
    plant = Plant(IDEAL, Terrain.from_segments([(0.0, 10.0)]))
    plant.reset(theta_rad=0.0)
    assert plant.xdd_mps2 < -0.5
    plant.reset(theta_rad=0.0, psi_rad=math.pi)  # heading downhill: rolls forward
    assert plant.xdd_mps2 > 0.1


def test_equilibrium_reset_is_balanced_with_holding_torque():
    plant = Plant(IDEAL, Terrain.from_segments([(0.0, 10.0)]))
    plant.reset()
    assert math.degrees(plant.theta_rad) == pytest.approx(10.590, abs=5e-4)
    p = plant.params
    u = p.r_wheel_m * (p.m_body_kg + 2 * p.m_wheel_kg) * p.g_mps2 * math.sin(math.radians(10.0))
    xdd, thdd, _ = _applied(plant, u / 2, u / 2)
    assert abs(xdd) < 1e-9 and abs(thdd) < 1e-9


def test_equilibrium_across_the_slope_balances_x_and_theta():
    """Heading at 60 deg to the fall line: the generalized Eq. 3 still zeroes x'' and theta''."""
    plant = Plant(IDEAL, Terrain.from_segments([(0.0, 15.0)]))
    psi = math.radians(60.0)
    plant.reset(psi_rad=psi)
    p = plant.params
    u = p.r_wheel_m * (p.m_body_kg + 2 * p.m_wheel_kg) * p.g_mps2 * math.sin(math.radians(15.0)) * math.cos(psi)
    xdd, thdd, _ = _applied(plant, u / 2, u / 2)
    assert abs(xdd) < 1e-9 and abs(thdd) < 1e-9


# -- motor ----------------------------------------------------------------------------------------
def test_motor_saturation():
    plant = Plant(PlantParams(motor_lag_s=0.0))
    plant.command_torque(100.0, -100.0)
    plant.advance(0.002)
    assert plant.tau_r_applied_nm == 12.0 and plant.tau_l_applied_nm == -12.0


def test_motor_first_order_lag_is_exact():
    plant = Plant(PlantParams(motor_lag_s=0.002))
    plant.command_torque(20.0, 3.0)  # right saturates at 12
    plant.advance(0.002)
    assert plant.tau_r_applied_nm == pytest.approx(12.0 * (1 - math.exp(-1.0)), rel=1e-12)
    assert plant.tau_l_applied_nm == pytest.approx(3.0 * (1 - math.exp(-1.0)), rel=1e-12)
    plant.advance(0.0013)  # odd period: 3 substeps of 0.433 ms, still exact
    assert plant.tau_l_applied_nm == pytest.approx(3.0 * (1 - math.exp(-1.65)), rel=1e-12)
    plant.command_torque(0.0, 0.0)
    plant.advance(0.004)
    assert plant.tau_l_applied_nm == pytest.approx(3.0 * (1 - math.exp(-1.65)) * math.exp(-2.0), rel=1e-12)


def test_motor_lag_delays_the_response():
    """Over the first lag time constant T the lagged torque averages 1 - (1 - e^-1) = e^-1 of the
    command, so the speed gained (x'' ~ linear in u near upright) is e^-1 of the ideal one."""
    fast = Plant(PlantParams(friction_enabled=False, motor_lag_s=0.0))
    slow = Plant(PlantParams(friction_enabled=False, motor_lag_s=0.002))
    for pl in (fast, slow):
        pl.command_torque(2.0, 2.0)
        pl.advance(0.002)
    assert slow.v_mps / fast.v_mps == pytest.approx(math.exp(-1.0), rel=2e-3)


# -- friction and payload -------------------------------------------------------------------------
def test_friction_opposes_motion():
    plant = Plant(PlantParams(motor_lag_s=0.0))
    plant.reset(v_mps=1.0, theta_rad=0.0)
    ideal = Plant(IDEAL)
    ideal.reset(v_mps=1.0, theta_rad=0.0)
    assert plant.xdd_mps2 < ideal.xdd_mps2 - 0.1  # rolling resistance ~ Crr g ~ 0.15 m/s^2
    plant.reset(v_mps=0.0, theta_rad=0.0, yaw_rate_rps=1.0)
    assert plant.psidd_rps2 < -0.1


def test_payload_forward_tilts_equilibrium_back():
    plant = Plant(IDEAL)
    plant.set_payload(Payload(5.0, forward_m=0.1, height_m=0.3))
    theta_eq = plant.equilibrium_theta_rad()
    assert theta_eq < -0.05
    # the composite COM is over the axle at that pitch: no gravity moment
    assert theta_eq == pytest.approx(-math.atan2(5.0 * 0.1, 17.6 * 0.15 + 5.0 * 0.3), rel=1e-12)
    plant.reset()
    assert abs(plant.thetadd_rps2) < 1e-12 and abs(plant.xdd_mps2) < 1e-12
    plant.set_payload(None)
    assert plant.equilibrium_theta_rad() == 0.0


def test_composite_body_parallel_axis():
    """Composite mass, COM and inertia from an explicit tensor sum (numpy)."""
    np = pytest.importorskip("numpy")
    p = PlantParams()
    pay = Payload(4.0, forward_m=0.12, lateral_m=0.07, height_m=0.25)
    cb = composite_body(p, pay)
    m = p.m_body_kg + pay.mass_kg
    rb = np.array([0.0, 0.0, p.l_com_m])
    rp = np.array([pay.forward_m, pay.lateral_m, pay.height_m])
    c = (p.m_body_kg * rb + pay.mass_kg * rp) / m
    tens = np.diag([p.i1_kgm2, p.i2_kgm2, p.i3_kgm2]).astype(float)
    for mass, rr in ((p.m_body_kg, rb - c), (pay.mass_kg, rp - c)):
        tens += mass * (rr @ rr * np.eye(3) - np.outer(rr, rr))
    beta = math.atan2(c[0], c[2])
    u_c = np.array([math.sin(beta), 0, math.cos(beta)])
    u_p = np.array([math.cos(beta), 0, -math.sin(beta)])
    assert cb["m_body_kg"] == pytest.approx(m)
    assert cb["com_l_m"] == pytest.approx(math.hypot(c[0], c[2]))
    assert cb["com_beta_rad"] == pytest.approx(beta)
    assert cb["com_y_m"] == pytest.approx(c[1])
    assert cb["i2_kgm2"] == pytest.approx(tens[1, 1])
    assert cb["i1_kgm2"] == pytest.approx(u_p @ tens @ u_p)
    assert cb["i3_kgm2"] == pytest.approx(u_c @ tens @ u_c)
    # pitch inertia about the axle equals the sum of the parts' (parallel-axis theorem)
    m_, _, _ = dynamics_terms(
        p, 0.0, 0.0, 0.0, 0, 0, 0, com_l_m=cb["com_l_m"], com_beta_rad=beta, m_body_kg=m, i2_kgm2=cb["i2_kgm2"]
    )
    about_axle = p.i2_kgm2 + p.m_body_kg * p.l_com_m**2 + pay.mass_kg * (pay.forward_m**2 + pay.height_m**2)
    assert m_[1][1] == pytest.approx(about_axle, rel=1e-12)


@pytest.mark.parametrize("lateral_m, sign", [(0.15, 1), (-0.15, -1), (0.0, 0)])
def test_lateral_payload_with_rolling_resistance_yaws_when_driving(lateral_m, sign):
    """Load on the left wheel -> more rolling resistance on the left -> drives forward, turns left."""
    p = PlantParams(axle_viscous_nms_per_rad=0.0, axle_coulomb_nm=0.0, motor_lag_s=0.0)
    plant = Plant(p)
    plant.set_payload(Payload(8.0, lateral_m=lateral_m, height_m=0.2))
    plant.reset(v_mps=1.0)
    if sign == 0:
        assert abs(plant.psidd_rps2) < 1e-12
    else:
        assert sign * plant.psidd_rps2 > 0.05
    # without rolling resistance no yaw at all
    plant2 = Plant(PlantParams(rolling_resistance=0.0, motor_lag_s=0.0))
    plant2.set_payload(Payload(8.0, lateral_m=lateral_m, height_m=0.2))
    plant2.reset(v_mps=1.0)
    assert abs(plant2.psidd_rps2) < 1e-12
    # driving backward reverses it
    plant.reset(v_mps=-1.0)
    assert sign * plant.psidd_rps2 <= (0 if sign == 0 else -0.05)


# -- terrain -----------------------------------------------------------------------------------------
def test_plant_sees_the_slope_at_the_right_s():
    terrain = Terrain.from_segments([(0.0, 0.0), (2.0, 10.0)], transition_m=0.4)
    plant = Plant(IDEAL, terrain)
    for s, deg in ((1.0, 0.0), (1.8, 0.0), (2.0, 5.0), (2.2, 10.0), (3.0, 10.0)):
        plant.reset(s_m=s, theta_rad=0.0)
        assert math.degrees(plant.alpha_rad) == pytest.approx(deg, abs=1e-9)
    # at rest upright on the flat part nothing moves; on the slope it rolls back
    plant.reset(s_m=1.0, theta_rad=0.0)
    assert plant.xdd_mps2 == 0.0
    plant.reset(s_m=3.0, theta_rad=0.0)
    assert plant.xdd_mps2 < -0.5
    # driving across: alpha tracks terrain.slope_rad(s) as s advances, and heading downhill
    # (psi = pi) makes s decrease
    plant.reset(s_m=1.5, v_mps=1.0, theta_rad=0.0)
    seen = []
    for _ in range(60):
        plant.advance(0.02)
        assert plant.alpha_rad == terrain.slope_rad(plant.s_m)
        seen.append(plant.alpha_rad)
    assert seen[0] == 0.0 and seen[-1] > 0.0
    plant.reset(s_m=2.5, v_mps=1.0, theta_rad=0.0, psi_rad=math.pi)
    plant.advance(0.1)
    assert plant.s_m < 2.5


# -- validation ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "field, value",
    [
        ("m_body_kg", 0.0),
        ("m_wheel_kg", -1.0),
        ("l_com_m", float("nan")),
        ("r_wheel_m", 0.0),
        ("d_track_m", -0.1),
        ("i2_kgm2", 0.0),
        ("j_wheel_kgm2", -0.01),
        ("g_mps2", 0.0),
        ("axle_coulomb_nm", -0.1),
        ("rolling_resistance", 1.5),
        ("coulomb_smoothing_radps", 0.0),
        ("motor_torque_limit_nm", 0.0),
        ("motor_lag_s", -0.001),
        ("physics_rate_hz", 0.0),
        ("friction_enabled", 1),
        ("m_body_kg", "17"),
        ("m_body_kg", True),
    ],
)
def test_params_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=rf"PlantParams\.{field}: must be"):
        PlantParams(**{field: value})


def test_payload_and_reset_validation():
    with pytest.raises(ValueError, match=r"Payload\.mass_kg"):
        Payload(-1.0)
    with pytest.raises(ValueError, match=r"Payload\.height_m"):
        Payload(1.0, height_m=float("inf"))
    plant = Plant()
    with pytest.raises(ValueError, match="dt_s"):
        plant.advance(0.0)
    with pytest.raises(ValueError, match="v_mps"):
        plant.reset(v_mps=float("nan"))


def test_command_must_be_finite_and_set_terrain_rebinds():
    plant = Plant(IDEAL)
    with pytest.raises(ValueError, match="command_torque"):
        plant.command_torque(float("nan"), 0.0)
    plant.reset(s_m=3.0, theta_rad=0.0)
    assert plant.xdd_mps2 == 0.0
    plant.set_terrain(Terrain.from_segments([(0.0, 0.0), (2.0, 10.0)]))
    assert plant.alpha_rad == math.radians(10.0) and plant.xdd_mps2 < -0.5


def test_sim_bus_does_not_import_the_controller():
    import pathlib
    import subprocess
    import sys

    code = (
        "import sys, sim_bus.plant, sim_bus.terrain, sim_bus.sensors; "
        "sys.exit(any(m == 'firmware_py' or m.startswith('firmware_py.') for m in sys.modules))"
    )
    root = pathlib.Path(__file__).resolve().parents[1]
    assert subprocess.run([sys.executable, "-c", code], cwd=root).returncode == 0
