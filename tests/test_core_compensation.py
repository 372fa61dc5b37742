"""Compensation (Eq. 6, 10-12): signs checked against docs/model.md's worked example and numpy."""

import math

import numpy as np
import pytest

from firmware_py.compensation import ConventionalCompensation, ModulatedCompensation
from firmware_py.controller import Controller
from firmware_py.params import ControllerParams, RobotParams

P = RobotParams()
MT = P.m_body_kg + 2 * P.m_wheel_kg


def b_matrix():
    r, d = P.r_wheel_m, P.d_track_m
    return np.array([[1 / r, 1 / r], [-1, -1], [d / (2 * r), -d / (2 * r)]])


def b_tilde():
    r, d = P.r_wheel_m, P.d_track_m
    return np.array([[1 / r, 1 / r, 0], [-1, -1, 1], [d / (2 * r), -d / (2 * r), 0]])


def settle(comp, d, n=2000):
    for _ in range(n):
        comp.update(*d)
    return comp


def test_ramp_worked_check_gives_eq3():
    # GIVEN the steady ramp disturbance of docs/model.md: d1 = -Mt g sin(10 deg), d2 = d3 = 0
    d1 = -MT * P.g_mps2 * math.sin(math.radians(10.0))
    assert d1 == pytest.approx(-37.48, abs=0.01)
    # WHEN the modulated compensation has settled (theta_ref is rate limited)
    c = settle(ModulatedCompensation(P, 0.6, 1.0, 0.002), (d1, 0.0, 0.0))
    # THEN each wheel gets +2.38 N m and theta_ref is Eq. 3's 10.59 deg
    assert c.tau_r == pytest.approx(2.38, abs=0.005)
    assert c.tau_l == pytest.approx(2.38, abs=0.005)
    assert math.degrees(c.theta_ref) == pytest.approx(10.590, abs=0.005)
    assert math.degrees(c.theta_ref) == pytest.approx(math.degrees(P.theta_eq_rad(math.radians(10))), abs=1e-6)
    assert c.clamp_count == 0


@pytest.mark.parametrize("d", [(12.0, -3.0, 0.7), (-5.0, 1.5, -2.0), (0.0, 0.0, 1.0)])
def test_modulated_input_cancels_the_estimate(d):
    # B~ u_c = -D^ with u_c = [tau_R, tau_L, mB g l sin(theta_ref)]
    c = settle(ModulatedCompensation(P, 1.2, 100.0, 0.002), d, n=10)
    u = np.array([c.tau_r, c.tau_l, P.m_body_kg * P.g_mps2 * P.l_com_m * math.sin(c.theta_ref)])
    np.testing.assert_allclose(b_tilde() @ u, -np.array(d), atol=1e-9)


@pytest.mark.parametrize("d", [(12.0, -3.0, 0.7), (-37.48, 0.0, 0.0), (0.0, 2.0, 0.0)])
def test_conventional_is_minus_pseudoinverse(d):
    c = ConventionalCompensation(P)
    c.update(*d)
    expect = -np.linalg.pinv(b_matrix()) @ np.array(d)
    np.testing.assert_allclose([c.tau_r, c.tau_l], expect, atol=1e-9)


def test_conventional_leaves_unmatched_residual():
    # Eq. 7: D - B B+ D^ != 0 for the ramp disturbance, which is unmatched
    d = np.array([-37.48, 0.0, 0.0])
    c = ConventionalCompensation(P)
    c.update(*d)
    residual = d + b_matrix() @ np.array([c.tau_r, c.tau_l])
    assert np.linalg.norm(residual) > 0.5
    # while the modulated one cancels it exactly (B~ square and invertible)
    assert abs(np.linalg.det(b_tilde())) > 1e-6


def test_asin_argument_clamped_and_counted():
    c = ModulatedCompensation(P, 0.5, 1000.0, 0.002)
    c.update(-1000.0, 0.0, 0.0)  # demands asin of > 1
    assert c.clamp_count == 1
    assert c.theta_ref_target == pytest.approx(0.5)
    c.update(1000.0, 0.0, 0.0)
    assert c.clamp_count == 2
    assert c.theta_ref_target == pytest.approx(-0.5)


