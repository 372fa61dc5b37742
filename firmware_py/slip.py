"""Wheel slip from the encoders against the accelerometer (the slip hold, docs/worlds.md; off by default).

Why: the disturbance observer (``firmware_py/observer.py``) takes the encoders' forward velocity
x' = r (phi_rel' + theta') as the robot's. A wheel that slips spins up (or locks) without the robot
following, and the observer reads the difference as a huge disturbance: in the MuJoCo world
(``docs/worlds.md``) d1 goes from the slope's -43 N to +400 to +700 N within 0.1 s, and the
modulated compensation turns it into a pitch reference of -35 deg on a climb. The accelerometer is
the one sensor that sees the body's acceleration whatever the wheels do.

The IMU (``ImuAccel``, 100 Hz on the bus) gives the specific force along the body's x axis (forward,
perpendicular to the body axis), at ``imu_height_m`` up the body axis from the axle. On a slope of
unknown alpha, with theta the pitch from the gravity vertical (``docs/model.md``; the model of
``sim_bus/sensors.py`` at zero yaw rate):

    f_x = x'' cos(theta + alpha) + h theta'' - g sin(theta)

so the axle's acceleration along the ground is x'' = (f_x + g sin(theta) - h theta'') / cos(theta + alpha).
alpha is unknown here and cos(theta) stands in for cos(theta + alpha): on a 10 deg slope that scales
x'' by cos(21 deg) / cos(10.6 deg) = 0.95, a 5 % error of a true acceleration, which the threshold
below absorbs. theta'' is never differentiated: over one control period the h theta'' term
integrates to h times the change of the gyro's pitch rate.

The test: the encoders' velocity increment over each period minus the accelerometer's, summed with
a leak (time constant ``leak_s``, so an accelerometer bias or a scale error cannot accumulate):

    s_k = keep s_{k-1} + (v_k - v_{k-1}) - dt (f_x + g sin theta) / cos theta + h (theta'_k - theta'_{k-1}) / cos theta

s is the velocity the wheels gained that the body did not, in m/s. While the wheels roll it stays
near zero (the velocity filter's lag and the accelerometer's 10 ms sample hold, a few cm/s in a
hard transient); a slipping wheel drives it to the threshold within milliseconds (a wheel spinning
up on ice gains tens of m/s^2). |s| above ``threshold_mps`` is slip; it is declared over ``hold_s``
after |s| fell below the threshold again. Until the first accelerometer sample it never declares
slip (an IMU that sends no acceleration leaves the controller as it was). The leak also forgets part
of a long spin's excess: when the wheels grip again s overshoots the other way, and slip stays declared
until that has leaked back (0.3 s x ln(|s| / threshold); a spin of 50 ms does not overshoot,
``tests/test_slip.py``).

No allocation, no logging: it runs in the control tick.
"""

from __future__ import annotations

import math


class SlipDetector:
    __slots__ = (
        "threshold",
        "hold_ticks",
        "keep",
        "h",
        "g",
        "dt",
        "acc_x_mps2",
        "have_acc",
        "prev_v",
        "prev_thd",
        "primed",
        "s_mps",
        "hold_left",
        "slipping",
        "events",
        "ticks",
    )

    def __init__(
        self, threshold_mps: float, hold_s: float, leak_s: float, imu_height_m: float, g_mps2: float, dt_s: float
    ) -> None:
        self.threshold = threshold_mps
        self.hold_ticks = int(round(hold_s / dt_s))
        self.keep = math.exp(-dt_s / leak_s)
        self.h = imu_height_m
        self.g = g_mps2
        self.dt = dt_s
        self.events = 0  # slip episodes declared since construction (not reset)
        self.ticks = 0  # control periods with slip declared since construction (not reset)
        self.reset()

    def reset(self) -> None:
        self.acc_x_mps2 = 0.0
        self.have_acc = False
        self.prev_v = self.prev_thd = 0.0
        self.primed = False
        self.s_mps = 0.0
        self.hold_left = 0
        self.slipping = False

    def accel(self, acc_x_mps2: float) -> None:
        """The newest accelerometer sample: specific force along the body's x axis, in m/s^2 (held
        until the next one)."""
        self.acc_x_mps2 = acc_x_mps2
        self.have_acc = True

    def update(self, v_mps: float, theta_rad: float, theta_rate_rps: float) -> bool:
        """One control period: the encoders' forward velocity (m/s), the pitch (rad) and the gyro's
        pitch rate (rad/s). Returns (and keeps in ``slipping``) whether slip is declared."""
        if not (self.primed and self.have_acc):
            self.prev_v = v_mps
            self.prev_thd = theta_rate_rps
            self.primed = True
            return False
        c = math.cos(theta_rad)
        dv_imu = (
            self.dt * (self.acc_x_mps2 + self.g * math.sin(theta_rad)) - self.h * (theta_rate_rps - self.prev_thd)
        ) / c
        keep = self.keep
        s = keep * self.s_mps + (v_mps - self.prev_v) - dv_imu
        self.s_mps = s
        self.prev_v = v_mps
        self.prev_thd = theta_rate_rps
        if s > self.threshold or s < -self.threshold:
            if not self.slipping:
                self.events += 1
            self.slipping = True
            self.hold_left = self.hold_ticks
        elif self.hold_left > 0:
            self.hold_left -= 1
        else:
            self.slipping = False
        if self.slipping:
            self.ticks += 1
        return self.slipping
