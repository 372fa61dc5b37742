"""Both NDOB forms converge to a constant disturbance on the nominal model's own trajectories.

The trajectory is integrated here from docs/model.md's equations with numpy (RK4, fine step), with a
known D and a persistently exciting torque, and fed to the observers at the control rate.
"""

import math

import numpy as np
import pytest

from firmware_py.model import NominalModel
from firmware_py.observer import AuxNdob, FilteredNdob
from firmware_py.params import RobotParams

P = RobotParams()


def accel(q, qd, tau, D):
    mB, mw, l, d, r = P.m_body_kg, P.m_wheel_kg, P.l_com_m, P.d_track_m, P.r_wheel_m
    I1, I2, I3, K, J, g = P.i1_kgm2, P.i2_kgm2, P.i3_kgm2, P.k_wheel_kgm2, P.j_wheel_kgm2, P.g_mps2
    th = q[1]
    s, c = math.sin(th), math.cos(th)
    Dd = I3 - I1 - mB * l * l
    M = np.array(
        [
            [mB + 2 * mw + 2 * J / r**2, mB * l * c, 0],
            [mB * l * c, mB * l * l + I2, 0],
            [0, 0, I3 + 2 * K + d * d / 2 * (mw + J / r**2) - Dd * s * s],
        ]
    )
    xd, thd, psid = qd
    cv = np.array(
        [-mB * l * s * (thd**2 + psid**2), Dd * s * c * psid**2, mB * l * s * xd * psid - 2 * Dd * s * c * thd * psid]
    )
    G = np.array([0.0, -mB * g * l * s, 0.0])
    B = np.array([[1 / r, 1 / r], [-1, -1], [d / (2 * r), -d / (2 * r)]])
    return np.linalg.solve(M, B @ tau + D - cv - G)


def simulate(obs, D, seconds=2.0, dt=0.002, sub=8):
    q = np.array([0.0, 0.05, 0.0])
    qd = np.array([0.2, 0.0, 0.1])
    h = dt / sub
    hist = []
    for k in range(int(seconds / dt)):
        t = k * dt
        # torque that keeps the pendulum near upright and excites every channel
        tau_sum = 40.0 * q[1] + 6.0 * qd[1] + 0.5 * math.sin(7 * t)
        tau_diff = 0.3 * math.sin(3 * t)
        tau = np.array([(tau_sum + tau_diff) / 2, (tau_sum - tau_diff) / 2])
        obs.update(q[1], qd[0], qd[1], qd[2], tau[0], tau[1])
        hist.append((obs.d1, obs.d2, obs.d3))
        for _ in range(sub):

            def f(y):
                return np.concatenate([y[3:], accel(y[:3], y[3:], tau, D)])  # noqa: B023 - used in this iteration

            y = np.concatenate([q, qd])
            k1 = f(y)
            k2 = f(y + h / 2 * k1)
            k3 = f(y + h / 2 * k2)
            k4 = f(y + h * k3)
            y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            q, qd = y[:3], y[3:]
        # the observer is fed the torque of the interval that just ended on the next call
    return np.array(hist)


@pytest.mark.parametrize("form", ["aux", "filtered"])
def test_observer_converges_to_constant_disturbance(form):
    D = np.array([-20.0, 1.5, 0.4])
    m = NominalModel(P)
    obs = AuxNdob(m, 15.0, 0.002) if form == "aux" else FilteredNdob(m, 15.0, 20.0, 0.002)
    hist = simulate(obs, D)
    # after 1.5 s (more than 20 time constants of 1/15 s) the estimate is within 2 % of |D|
    # on each channel (the filtered form lags the changing state a little more)
    err = np.abs(hist[-100:] - D).max(axis=0)
    assert np.all(err < 0.02 * np.abs(D).max()), err
    # and it was not there from the start: D^ starts at zero
    assert np.all(np.abs(hist[0]) < 0.5 * np.abs(D).max())


def test_aux_observer_time_constant():
    # d/dt D^ = L (D - D^), L = y at upright: after 1/y s about 63 % of a step is seen on d1
    D = np.array([-30.0, 0.0, 0.0])
    obs = AuxNdob(NominalModel(P), 15.0, 0.002)
    hist = simulate(obs, D, seconds=0.3)
    k = int(round((1 / 15.0) / 0.002))
    frac = hist[k, 0] / D[0]
    assert 0.45 < frac < 0.8, frac
