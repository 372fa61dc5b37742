"""Robot parameters, gains and limits of the controller: frozen, validated at construction.

Sign conventions are those of docs/model.md (stated once there; README "Conventions" in short):
x forward along the heading, theta pitch from the gravity vertical (positive: top leaning
forward), psi yaw counter-clockwise about the ground normal, tau = [T_R, T_L] torque applied to
each wheel by its motor (reaction on the body); the right wheel sits at -d/2 along the axle.

The longitudinal loops use the state-feedback sign: the wheel torque sum grows with
(measured - reference). A TWIP is non-minimum-phase in velocity: to go faster it first has to
lean forward, so the torque responds to a velocity *excess* with more forward torque. An LQR on
[x, x', theta, theta'] with u = -K x is exactly this PID with ki_vel = -K[0], kp_vel = -K[1],
kp_pitch = -K[2], kd_pitch = -K[3] (``firmware_py/design.py``; the velocity integral is the position).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

MODES = ("pid", "ndob", "ndob-pitchref")
#: each controller's printed name, the same in every table, plot and summary (the keys above stay
#: what --controller/--controllers and the JSON take)
CONTROLLER_NAMES = {"pid": "PID", "ndob": "conventional NDOB", "ndob-pitchref": "proposed (NDOB + pitch ref)"}
OBSERVERS = ("aux", "filtered")


class ParamError(ValueError):
    """A parameter is outside its allowed range; the message names the field."""


def _check(obj, spec: dict) -> None:
    """Validate every field of ``obj`` against ``spec``: name -> (low, high, unit).

    Bounds are inclusive; ``None`` means unbounded. Non-finite values are always rejected.
    """
    cls = type(obj).__name__
    for f in fields(obj):
        if f.name not in spec:
            continue
        lo, hi, unit = spec[f.name]
        v = getattr(obj, f.name)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ParamError(f"{cls}.{f.name}: must be a number in {unit}, got {v!r}")
        if not math.isfinite(v) or (lo is not None and v < lo) or (hi is not None and v > hi):
            rng = f"[{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"
            raise ParamError(f"{cls}.{f.name}: must be in {rng} {unit}, got {v!r}")


#: RobotParams' fields: name -> (low, high, unit), inclusive; None: unbounded
ROBOT_RANGES: dict[str, tuple[float | None, float | None, str]] = {
    "m_body_kg": (0.1, 1000.0, "kg"),
    "m_wheel_kg": (0.01, 100.0, "kg"),
    "l_com_m": (0.001, 5.0, "m"),
    "d_track_m": (0.01, 5.0, "m"),
    "r_wheel_m": (0.005, 2.0, "m"),
    "i1_kgm2": (1e-6, 1000.0, "kg m^2"),
    "i2_kgm2": (1e-6, 1000.0, "kg m^2"),
    "i3_kgm2": (1e-6, 1000.0, "kg m^2"),
    "k_wheel_kgm2": (1e-7, 100.0, "kg m^2"),
    "j_wheel_kgm2": (1e-7, 100.0, "kg m^2"),
    "g_mps2": (0.1, 30.0, "m/s^2"),
}

#: ControllerParams' numeric fields: name -> (low, high, unit), inclusive; None: unbounded (the
#: parameter table of live tuning, firmware_py/tuning.py, takes its ranges and units from here too)
CONTROLLER_RANGES: dict[str, tuple[float | None, float | None, str]] = {
    "rate_hz": (10.0, 10000.0, "Hz"),
    "kp_vel_nms_per_m": (0.0, 1000.0, "N m s/m"),
    "ki_vel_nm_per_m": (0.0, 1000.0, "N m/m"),
    "kd_vel_nms2_per_m": (0.0, 100.0, "N m s^2/m"),
    "i_vel_limit_nm": (0.0, 1000.0, "N m"),
    "accel_limit_mps2": (0.01, 50.0, "m/s^2"),
    "standstill_bleed_tau_s": (0.0, 60.0, "s"),
    "kp_pitch_nm_per_rad": (0.0, 10000.0, "N m/rad"),
    "kd_pitch_nms_per_rad": (0.0, 1000.0, "N m s/rad"),
    "ki_pitch_nm_per_rads": (0.0, 10000.0, "N m/(rad s)"),
    "i_pitch_limit_nm": (0.0, 1000.0, "N m"),
    "kp_yaw_nms_per_rad": (0.0, 1000.0, "N m s/rad"),
    "ki_yaw_nm_per_rad": (0.0, 1000.0, "N m/rad"),
    "kd_yaw_nms2_per_rad": (0.0, 100.0, "N m s^2/rad"),
    "i_yaw_limit_nm": (0.0, 1000.0, "N m"),
    "derivative_cutoff_hz": (0.1, None, "Hz"),
    "velocity_cutoff_hz": (0.1, None, "Hz"),
    "torque_limit_nm": (0.01, 1000.0, "N m"),
    "observer_bandwidth_radps": (0.1, 1000.0, "rad/s"),
    "accel_cutoff_hz": (0.1, None, "Hz"),
    "theta_ref_rate_limit_rps": (0.001, 100.0, "rad/s"),
    "theta_ref_limit_rad": (0.0, 1.3, "rad"),
    "theta_ref_pitch_row_tau_s": (0.0, 60.0, "s"),
    "slip_threshold_mps": (0.0, 10.0, "m/s"),
    "slip_hold_s": (0.0, 10.0, "s"),
    "slip_leak_s": (0.01, 60.0, "s"),
    "slip_imu_height_m": (-2.0, 2.0, "m"),
    "slip_rollback_s": (0.0, 1.0, "s"),
    "tip_over_rad": (0.05, 1.5, "rad"),
    "encoder_counts_per_rev": (1, 1 << 24, "counts"),
}

#: SafetyParams' numeric fields: name -> (low, high, unit), inclusive (also the parameter table's)
SAFETY_RANGES: dict[str, tuple[float | None, float | None, str]] = {
    "max_missed_ticks": (0, 100000, "ticks"),
    "heartbeat_timeout_s": (0.01, 60.0, "s"),
    "host_timeout_s": (0.01, 60.0, "s"),
    "max_speed_mps": (0.0, 20.0, "m/s"),
    "max_yaw_rate_rps": (0.0, 20.0, "rad/s"),
    "max_pitch_rad": (0.1, 3.2, "rad"),
    "max_rate_rps": (0.1, 100.0, "rad/s"),
    "max_wheel_rate_rps": (1.0, 10000.0, "rad/s"),
    "imu_stuck_ticks": (2, 100000, "ticks"),
    "imu_stuck_rad": (1e-6, 1.0, "rad"),
    "imu_jump_rad": (1e-4, 1.0, "rad"),
    "imu_jump_ticks": (1, 1000, "ticks"),
    "imu_jump_window": (1, 100000, "ticks"),
    "encoder_window_ticks": (2, 100000, "ticks"),
    "encoder_mismatch_rad": (1e-4, 10.0, "rad"),
    "encoder_slip_pause_s": (0.0, 60.0, "s"),
    "driver_torque_min_nm": (0.0, 100.0, "N m"),
    "driver_torque_frames": (1, 1000, "frames"),
    "max_refused_ticks": (0, 100000, "ticks"),
    "ride_through_s": (0.0, 0.1, "s"),
    "imu_pitch_accel_max_radps2": (0.0, 10000.0, "rad/s^2"),
}


@dataclass(frozen=True)
class RobotParams:
    """The controller's nominal model of the robot (seed Table 2). May differ from the truth."""

    m_body_kg: float = 17.6  # mass of the inverted pendulum body, in kg
    m_wheel_kg: float = 2.2  # mass of each wheel, in kg
    l_com_m: float = 0.15  # axle to body centre of gravity, in m
    d_track_m: float = 0.47  # distance between the wheels, in m
    r_wheel_m: float = 0.127  # wheel radius, in m
    i1_kgm2: float = 0.4032  # body moment of inertia about its roll axis, in kg m^2
    i2_kgm2: float = 0.3297  # body moment of inertia about the axle (pitch), in kg m^2
    i3_kgm2: float = 0.1907  # body moment of inertia about its vertical axis (yaw), in kg m^2
    k_wheel_kgm2: float = 0.010  # wheel moment of inertia about a diameter, in kg m^2
    j_wheel_kgm2: float = 0.018  # wheel moment of inertia about the axle (spin), in kg m^2
    g_mps2: float = 9.81  # gravitational acceleration, in m/s^2

    def __post_init__(self) -> None:
        _check(self, ROBOT_RANGES)

    def theta_eq_rad(self, slope_rad: float) -> float:
        """Eq. 3: static equilibrium pitch from vertical on a slope (point contact)."""
        arg = (
            (self.m_body_kg + 2.0 * self.m_wheel_kg)
            * self.r_wheel_m
            / (self.m_body_kg * self.l_com_m)
            * math.sin(slope_rad)
        )
        if abs(arg) > 1.0:
            raise ParamError(f"no static equilibrium on a slope of {math.degrees(slope_rad):.1f} deg")
        return math.asin(arg)


