"""The controller's nominal model of Eq. 1 on flat ground: M(theta) q'' + C q' + G = B tau.

q = [x, theta, psi]. The controller does not know the slope, so its model is the flat one
(alpha = 0, ths = theta): whatever the slope, payload or friction add is the lumped disturbance
D of Eq. 5, M q'' + C q' + G = B tau + D, that the observer estimates.

Plain floats, constants precomputed once; the methods write into preallocated attributes so a
control step creates nothing that outlives it.
"""

from __future__ import annotations

import math

from .params import RobotParams


class NominalModel:
    """M, N = C q' + G and B of the nominal flat-ground model, evaluated in place."""

    __slots__ = (
        "p",
        "r",
        "d",
        "mBl",
        "m11",
        "m22",
        "m33_0",
        "dd",
        "mBgl",
        "m12",
        "m33",
        "n1",
        "n2",
        "n3",
        "b_sum_x",
        "b_sum_th",
        "b_diff_psi",
    )

    def __init__(self, params: RobotParams) -> None:
        p = params
        self.p = p
        self.r = p.r_wheel_m
        self.d = p.d_track_m
        self.mBl = p.m_body_kg * p.l_com_m
        self.m11 = p.m_body_kg + 2.0 * p.m_wheel_kg + 2.0 * p.j_wheel_kgm2 / p.r_wheel_m**2
        self.m22 = p.m_body_kg * p.l_com_m**2 + p.i2_kgm2
        # m33 = I3 + 2K + (d^2/2)(mw + J/r^2) - D sin^2(theta), D = I3 - I1 - mB l^2
        self.m33_0 = (
            p.i3_kgm2 + 2.0 * p.k_wheel_kgm2 + 0.5 * p.d_track_m**2 * (p.m_wheel_kg + p.j_wheel_kgm2 / p.r_wheel_m**2)
        )
        self.dd = p.i3_kgm2 - p.i1_kgm2 - p.m_body_kg * p.l_com_m**2
        self.mBgl = p.m_body_kg * p.g_mps2 * p.l_com_m
        # B tau = [(T_R + T_L)/r, -(T_R + T_L), d/(2r) (T_R - T_L)]
        self.b_sum_x = 1.0 / p.r_wheel_m
        self.b_sum_th = -1.0
        self.b_diff_psi = p.d_track_m / (2.0 * p.r_wheel_m)
        self.m12 = self.mBl
        self.m33 = self.m33_0
        self.n1 = self.n2 = self.n3 = 0.0

    def update(self, theta: float, xd: float, thd: float, psid: float) -> None:
        """Evaluate M(theta) (m12, m33) and N = C q' + G (n1..n3) at the given state.

        theta in rad, xd in m/s, thd and psid in rad/s.
        """
        s = math.sin(theta)
        c = math.cos(theta)
        self.m12 = self.mBl * c
        self.m33 = self.m33_0 - self.dd * s * s
        # c(q, q') = C q' of docs/model.md; G at alpha = 0: [0, -mB g l sin(theta), 0]
        self.n1 = -self.mBl * s * (thd * thd + psid * psid)
        self.n2 = self.dd * s * c * psid * psid - self.mBgl * s
        self.n3 = self.mBl * s * xd * psid - 2.0 * self.dd * s * c * thd * psid
