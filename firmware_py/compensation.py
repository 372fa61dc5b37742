"""Turning disturbance estimates D^ = [d1, d2, d3] into compensation inputs.

With D defined as in Eq. 4 (true dynamics: M q'' + C q' + G = B tau + D) the compensation that
cancels D is u = u_nom - (its preimage of D^):

- ``ConventionalCompensation`` (Eq. 6): tau_c = -B+ D^, B+ = (B^T B)^-1 B^T. Only the part of D^
  in the column space of B is cancelled; the residual D - B B+ D^ (Eq. 7) stays.
- ``ModulatedCompensation`` (Eq. 10-12): the gravity moment mB g l sin(theta) is a third, pseudo
  input, B~ = [[1/r, 1/r, 0], [-1, -1, 1], [d/(2r), -d/(2r), 0]] is square, and
  -B~^-1 D^ = -[r d1/2 + r d3/d,  r d1/2 - r d3/d,  r d1 + d2]: two wheel torques and a gravity
  moment mB g l sin(theta_ref) = -(r d1 + d2), i.e. the real-time pitch reference of Eq. 12.
  With ``pitch_row_tau_s`` > 0 the d2^ of that reference is low-passed first (docs/model.md 7.6:
  d2^ is the pitch row's own model error, in the balance loop's band; its static value is kept).
  Worked check (docs/model.md): an uphill 10 deg ramp gives d1 = -Mt g sin(alpha) = -37.48 N, so
  +2.38 N m per wheel and theta_ref = +10.59 deg, Eq. 3's equilibrium.
"""

from __future__ import annotations

import math

from .filters import RateLimiter
from .params import RobotParams


class ConventionalCompensation:
    __slots__ = ("bp", "tau_r", "tau_l")

    def __init__(self, robot: RobotParams) -> None:
        r, d = robot.r_wheel_m, robot.d_track_m
        # Columns of B for T_R and T_L
        br = (1.0 / r, -1.0, d / (2.0 * r))
        bl = (1.0 / r, -1.0, -d / (2.0 * r))
        a = sum(x * x for x in br)
        b = sum(x * y for x, y in zip(br, bl))
        det = a * a - b * b
        # (B^T B)^-1 = [[a, -b], [-b, a]] / det (B^T B is [[a, b], [b, a]])
        self.bp = (
            tuple((a * br[i] - b * bl[i]) / det for i in range(3)),
            tuple((-b * br[i] + a * bl[i]) / det for i in range(3)),
        )
        self.tau_r = 0.0
        self.tau_l = 0.0

    def reset(self) -> None:
        self.tau_r = self.tau_l = 0.0

    def update(self, d1: float, d2: float, d3: float) -> None:
        """tau_c = -B+ D^ (N m per wheel)."""
        pr, pl = self.bp
        self.tau_r = -(pr[0] * d1 + pr[1] * d2 + pr[2] * d3)
        self.tau_l = -(pl[0] * d1 + pl[1] * d2 + pl[2] * d3)


class ModulatedCompensation:
    __slots__ = (
        "half_r",
        "r",
        "r_over_d",
        "inv_mbgl",
        "sin_max",
        "limiter",
        "tau_r",
        "tau_l",
        "theta_ref_target",
        "theta_ref",
        "clamp_count",
        "d2_gain",
        "d2_slow",
    )

    def __init__(
        self,
        robot: RobotParams,
        theta_ref_limit_rad: float,
        rate_limit_rps: float,
        dt_s: float,
        pitch_row_tau_s: float = 0.0,
    ) -> None:
        self.r = robot.r_wheel_m
        self.half_r = 0.5 * robot.r_wheel_m
        self.r_over_d = robot.r_wheel_m / robot.d_track_m
        self.inv_mbgl = 1.0 / (robot.m_body_kg * robot.g_mps2 * robot.l_com_m)
        self.sin_max = math.sin(theta_ref_limit_rad)
        self.limiter = RateLimiter(rate_limit_rps, dt_s)
        self.clamp_count = 0
        #: the pitch row's estimate d2^ enters the lean reference through a first-order low-pass of
        #: time constant pitch_row_tau_s (docs/model.md 7.6): per tick d2s += d2_gain (d2^ - d2s),
        #: d2_gain = 1 - exp(-dt / tau); 0 (tau = 0): unfiltered, Eq. 12 as the paper states it
        self.d2_gain = 1.0 - math.exp(-dt_s / pitch_row_tau_s) if pitch_row_tau_s > 0.0 else 0.0
        self.reset()

    def reset(self) -> None:
        self.d2_slow = 0.0
        self.tau_r = self.tau_l = 0.0
        self.theta_ref_target = 0.0
        self.theta_ref = 0.0
        self.limiter.reset(0.0)

    def update(self, d1: float, d2: float, d3: float, standing: bool = False) -> None:
        """Wheel compensation torques (N m) and the rate-limited pitch reference (rad). ``standing``:
        the host commands zero speed; the pitch row then passes unfiltered (docs/model.md 7.6)."""
        a = self.half_r * d1
        b = self.r_over_d * d3
        self.tau_r = -(a + b)
        self.tau_l = -(a - b)
        k = self.d2_gain
        if k > 0.0:
            if not standing:
                d2 = self.d2_slow + k * (d2 - self.d2_slow)
            self.d2_slow = d2
        arg = -(self.r * d1 + d2) * self.inv_mbgl
        sm = self.sin_max
        if arg > sm:
            arg = sm
            self.clamp_count += 1
        elif arg < -sm:
            arg = -sm
            self.clamp_count += 1
        self.theta_ref_target = math.asin(arg)
        self.theta_ref = self.limiter.update(self.theta_ref_target)
