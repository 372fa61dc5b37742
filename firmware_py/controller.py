"""The balancing controller: nominal PID + disturbance observer + compensation, one step at a time.

Pure: numbers in, numbers out; no I/O, clock or threads. ``step()`` creates nothing that outlives
it (all state preallocated here, ``__slots__`` everywhere), so it runs unchanged in the
fixed-rate CAN loop and in one-process simulation.

Modes (the seed's three cases), one shared nominal PID, only the compensation differs:
- ``pid``: nominal loops alone, theta_ref = 0;
- ``ndob``: + conventional compensation tau_c = -B+ D^ (Eq. 6), theta_ref = 0;
- ``ndob-pitchref``: + modulated compensation -B~^-1 D^ and the real-time theta_ref (Eq. 10-12).
The observer runs in every mode, so its estimates are reported even where they are not used.
"""

from __future__ import annotations

import math

from .compensation import ConventionalCompensation, ModulatedCompensation
from .estimator import StateEstimator
from .filters import RateLimiter
from .model import NominalModel
from .observer import AuxNdob, FilteredNdob
from .params import MODES, ControllerParams, ParamError, RobotParams
from .pid import Pid
from .slip import SlipDetector

MODE_PID, MODE_NDOB, MODE_PITCHREF = 0, 1, 2  # checked against the DBC (firmware_py/loop.py)

#: a host velocity command below this, in m/s, is a standstill (``standstill_bleed_tau_s``)
STOP_CMD_MPS = 0.005
STOP_CMD_NEG_MPS = -STOP_CMD_MPS