@dataclass(frozen=True)
class ControllerParams:
    """Gains, filters and limits of the controller. Defaults: the flat-ground tuning.

    The nominal loops are one PID set shared by all three modes (seed Section 4: tuned for flat
    ground with more weight on the upright posture: LQR with Q = diag(3, 30, 300, 1), R = 1 on
    [x, x', theta, theta'], see ``twip gains``); only the disturbance compensation differs.
    Closed-loop poles of the linear model: -9.35 +- 3.26j, -1.02, -0.33 rad/s; the slow pair is
    what makes PID alone recover slowly on a ramp.
    """

    mode: str = "ndob-pitchref"  # pid | ndob (conventional, Eq. 6) | ndob-pitchref (proposed, Eq. 10-12)
    observer: str = "aux"  # aux: Chen's auxiliary-variable NDOB (no acceleration); filtered: Eq. 4
    rate_hz: float = 500.0  # control rate, in Hz

    # Velocity loop: torque sum += kp*(v - v_ref) + ki*integral(v - v_ref) + kd*d/dt(v - v_ref)
    kp_vel_nms_per_m: float = 7.2502  # in N m per m/s
    ki_vel_nm_per_m: float = 1.7321  # in N m per m (integral of the velocity error is a distance)
    kd_vel_nms2_per_m: float = 0.0  # in N m per m/s^2
    i_vel_limit_nm: float = 12.0  # clamp of the velocity integrator's torque, in N m
    accel_limit_mps2: float = 0.75  # rate limit of the velocity reference, in m/s^2
    # Standstill bleed (ndob-pitchref only): while the host commands zero velocity, the velocity
    # integral decays with this time constant. The integral is a position state: after a climb it
    # holds the distance the robot lagged its reference and over-ran the stop, and walks the robot
    # back and forth to close it (0.28 m on the climb-stop scenario). Where the modulated
    # compensation holds the slope its torque is redundant (seed Section 3: "even the integral
    # function can be excluded"), so it is let go while standing. Not in pid and ndob: there the
    # integral is what holds the robot on a slope, and bleeding it rolls the robot back (measured,
    # docs/results.md "Stop in the middle of the climb"). 0: off (the integral is kept).
    standstill_bleed_tau_s: float = 1.0  # in s

    # Pitch loop: torque sum += kp*(theta - theta_ref) + kd*theta_rate + ki*integral(theta - theta_ref)
    kp_pitch_nm_per_rad: float = 43.4475  # in N m/rad
    kd_pitch_nms_per_rad: float = 6.0752  # in N m s/rad
    # A pitch integrator against a fixed reference fights the velocity integrator on a slope
    # (theta must settle at theta_eq there), so it is off by default.
    ki_pitch_nm_per_rads: float = 0.0  # in N m/(rad s)
    i_pitch_limit_nm: float = 5.0  # clamp of the pitch integrator's torque, in N m

    # Yaw-rate loop: torque difference T_R - T_L = kp*(r_ref - r) + ki*integral(r_ref - r) + kd*d/dt
    kp_yaw_nms_per_rad: float = 3.0  # in N m per rad/s
    # The yaw-rate integral is a heading hold, and a slope needs one: leaning forward across the
    # fall line, gravity turns the robot away from it (g3 = -mB g l sin(alpha) sin(psi) sin(ths),
    # a negative yaw stiffness of about 2 N m/rad on 15 deg). Without it (0) PID alone veers off a
    # 15 deg ramp, and drifts far off the line under a lateral weight as in the seed's Fig. 13.
    ki_yaw_nm_per_rad: float = 6.0  # in N m per rad
    kd_yaw_nms2_per_rad: float = 0.0  # in N m per rad/s^2
    i_yaw_limit_nm: float = 4.0  # clamp of the yaw integrator's torque, in N m

    derivative_cutoff_hz: float = 30.0  # first-order filter on differentiated errors, in Hz
    velocity_cutoff_hz: float = 25.0  # filter on the encoder-differenced wheel velocity, in Hz
    torque_limit_nm: float = 12.0  # saturation of each wheel's torque command, in N m

    # Disturbance observer
    observer_bandwidth_radps: float = 10.0  # y of Y = y M(0) (aux) or the Q cutoff (filtered), in rad/s
    accel_cutoff_hz: float = 20.0  # filtered-derivative accelerations of Eq. 4, in Hz

    # Real-time pitch reference (Eq. 12)
    theta_ref_rate_limit_rps: float = 3.0  # in rad/s
    theta_ref_limit_rad: float = 0.6  # |theta_ref| bound; the asin argument is clamped to sin of it, in rad
    # The pitch row's estimate d2^ enters theta_ref (Eq. 12) through a first-order low-pass of this
    # time constant (docs/model.md 7.6). 0 (the default): unfiltered, Eq. 12 as the paper states it.
    # Opt-in for a robot whose model is uncertain (a smaller true wheel radius, a higher COM):
    # 0.5 s with theta_ref_limit_rad = 0.45 halved the proposed controller's falls in the
    # model-error campaign (docs/campaign.md "Model error"), but it moves the paper's figures
    # (ramp-climb RMSE 0.039 -> 0.033 m/s) and the MuJoCo cross-check out of its 10 %. While the
    # host commands zero speed it passes unfiltered.
    theta_ref_pitch_row_tau_s: float = 0.0  # in s

    # Slip hold (firmware_py/slip.py, docs/worlds.md "Slip hold"): while the encoders' forward velocity
    # has gained on the accelerometer's by more than slip_threshold_mps, the wheels slip and the
    # observer's estimate is held (a slipping wheel reads as a huge disturbance). 0: off, the default
    # (its effect is measured in docs/worlds.md). Needs the IMU's accelerations (ImuAccel).
    slip_threshold_mps: float = 0.0  # in m/s
    slip_hold_s: float = 0.1  # slip stays declared this long after it was last seen, in s
    slip_leak_s: float = 0.3  # leak time constant of the slip integral (forgets bias and scale errors), in s
    slip_imu_height_m: float = 0.10  # the accelerometer above the axle along the body axis, in m
    # the estimate goes back to its value this long before slip was declared (the observer has begun
    # to read the slip as a disturbance by the time the test fires), in s
    slip_rollback_s: float = 0.05

    tip_over_rad: float = 0.8  # |pitch| beyond this is a fall: torque off, in rad
    encoder_counts_per_rev: int = 16384  # encoder resolution (for reference; inputs are in rad)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ParamError(f"ControllerParams.mode: must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.observer not in OBSERVERS:
            raise ParamError(f"ControllerParams.observer: must be one of {', '.join(OBSERVERS)}, got {self.observer!r}")
        _check(self, CONTROLLER_RANGES)
        # Filters are discretised at the control rate: keep their cutoffs below Nyquist.
        nyq = self.rate_hz / 2.0
        for name in ("derivative_cutoff_hz", "velocity_cutoff_hz", "accel_cutoff_hz"):
            if getattr(self, name) >= nyq:
                raise ParamError(
                    f"ControllerParams.{name}: must be below the Nyquist rate {nyq:g} Hz at rate_hz="
                    f"{self.rate_hz:g}, got {getattr(self, name)!r}"
                )
        if self.observer_bandwidth_radps / self.rate_hz > 0.5:
            raise ParamError(
                f"ControllerParams.observer_bandwidth_radps: must be at most rate_hz/2 = {self.rate_hz / 2:g}"
                f" rad/s for the fixed-step observer to be stable, got {self.observer_bandwidth_radps!r}"
            )

    @property
    def dt_s(self) -> float:
        """Control period, in s."""
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class SafetyParams:
    """Watchdogs, bounds and plausibility limits of the firmware loop (firmware_py.loop)."""

    max_missed_ticks: int = 5  # consecutive ticks a device's feedback may be missing (torques held), in ticks
    heartbeat_timeout_s: float = 0.35  # a device heartbeat older than this is a fault (10 Hz heartbeats), in s
    host_timeout_s: float = 0.5  # no valid DriveCmd for this long: references go to zero, in s
    max_speed_mps: float = 2.0  # |DriveCmd velocity| above this: the frame is ignored and counted, in m/s
    max_yaw_rate_rps: float = 2.0  # |DriveCmd yaw rate| above this: ignored and counted, in rad/s
    max_pitch_rad: float = 1.5  # |IMU pitch| above this is out of range: ignored and counted, in rad
    max_rate_rps: float = 8.0  # |IMU rate| above this is out of range (the frame's own limit), in rad/s
    max_wheel_rate_rps: float = 300.0  # |driver velocity| above this is out of range, in rad/s
    imu_stuck_ticks: int = 25  # identical IMU values this long while the gyro integrates > imu_stuck_rad
    imu_stuck_rad: float = 0.01  # in rad
    imu_jump_rad: float = 0.02  # |pitch step - gyro rate * dt| beyond this in one tick: a jump, in rad
    # one jump is enough: 0.02 rad is 7 sigma of the step noise of a 0.002 rad IMU pitch
    imu_jump_ticks: int = 1  # jumps within imu_jump_window ticks that make the IMU implausible
    imu_jump_window: int = 50  # in ticks
    encoder_window_ticks: int = 50  # window of the wheel-odometry vs gyro yaw check, in ticks
    encoder_mismatch_rad: float = 0.05  # |yaw from the wheels - yaw from the gyro| over the window, in rad
    # while the controller's slip hold (ControllerParams.slip_threshold_mps) declares wheel slip, the
    # wheels' odometry cannot match the gyro, and the encoder check skips its windows, for at most this
    # long in a row; a stuck encoder reads as slip for about 0.6 s (the slip integral leaks), then is
    # caught as before (docs/safety.md "Slip hold"). Without the slip hold nothing is skipped
    encoder_slip_pause_s: float = 2.0  # in s
    driver_torque_min_nm: float = 1.0  # commands above this must show up in MotorStatus torque, in N m
    driver_torque_frames: int = 4  # MotorStatus frames in a row below 20 % of the command: a dead driver
    # a torque command the kernel refuses (ENOBUFS: the CAN transmit queue is full) never reaches
    # its drive, which holds the last one it got; this many ticks in a row with a refused
    # command is a fault (the same budget as missed feedback: 10 ms at 500 Hz)
    max_refused_ticks: int = 5  # in ticks
    # ride-through: feedback (IMU or a drive) missing for up to this long is bridged by a prediction
    # (the nominal model integrated from the last estimate with the torques commanded, the observer
    # frozen); a device missing for longer than max(max_missed_ticks, ride_through_s * rate) ticks
    # trips. 0: no prediction, the last torques are held for max_missed_ticks (docs/safety.md)
    ride_through_s: float = 0.025  # in s
    # the largest pitch acceleration the IMU check allows between two samples: the trapezoid of the
    # gyro rates over a gap of T may miss the pitch step by up to this * T^2 / 4 (docs/safety.md)
    imu_pitch_accel_max_radps2: float = 110.0  # in rad/s^2
    # after start-up the host's Enable must be seen 0 before a 1 arms (robot file [host] enable = "edge")
    enable_edge: bool = False

    def __post_init__(self) -> None:
        _check(self, SAFETY_RANGES)
        if not isinstance(self.enable_edge, bool):
            raise ParamError(f"SafetyParams.enable_edge: must be True or False, got {self.enable_edge!r}")
