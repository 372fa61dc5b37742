"""Plausibility monitors: faults that E2E protection cannot see (a frozen sensor, a jump, a dead
driver). Pure: numbers in, a flag out; fixed-size state, nothing allocated per tick.

- ``ImuMonitor``: a pitch that steps by more than the gyro explains (|d pitch - trapezoid of the
  rates over T| beyond ``imu_jump_rad + imu_pitch_accel_max_radps2 T^2 / 4``, T the time since the
  last sample: a bias jump, a glitch), or IMU values frozen bit for bit for ``imu_stuck_ticks``
  while the gyro or the wheels (the steps of their angles since the last sample) say the robot moves.
- ``EncoderMonitor``: the yaw the two wheels imply, r (d phi_R - d phi_L) / d (the body pitch
  cancels in the difference of relative angles), against the gyro's yaw over a window.
- ``TorqueMonitor``: a driver whose measured torque stays below 20 % of a command above
  ``driver_torque_min_nm`` for ``driver_torque_frames`` status frames.
"""

from __future__ import annotations

from .params import SafetyParams


class ImuMonitor:
    __slots__ = (
        "p",
        "dt",
        "accel_quarter",
        "prev_pitch",
        "prev_rate",
        "prev_yaw",
        "primed",
        "same",
        "gyro_int",
        "wheel_int",
        "jumps",
        "jump_age",
        "jump_count",
        "stuck_count",
        "implausible",
    )

    def __init__(self, params: SafetyParams, dt_s: float) -> None:
        self.p = params
        self.dt = dt_s
        self.accel_quarter = 0.25 * params.imu_pitch_accel_max_radps2  # in rad/s^2
        self.jump_count = 0
        self.stuck_count = 0
        self.reset()

    def reset(self) -> None:
        self.prev_pitch = self.prev_rate = self.prev_yaw = 0.0
        self.primed = False
        self.same = 0
        self.gyro_int = 0.0
        self.wheel_int = 0.0
        self.jumps = 0
        self.jump_age = 0
        self.implausible = False

    def update(self, pitch: float, rate: float, yaw_rate: float, wheel_step_rad: float, periods: int) -> bool:
        """One fresh IMU sample ``periods`` control periods after the last one; True if implausible."""
        p = self.p
        if self.primed:
            t = self.dt * periods
            d = pitch - self.prev_pitch - 0.5 * (rate + self.prev_rate) * t
            # the trapezoid of the two rates misses the true step by up to a_max T^2 / 4 (the
            # acceleration switching sign mid-gap): the bound widens with the gap, not only noise
            bound = p.imu_jump_rad + self.accel_quarter * t * t
            if d > bound or d < -bound:
                self.jumps += 1
                self.jump_count += 1
                self.jump_age = 0
            elif self.jumps:
                self.jump_age += 1
                if self.jump_age >= p.imu_jump_window:
                    self.jumps = 0
            if self.jumps >= p.imu_jump_ticks:
                self.implausible = True
            if pitch == self.prev_pitch and rate == self.prev_rate and yaw_rate == self.prev_yaw:
                self.same += 1
                self.gyro_int += (rate if rate > 0.0 else -rate) * self.dt * periods
                self.wheel_int += wheel_step_rad if wheel_step_rad > 0.0 else -wheel_step_rad
                if self.same >= p.imu_stuck_ticks and (
                    self.gyro_int > p.imu_stuck_rad or self.wheel_int > 5.0 * p.imu_stuck_rad
                ):
                    self.stuck_count += 1
                    self.implausible = True
            else:
                self.same = 0
                self.gyro_int = 0.0
                self.wheel_int = 0.0
        self.primed = True
        self.prev_pitch = pitch
        self.prev_rate = rate
        self.prev_yaw = yaw_rate
        return self.implausible


class EncoderMonitor:
    __slots__ = (
        "p",
        "dt",
        "k",
        "prev_r",
        "prev_l",
        "primed",
        "n",
        "wheel_yaw",
        "gyro_yaw",
        "implausible",
        "mismatch_count",
    )

    def __init__(self, params: SafetyParams, r_wheel_m: float, d_track_m: float, dt_s: float) -> None:
        self.p = params
        self.k = r_wheel_m / d_track_m
        self.dt = dt_s
        self.mismatch_count = 0
        self.reset()

    def reset(self) -> None:
        self.prev_r = self.prev_l = 0.0
        self.primed = False
        self.n = 0
        self.wheel_yaw = 0.0
        self.gyro_yaw = 0.0
        self.implausible = False

    def restart(self, wheel_r: float, wheel_l: float) -> None:
        """Drop the window in progress; the next starts from these wheel angles (the wheels slip:
        their odometry is no evidence against the encoders)."""
        self.n = 0
        self.wheel_yaw = self.gyro_yaw = 0.0
        self.prev_r = wheel_r
        self.prev_l = wheel_l
        self.primed = True

    def update(self, wheel_r: float, wheel_l: float, yaw_rate: float, periods: int) -> bool:
        if self.primed:
            self.wheel_yaw += self.k * ((wheel_r - self.prev_r) - (wheel_l - self.prev_l))
            self.gyro_yaw += yaw_rate * self.dt * periods
            self.n += periods
            if self.n >= self.p.encoder_window_ticks:
                e = self.wheel_yaw - self.gyro_yaw
                if e > self.p.encoder_mismatch_rad or e < -self.p.encoder_mismatch_rad:
                    self.mismatch_count += 1
                    self.implausible = True
                self.n = 0
                self.wheel_yaw = self.gyro_yaw = 0.0
        self.primed = True
        self.prev_r = wheel_r
        self.prev_l = wheel_l
        return self.implausible


class TorqueMonitor:
    __slots__ = ("p", "low", "implausible")

    def __init__(self, params: SafetyParams) -> None:
        self.p = params
        self.reset()

    def reset(self) -> None:
        self.low = 0
        self.implausible = False

    def update(self, commanded_nm: float, measured_nm: float) -> bool:
        """One MotorStatus frame: the measured torque against the command that acted before it."""
        c = commanded_nm if commanded_nm > 0.0 else -commanded_nm
        m = measured_nm if measured_nm > 0.0 else -measured_nm
        if c > self.p.driver_torque_min_nm and m < 0.2 * c:
            self.low += 1
            if self.low >= self.p.driver_torque_frames:
                self.implausible = True
        else:
            self.low = 0
        return self.implausible