class Controller:
    __slots__ = (
        "params",
        "robot",
        "mode_id",
        "limit",
        "tip_over",
        "model",
        "estimator",
        "observer",
        "conventional",
        "modulated",
        "v_ref_limiter",
        "pid_vel",
        "pid_pitch",
        "pid_yaw",
        "bleed_keep",
        "slip",
        "slip_hist",
        "slip_hist_i",
        # Outputs of the last step
        "torque_r_nm",
        "torque_l_nm",
        "comp_r_nm",
        "comp_l_nm",
        "theta_ref_rad",
        "d1",
        "d2",
        "d3",
        "v_ref_mps",
        "saturated",
        "tipped",
        "input_fault",
        "steps",
        "slipping",  # slip declared this step (firmware_py/slip.py): the observer's estimate was held
        "observer_frozen",  # True: step() leaves the observer as it is (a predicted tick, firmware_py/predictor.py)
    )

    def __init__(self, params: ControllerParams | None = None, robot: RobotParams | None = None) -> None:
        self.params = params = params or ControllerParams()
        self.robot = robot = robot or RobotParams()
        dt = params.dt_s
        self.mode_id = MODES.index(params.mode)
        self.limit = params.torque_limit_nm
        self.tip_over = params.tip_over_rad
        self.model = NominalModel(robot)
        self.estimator = StateEstimator(robot.r_wheel_m, dt, params.velocity_cutoff_hz)
        self.observer: AuxNdob | FilteredNdob
        if params.observer == "aux":
            self.observer = AuxNdob(self.model, params.observer_bandwidth_radps, dt)
        else:
            self.observer = FilteredNdob(self.model, params.observer_bandwidth_radps, params.accel_cutoff_hz, dt)
        self.conventional = ConventionalCompensation(robot)
        self.modulated = ModulatedCompensation(
            robot,
            params.theta_ref_limit_rad,
            params.theta_ref_rate_limit_rps,
            dt,
            params.theta_ref_pitch_row_tau_s,
        )
        self.v_ref_limiter = RateLimiter(params.accel_limit_mps2, dt)
        fc = params.derivative_cutoff_hz
        self.pid_vel = Pid(
            params.kp_vel_nms_per_m, params.ki_vel_nm_per_m, params.kd_vel_nms2_per_m, dt, params.i_vel_limit_nm, fc
        )
        self.pid_pitch = Pid(
            params.kp_pitch_nm_per_rad,
            params.ki_pitch_nm_per_rads,
            params.kd_pitch_nms_per_rad,
            dt,
            params.i_pitch_limit_nm,
            fc,
        )
        self.pid_yaw = Pid(
            params.kp_yaw_nms_per_rad,
            params.ki_yaw_nm_per_rad,
            params.kd_yaw_nms2_per_rad,
            dt,
            params.i_yaw_limit_nm,
            fc,
        )
        tau = params.standstill_bleed_tau_s
        # per tick, the part of the velocity integral kept while standing: exp(-dt / tau)
        self.bleed_keep = math.exp(-dt / tau) if tau > 0.0 else 1.0
        #: the slip detector (ControllerParams.slip_threshold_mps > 0), else None
        self.slip = (
            SlipDetector(
                params.slip_threshold_mps,
                params.slip_hold_s,
                params.slip_leak_s,
                params.slip_imu_height_m,
                robot.g_mps2,
                dt,
            )
            if params.slip_threshold_mps > 0.0
            else None
        )
        #: the estimates of the last slip_rollback_s (3 floats a tick, a ring): slip rolls the estimate
        #: back to the oldest, from before the observer began to read the slip as a disturbance
        self.slip_hist = [0.0] * (3 * max(1, int(round(params.slip_rollback_s / dt))))
        self.slip_hist_i = 0
        self.reset()

    @property
    def mode(self) -> str:
        return MODES[self.mode_id]

    def set_mode(self, mode: str) -> None:
        """Switch the compensation mode (the nominal loops keep their state)."""
        if mode not in MODES:
            raise ParamError(f"mode: must be one of {', '.join(MODES)}, got {mode!r}")
        self.mode_id = MODES.index(mode)

    def reset(self) -> None:
        """Back to the initial state: integrators, filters, observer and references cleared."""
        self.estimator.reset()
        self.observer.reset()
        self.conventional.reset()
        self.modulated.reset()
        self.v_ref_limiter.reset(0.0)
        self.pid_vel.reset()
        self.pid_pitch.reset()
        self.pid_yaw.reset()
        self.torque_r_nm = self.torque_l_nm = 0.0
        self.comp_r_nm = self.comp_l_nm = 0.0
        self.theta_ref_rad = 0.0
        self.d1 = self.d2 = self.d3 = 0.0
        self.v_ref_mps = 0.0
        self.saturated = False
        self.tipped = False
        self.input_fault = False
        self.observer_frozen = False
        self.slipping = False
        if self.slip is not None:
            self.slip.reset()
        h = self.slip_hist
        for i in range(len(h)):
            h[i] = 0.0
        self.slip_hist_i = 0
        self.steps = 0

    def accel_sample(self, acc_x_mps2: float) -> None:
        """The IMU's newest specific force along the body's x axis, in m/s^2 (``ImuAccel_AccX``), for
        the slip detector; ignored where it is off."""
        sd = self.slip
        if sd is not None:
            sd.accel(acc_x_mps2)

    def hold(self, periods: int = 1) -> None:
        """Control periods without a step (feedback lost, or ticks skipped after a stall): the
        outputs stay as they are (the caller re-sends the last torques), and the next step's
        encoder rate spans the longer interval."""
        self.estimator.gap += periods

    def _zero(self) -> None:
        self.torque_r_nm = self.torque_l_nm = 0.0
        self.comp_r_nm = self.comp_l_nm = 0.0

    def step(
        self,
        pitch_rad: float,
        pitch_rate_rps: float,
        yaw_rate_rps: float,
        wheel_r_rad: float,
        wheel_l_rad: float,
        v_ref_mps: float,
        yaw_rate_ref_rps: float,
    ) -> None:
        """One control period. Outputs: ``torque_r_nm``, ``torque_l_nm`` and the rest.

        pitch in rad from the gravity vertical, rates in rad/s, wheel angles in rad relative to
        the body (unwrapped), references in m/s and rad/s. A non-finite input or a tip-over
        gives zero torque and sets ``input_fault`` / ``tipped``; the safety layer latches them.
        """
        self.steps += 1
        # all seven finite, in one test: a NaN or an infinity anywhere makes the sum NaN or
        # infinite, and s - s is then NaN (never 0.0); finite inputs (range-checked by the HAL,
        # far below 1e308) cannot overflow the sum
        s = pitch_rad + pitch_rate_rps + yaw_rate_rps + wheel_r_rad + wheel_l_rad + v_ref_mps + yaw_rate_ref_rps
        if s - s != 0.0:
            self.input_fault = True
            self._zero()
            return
        est = self.estimator
        est.update(pitch_rad, pitch_rate_rps, yaw_rate_rps, wheel_r_rad, wheel_l_rad)
        theta = est.theta_rad
        thd = est.theta_rate_rps
        psid = est.yaw_rate_rps
        v = est.v_mps

        # The observer sees the torque that acted over the last period; a slipping wheel's
        # velocity is no evidence of a disturbance, so through slip the estimate is held.
        obs = self.observer
        sd = self.slip
        if sd is None:
            slipping = False
            if not self.observer_frozen:
                obs.update(theta, v, thd, psid, self.torque_r_nm, self.torque_l_nm)
        else:
            slipping = sd.update(v, theta, thd)
            hist = self.slip_hist
            i = self.slip_hist_i  # the oldest entry, overwritten below
            if slipping:
                if not self.slipping:  # onset: back to the estimate of slip_rollback_s ago
                    obs.restore(hist[i], hist[i + 1], hist[i + 2])
                obs.hold(theta, v, thd, psid)
            else:
                if not self.observer_frozen:
                    obs.update(theta, v, thd, psid, self.torque_r_nm, self.torque_l_nm)
                hist[i] = obs.d1
                hist[i + 1] = obs.d2
                hist[i + 2] = obs.d3
                i += 3
                self.slip_hist_i = 0 if i >= len(hist) else i
        self.slipping = slipping
        d1, d2, d3 = obs.d1, obs.d2, obs.d3
        self.d1, self.d2, self.d3 = d1, d2, d3

        mode = self.mode_id
        standing = STOP_CMD_NEG_MPS < v_ref_mps < STOP_CMD_MPS
        comp: ModulatedCompensation | ConventionalCompensation
        if mode == MODE_PITCHREF:
            comp = self.modulated
            comp.update(d1, d2, d3, standing)
            comp_r, comp_l, theta_ref = comp.tau_r, comp.tau_l, comp.theta_ref
        elif mode == MODE_NDOB:
            comp = self.conventional
            comp.update(d1, d2, d3)
            comp_r, comp_l, theta_ref = comp.tau_r, comp.tau_l, 0.0
        else:
            comp_r = comp_l = theta_ref = 0.0
        self.theta_ref_rad = theta_ref

        v_ref = self.v_ref_limiter.update(v_ref_mps)
        self.v_ref_mps = v_ref
        # through slip the velocity loop pauses (no error, its integral held): on the wheels' velocity
        # it would answer their spin-up with more torque, and on the body's (the encoders' less the
        # slip) it asks for an acceleration the ground cannot give (docs/worlds.md "Slip hold")
        e_v = 0.0 if slipping else v - v_ref
        e_th = theta - theta_ref
        e_psi = yaw_rate_ref_rps - psid
        pv, pp, py = self.pid_vel, self.pid_pitch, self.pid_yaw
        # Standstill bleed (ControllerParams.standstill_bleed_tau_s): while the host commands
        # zero, the velocity integral (a position error) decays; the observer holds the slope.
        keep = self.bleed_keep if mode == MODE_PITCHREF and standing else 1.0
        iv, ip, iy = pv.integral, pp.integral, py.integral
        u_long = pv.update(e_v, slipping, keep) + pp.update_with_rate(e_th, thd)
        u_psi = py.update(e_psi)

        # Eq. 13 mixing, then the compensation
        t_r = 0.5 * (u_long + u_psi) + comp_r
        t_l = 0.5 * (u_long - u_psi) + comp_l
        lim = self.limit
        sr = t_r if -lim <= t_r <= lim else (lim if t_r > lim else -lim)
        sl = t_l if -lim <= t_l <= lim else (lim if t_l > lim else -lim)
        ex_r = t_r - sr
        ex_l = t_l - sl
        if ex_r != 0.0 or ex_l != 0.0:
            # Clamping anti-windup: undo this step's integration where it pushed further
            # into the saturation.
            self.saturated = True
            ex_long = ex_r + ex_l
            if ex_long * e_v > 0.0:
                pv.integral = iv
            if ex_long * e_th > 0.0:
                pp.integral = ip
            if (ex_r - ex_l) * e_psi > 0.0:
                py.integral = iy
        else:
            self.saturated = False

        if theta > self.tip_over or theta < -self.tip_over:
            self.tipped = True
        if self.tipped:
            self._zero()
            return
        self.torque_r_nm = sr
        self.torque_l_nm = sl
        self.comp_r_nm = comp_r
        self.comp_l_nm = comp_l

    @property
    def v_est_mps(self) -> float:
        return self.estimator.v_mps

    @property
    def asin_clamp_count(self) -> int:
        return self.modulated.clamp_count
