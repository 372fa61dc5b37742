"""Ride-through of short feedback gaps: the sensors' values predicted by the nominal model.

While the IMU's or a drive's feedback is missing (a lost frame, a burst, a short silence), the
firmware keeps balancing on a prediction rather than holding a torque that no longer fits the
robot's motion: the controller's nominal flat-ground model (docs/model.md section 5) with the
disturbance estimate the observer had at the last measured tick, frozen,

    M(theta) q'' + N(q, q') = B tau + D^,      q = [x, theta, psi],

integrated from the last measured state with the torques actually commanded (each tick's
command acts over the next period, as on the robot). What it hands the controller are the
values its sensors would have read: pitch (rad), pitch rate and yaw rate (rad/s), and each
wheel's angle relative to the body (rad), phi_rel = x / r +- psi d / (2 r) - theta (R: +, L: -;
docs/model.md: the right wheel sits at -d/2, T_R > T_L turns left). The budget
(``SafetyParams.ride_through_s``) and the fault past it are the supervisor's.

Pure and allocation-free: plain floats in ``__slots__``, its own preallocated model.
"""

from __future__ import annotations

from .model import NominalModel
from .params import RobotParams

SUBSTEPS = 4  # semi-implicit Euler substeps per control period (the pitch mode is ~5 rad/s: 0.5 ms steps)


class Predictor:
    __slots__ = (
        "model",
        "r",
        "half_d_over_r",
        "h",
        "anchored",
        # state, relative to the anchor (x, psi) or absolute (theta, rates)
        "x_m",
        "xd_mps",
        "theta_rad",
        "thd_rps",
        "psi_rad",
        "psid_rps",
        "theta0_rad",
        "wheel_r0_rad",
        "wheel_l0_rad",
        # outputs: what the sensors would read
        "pitch_rad",
        "pitch_rate_rps",
        "yaw_rate_rps",
        "wheel_r_rad",
        "wheel_l_rad",
        # counters (the firmware's status)
        "run_ticks",
        "gaps",
        "ticks",
        "longest_ticks",
    )

    def __init__(self, robot: RobotParams, dt_s: float) -> None:
        self.model = NominalModel(robot)
        self.r = robot.r_wheel_m
        self.half_d_over_r = 0.5 * robot.d_track_m / robot.r_wheel_m
        self.h = dt_s / SUBSTEPS
        self.gaps = 0  # gaps ridden through (runs of predicted ticks)
        self.ticks = 0  # predicted ticks in all
        self.longest_ticks = 0  # the longest run of predicted ticks
        self.reset()

    def reset(self) -> None:
        """No estimate to predict from (BALANCING starts afresh)."""
        self.anchored = False
        self.run_ticks = 0
        self.x_m = self.xd_mps = self.theta_rad = self.thd_rps = self.psi_rad = self.psid_rps = 0.0
        self.theta0_rad = self.wheel_r0_rad = self.wheel_l0_rad = 0.0
        self.pitch_rad = self.pitch_rate_rps = self.yaw_rate_rps = 0.0
        self.wheel_r_rad = self.wheel_l_rad = 0.0

    def anchor(
        self,
        pitch_rad: float,
        pitch_rate_rps: float,
        yaw_rate_rps: float,
        wheel_r_rad: float,
        wheel_l_rad: float,
        v_mps: float,
    ) -> None:
        """The estimate of a tick the controller stepped on measured values: the next prediction
        starts here. ``v_mps``: the estimator's forward velocity."""
        self.anchored = True
        self.run_ticks = 0
        self.x_m = 0.0
        self.xd_mps = v_mps
        self.theta_rad = self.theta0_rad = pitch_rad
        self.thd_rps = pitch_rate_rps
        self.psi_rad = 0.0
        self.psid_rps = yaw_rate_rps
        self.wheel_r0_rad = wheel_r_rad
        self.wheel_l0_rad = wheel_l_rad

    def predict(self, tau_r_nm: float, tau_l_nm: float, d1: float, d2: float, d3: float) -> None:
        """One control period on: the torques commanded last tick (N m) acting, the disturbance
        estimate ``d1`` (N), ``d2``, ``d3`` (N m) held. Writes the outputs."""
        m = self.model
        h = self.h
        ts = tau_r_nm + tau_l_nm
        f1 = m.b_sum_x * ts + d1
        f2 = m.b_sum_th * ts + d2
        f3 = m.b_diff_psi * (tau_r_nm - tau_l_nm) + d3
        m11, m22 = m.m11, m.m22
        # one name per value (no tuple packing, no range iterator: nothing built but floats)
        x = self.x_m
        xd = self.xd_mps
        th = self.theta_rad
        thd = self.thd_rps
        psi = self.psi_rad
        psid = self.psid_rps
        i = 0
        while i < SUBSTEPS:
            i += 1
            m.update(th, xd, thd, psid)
            m12 = m.m12
            inv_det = 1.0 / (m11 * m22 - m12 * m12)
            w1 = f1 - m.n1
            w2 = f2 - m.n2
            xd += h * (m22 * w1 - m12 * w2) * inv_det
            thd += h * (m11 * w2 - m12 * w1) * inv_det
            psid += h * (f3 - m.n3) / m.m33
            x += h * xd
            th += h * thd
            psi += h * psid
        self.x_m = x
        self.xd_mps = xd
        self.theta_rad = th
        self.thd_rps = thd
        self.psi_rad = psi
        self.psid_rps = psid
        roll = x / self.r - (th - self.theta0_rad)
        turn = psi * self.half_d_over_r
        self.pitch_rad = th
        self.pitch_rate_rps = thd
        self.yaw_rate_rps = psid
        self.wheel_r_rad = self.wheel_r0_rad + roll + turn
        self.wheel_l_rad = self.wheel_l0_rad + roll - turn
        if self.run_ticks == 0:
            self.gaps += 1
        self.run_ticks += 1
        self.ticks += 1
        if self.run_ticks > self.longest_ticks:
            self.longest_ticks = self.run_ticks
