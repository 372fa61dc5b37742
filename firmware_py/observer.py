"""Nonlinear disturbance observers for M q'' + N(q, q') = B tau + D (N = C q' + G).

Two forms, one interface (``reset()``, ``update(theta, xd, thd, psid, tau_r, tau_l)``, ``hold(theta,
xd, thd, psid)`` for a period whose evidence is not to be believed (wheel slip), estimates
``d1`` (N), ``d2`` (N m), ``d3`` (N m)):

- ``AuxNdob``: Chen's auxiliary-variable observer (the seed's ref. [29]), no acceleration:
  D^ = z + Y q',  z' = -L(q) z + L(q) (N - B tau - Y q'),  L = Y M(q)^-1,  Y = y M(0).
  Then d/dt D^ = L (D - D^): every channel converges at about y rad/s near upright.
- ``FilteredNdob``: Eq. 4, D^ = Q[M q'' + N - B tau(t - lambda)], q'' from a filtered
  difference of q', Q a first-order low-pass at y rad/s.

tau is the torque that acted over the last control period (the previous command), as Eq. 4's
tau(t - lambda) says. Both integrate with the control loop's fixed step.
"""

from __future__ import annotations

import math

from .filters import FilteredDerivative, LowPass
from .model import NominalModel


class AuxNdob:
    __slots__ = ("m", "y", "dt", "z1", "z2", "z3", "d1", "d2", "d3", "primed")

    def __init__(self, model: NominalModel, bandwidth_radps: float, dt_s: float) -> None:
        self.m = model
        self.y = bandwidth_radps
        self.dt = dt_s
        self.reset()

    def reset(self) -> None:
        self.z1 = self.z2 = self.z3 = 0.0
        self.d1 = self.d2 = self.d3 = 0.0
        self.primed = False

    def update(self, theta: float, xd: float, thd: float, psid: float, tau_r: float, tau_l: float) -> None:
        m = self.m
        y = self.y
        m11 = m.m11
        m12_0 = m.mBl
        m22 = m.m22
        # p(q') = Y q' with Y = y M(0)
        p1 = y * (m11 * xd + m12_0 * thd)
        p2 = y * (m12_0 * xd + m22 * thd)
        p3 = y * m.m33_0 * psid
        if not self.primed:
            # Start from the estimate as it stands: D^ = 0 after reset() (no estimate before any
            # evidence), the held D^ after hold() (z re-based on the velocities of now).
            self.z1, self.z2, self.z3 = self.d1 - p1, self.d2 - p2, self.d3 - p3
            self.primed = True
        m.update(theta, xd, thd, psid)
        ts = tau_r + tau_l
        # w = N - B tau - p - z;  z' = L w with L = Y M^-1
        w1 = m.n1 - m.b_sum_x * ts - p1 - self.z1
        w2 = m.n2 - m.b_sum_th * ts - p2 - self.z2
        w3 = m.n3 - m.b_diff_psi * (tau_r - tau_l) - p3 - self.z3
        m12 = m.m12
        inv_det = 1.0 / (m11 * m22 - m12 * m12)
        a1 = (m22 * w1 - m12 * w2) * inv_det
        a2 = (m11 * w2 - m12 * w1) * inv_det
        a3 = w3 / m.m33
        k = y * self.dt
        self.z1 += k * (m11 * a1 + m12_0 * a2)
        self.z2 += k * (m12_0 * a1 + m22 * a2)
        self.z3 += k * (m.m33_0 * a3)
        self.d1 = self.z1 + p1
        self.d2 = self.z2 + p2
        self.d3 = self.z3 + p3

    def hold(self, theta: float, xd: float, thd: float, psid: float) -> None:
        """A period in which the estimate is held (wheel slip, ``firmware_py/slip.py``): D^ stays as it
        is, and the next update goes on from it (z is re-based on that update's velocities, since
        D^ = z + Y q' would otherwise jump by Y times the velocity change over the hold)."""
        self.primed = False

    def restore(self, d1: float, d2: float, d3: float) -> None:
        """Set the estimate back to an earlier one (the slip hold's roll-back); held from here."""
        self.d1, self.d2, self.d3 = d1, d2, d3
        self.primed = False


class FilteredNdob:
    __slots__ = ("m", "acc_x", "acc_th", "acc_psi", "q1", "q2", "q3", "d1", "d2", "d3")

    def __init__(self, model: NominalModel, bandwidth_radps: float, accel_cutoff_hz: float, dt_s: float) -> None:
        self.m = model
        self.acc_x = FilteredDerivative(accel_cutoff_hz, dt_s)
        self.acc_th = FilteredDerivative(accel_cutoff_hz, dt_s)
        self.acc_psi = FilteredDerivative(accel_cutoff_hz, dt_s)
        qc = bandwidth_radps / (2.0 * math.pi)
        self.q1 = LowPass(qc, dt_s)
        self.q2 = LowPass(qc, dt_s)
        self.q3 = LowPass(qc, dt_s)
        self.reset()

    def reset(self) -> None:
        for d in (self.acc_x, self.acc_th, self.acc_psi):
            d.reset()
        for q in (self.q1, self.q2, self.q3):
            q.reset(0.0, primed=True)
        self.d1 = self.d2 = self.d3 = 0.0

    def update(self, theta: float, xd: float, thd: float, psid: float, tau_r: float, tau_l: float) -> None:
        m = self.m
        ax = self.acc_x.update(xd)
        ath = self.acc_th.update(thd)
        apsi = self.acc_psi.update(psid)
        m.update(theta, xd, thd, psid)
        ts = tau_r + tau_l
        r1 = m.m11 * ax + m.m12 * ath + m.n1 - m.b_sum_x * ts
        r2 = m.m12 * ax + m.m22 * ath + m.n2 - m.b_sum_th * ts
        r3 = m.m33 * apsi + m.n3 - m.b_diff_psi * (tau_r - tau_l)
        self.d1 = self.q1.update(r1)
        self.d2 = self.q2.update(r2)
        self.d3 = self.q3.update(r3)

    def hold(self, theta: float, xd: float, thd: float, psid: float) -> None:
        """A period in which the estimate is held (wheel slip): D^ stays; the accelerations' filtered
        differences start again at the next update (from zero: the slip's accelerations are not carried
        into the first residual after it)."""
        self.acc_x.reset()
        self.acc_th.reset()
        self.acc_psi.reset()

    def restore(self, d1: float, d2: float, d3: float) -> None:
        """Set the estimate back to an earlier one (the slip hold's roll-back)."""
        self.q1.y, self.q2.y, self.q3.y = d1, d2, d3
        self.d1, self.d2, self.d3 = d1, d2, d3