def test_theta_ref_rate_limited():
    c = ModulatedCompensation(P, 0.6, 1.0, 0.002)
    c.update(-37.48, 0.0, 0.0)
    assert c.theta_ref == pytest.approx(0.002)  # 1 rad/s * 2 ms
    for _ in range(49):
        c.update(-37.48, 0.0, 0.0)
    assert c.theta_ref == pytest.approx(0.1)


def test_pitch_row_low_pass_keeps_the_static_reference_and_slows_d2():
    # GIVEN the lean reference with the pitch row's d2^ low-passed at 1 s (docs/model.md 7.6)
    dt, tau = 0.002, 1.0
    f = ModulatedCompensation(P, 0.6, 1000.0, dt, pitch_row_tau_s=tau)
    e = ModulatedCompensation(P, 0.6, 1000.0, dt)  # Eq. 12 as the paper
    mbgl = P.m_body_kg * P.g_mps2 * P.l_com_m
    # WHEN a ramp's d1 arrives: the x row passes unfiltered, both give Eq. 3 at once
    f.update(-37.48, 0.0, 0.0)
    e.update(-37.48, 0.0, 0.0)
    assert f.theta_ref_target == e.theta_ref_target == pytest.approx(math.radians(10.59), abs=1e-4)
    assert (f.tau_r, f.tau_l) == (e.tau_r, e.tau_l)  # the wheel torques are not filtered
    # WHEN a step of d2^ = -2 N m (the pitch row's model error) holds for one time constant
    for _ in range(int(round(tau / dt))):
        f.update(0.0, -2.0, 0.0)
        e.update(0.0, -2.0, 0.0)
    # THEN the paper's reference took all of it at once, the filtered one 1 - 1/e of it
    assert math.sin(e.theta_ref_target) * mbgl == pytest.approx(2.0, rel=1e-9)
    assert math.sin(f.theta_ref_target) * mbgl == pytest.approx(2.0 * (1.0 - math.exp(-1.0)), rel=2e-3)
    # AND in the end the same static reference (the COM error's correction on a slope is kept)
    for _ in range(int(round(10 * tau / dt))):
        f.update(0.0, -2.0, 0.0)
    assert f.theta_ref_target == pytest.approx(e.theta_ref_target, rel=1e-4)
    f.reset()
    assert f.d2_slow == 0.0


def test_standing_the_pitch_row_passes_unfiltered_and_the_filter_follows():
    # GIVEN the filtered lean reference, a pitch-row step while the host commands zero speed
    f = ModulatedCompensation(P, 0.6, 1000.0, 0.002, pitch_row_tau_s=0.5)
    e = ModulatedCompensation(P, 0.6, 1000.0, 0.002)
    f.update(-10.0, -2.0, 0.0, standing=True)
    e.update(-10.0, -2.0, 0.0)
    # THEN it is Eq. 12 at once (a payload put on while standing: the lean follows it as the paper's)
    assert f.theta_ref_target == e.theta_ref_target
    # AND the filter's state is that value, so driving off goes on from it without a jump
    assert f.d2_slow == -2.0
    f.update(-10.0, -2.0, 0.0)
    assert f.theta_ref_target == pytest.approx(e.theta_ref_target, rel=1e-12)


def test_the_default_lean_reference_is_eq_12():
    # GIVEN the controller as shipped: the defaults are the paper's law (docs/model.md 7.6: the
    # low-passed pitch row and the 0.45 rad bound are an opt-in)
    params = ControllerParams()
    assert params.theta_ref_pitch_row_tau_s == 0.0 and params.theta_ref_limit_rad == 0.6
    comp = Controller(params, P).modulated
    mbgl = P.m_body_kg * P.g_mps2 * P.l_com_m
    # WHEN the estimate swings, driving and standing (the pitch row's d2^ as under model error)
    for i in range(500):
        d1, d2 = -37.48 + 5.0 * math.sin(0.05 * i), 3.0 * math.sin(0.3 * i)
        comp.update(d1, d2, 0.0, standing=i % 2 == 0)
        # THEN theta_ref's target is Eq. 12 at every tick, the pitch row unfiltered
        assert comp.theta_ref_target == pytest.approx(math.asin(-(P.r_wheel_m * d1 + d2) / mbgl), abs=1e-12), i
    assert comp.clamp_count == 0
