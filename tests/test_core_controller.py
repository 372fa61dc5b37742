"""Controller signs, modes, saturation and anti-windup, bad input, parameter validation."""

import math

import pytest

from firmware_py.controller import Controller
from firmware_py.params import ControllerParams, ParamError, RobotParams
from firmware_py.pid import Pid


def ctrl(mode="pid", **kw):
    return Controller(ControllerParams(mode=mode, **kw))


def test_leaning_forward_drives_wheels_forward():
    # theta > 0 (top forward): positive torque moves the wheels under the body (docs/model.md:
    # x'' = +0.787 u, theta'' = -4.24 u)
    c = ctrl()
    c.step(0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert c.torque_r_nm > 0 and c.torque_l_nm > 0
    assert c.torque_r_nm == pytest.approx(c.torque_l_nm)


def test_pitch_rate_damps():
    c = ctrl()
    c.step(0.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert c.torque_r_nm > 0


def test_velocity_excess_gives_forward_torque_non_minimum_phase():
    # the velocity loop has the state-feedback sign (LQR u = -K x with K[1] < 0)
    c = ctrl(velocity_cutoff_hz=200.0)
    c.step(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    dphi = 1.0 / 0.127 * 0.002  # wheels advance 1 m/s for one period
    c.step(0.0, 0.0, 0.0, dphi, dphi, 0.0, 0.0)
    assert c.v_est_mps > 0.5
    assert c.torque_r_nm > 0


def test_positive_yaw_rate_reference_turns_left():
    # psi CCW: T_R > T_L gives psi'' > 0 (B row 3 = d/(2r) (T_R - T_L))
    c = ctrl()
    c.step(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5)
    assert c.torque_r_nm > c.torque_l_nm


def test_saturation_and_clamping_anti_windup():
    c = ctrl(torque_limit_nm=1.0)
    for _ in range(500):
        c.step(0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert c.saturated
    assert c.torque_r_nm == pytest.approx(1.0)
    # the wheels do not turn, so v stays 0; the velocity error is 0, but the pitch loop pushes
    # into saturation: a pitch integrator would be held
    c2 = ctrl(torque_limit_nm=1.0, ki_pitch_nm_per_rads=50.0)
    for _ in range(500):
        c2.step(0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert c2.pid_pitch.integral == 0.0  # held from the first saturated step on
    # an error that pulls out of saturation integrates again
    c2.step(-0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert c2.pid_pitch.integral == pytest.approx(-50.0 * 0.01 * 0.002)


def test_pid_integrator_clamped():
    p = Pid(1.0, 10.0, 0.0, 0.01, 2.0, 10.0)
    for _ in range(1000):
        p.update(1.0)
    assert p.integral == 2.0
    assert p.out == pytest.approx(3.0)


@pytest.mark.parametrize("bad_index", range(7))
def test_non_finite_input_gives_zero_torque(bad_index):
    c = ctrl("ndob-pitchref")
    args = [0.05, 0.0, 0.0, 0.0, 0.0, 0.5, 0.0]
    c.step(*args)
    assert c.torque_r_nm != 0.0
    args[bad_index] = float("nan") if bad_index % 2 else float("inf")
    c.step(*args)
    assert c.input_fault
    assert c.torque_r_nm == 0.0 and c.torque_l_nm == 0.0


def test_tip_over_latches_zero_torque():
    c = ctrl()
    c.step(1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert c.tipped and c.torque_r_nm == 0.0
    c.step(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert c.torque_r_nm == 0.0
    c.reset()
    c.step(0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert c.torque_r_nm > 0.0


def test_modes_share_the_nominal_pid():
    cs = {m: ctrl(m) for m in ("pid", "ndob", "ndob-pitchref")}
    for c in cs.values():
        c.step(0.05, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0)
    # the same nominal torque in every mode: the commands differ only by the compensation
    # torque and, in ndob-pitchref, by the pitch loop's response to theta_ref
    kp = ControllerParams().kp_pitch_nm_per_rad
    nominal = {m: c.torque_r_nm - c.comp_r_nm + 0.5 * kp * c.theta_ref_rad for m, c in cs.items()}
    assert len({round(v, 12) for v in nominal.values()}) == 1, nominal
    assert cs["pid"].comp_r_nm == 0.0 and cs["ndob"].comp_r_nm != 0.0


def test_set_mode_switches_and_validates():
    c = ctrl("pid")
    c.set_mode("ndob")
    assert c.mode == "ndob"
    with pytest.raises(ParamError, match="mode"):
        c.set_mode("lqr")


@pytest.mark.parametrize(
    "field,value",
    [
        ("kp_pitch_nm_per_rad", -1.0),
        ("rate_hz", 0.0),
        ("torque_limit_nm", float("nan")),
        ("velocity_cutoff_hz", 300.0),
        ("observer_bandwidth_radps", 400.0),
        ("theta_ref_limit_rad", 2.0),
    ],
)
def test_bad_parameter_names_the_field(field, value):
    with pytest.raises(ParamError, match=f"ControllerParams.{field}"):
        ControllerParams(**{field: value})


def test_bad_mode_and_robot_param():
    with pytest.raises(ParamError, match="ControllerParams.mode"):
        ControllerParams(mode="lqr")
    with pytest.raises(ParamError, match="RobotParams.r_wheel_m"):
        RobotParams(r_wheel_m=-0.1)


def test_theta_eq_reference_numbers():
    p = RobotParams()
    assert math.degrees(p.theta_eq_rad(math.radians(10))) == pytest.approx(10.590, abs=5e-4)
    # a real equilibrium exists up to about 70.9 deg
    p.theta_eq_rad(math.radians(70.8))
    with pytest.raises(ValueError):
        p.theta_eq_rad(math.radians(71.0))


def test_lqr_design_reproduces_model_md_and_the_defaults():
    from firmware_py.design import lqr, pid_gains

    K, poles = lqr((10, 1, 100, 1), 1.0)
    assert K == pytest.approx([-3.1623, -5.7851, -37.194, -5.3512], abs=2e-3)
    g = pid_gains(lqr((3, 30, 300, 1), 1.0)[0])
    d = ControllerParams()
    for k, v in g.items():
        assert getattr(d, k) == pytest.approx(v, abs=1e-3), k
