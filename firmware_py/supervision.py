"""Supervision of one tick: watchdogs, plausibility and the safety state machine.

What the loop hands over each tick is which fresh feedback frames it collected
(:class:`hal.protocol.Feedback` bits) and the devices' decoded fields; what comes back is the
state the tick runs in (``safety.state``) and the state before the host's flags were applied
(``was``), which tells the loop whether the controller starts afresh, holds or steps. Order:

1. feedback watchdogs: a device without a fresh frame for more than ``max_missed_ticks`` ticks in a
   row, or the ride-through budget ``ride_through_s`` where that is longer, trips (IMU first); a
   missing frame widens its E2E counter window;
2. every ``WALL_CHECK_TICKS`` ticks the wall-clock checks: the host's silence (references to zero,
   the robot keeps balancing) and the devices' heartbeats (a dead device trips);
3. the host's enable / e-stop / fault-reset flags go to the state machine;
4. while BALANCING, plausibility: the IMU (pitch steps the gyro does not explain, frozen values),
   the encoders against the gyro's yaw, a drive reporting a watchdog trip or a fault.

The drives' measured torque is checked as their status frames arrive (:meth:`drive_status`).
Nothing here allocates; the counters are ints, the monitors have fixed state.
"""

from __future__ import annotations

import time

from hal.protocol import DriveState, Feedback

from . import safety as S
from .monitor import EncoderMonitor, ImuMonitor, TorqueMonitor
from .params import SafetyParams

WALL_CHECK_TICKS = 5  # host and heartbeat timeouts are checked every 5 ticks (10 ms at 500 Hz)
#: READY: how long a drive's feedback may be missing (torque off) before FEEDBACK_TIMEOUT, s: long
#: enough to see RATE_GAPS gaps of a 100 ms encoder rate, so a feedback too slow for the loop is
#: measured and named (REFUSED_FEEDBACK_RATE) rather than timed out
READY_FEEDBACK_S = 0.6
#: READY: a cyclic feedback's rate is judged on the median of this many gaps between its fresh
#: frames, in ticks (a median: one late frame, a stall of the machine or a loss leaves it alone;
#: an encoder rate of 10 ms at 500 Hz makes every gap 5)
RATE_GAPS = 5
#: Supervisor.refusal: the firmware will not arm (FAULT BAD_CONFIG), and why
REFUSED_NONE, REFUSED_FEEDBACK_RATE, REFUSED_READBACK = 0, 1, 2
FB_R, FB_L, FB_IMU, FB_ALL = int(Feedback.MOTOR_R), int(Feedback.MOTOR_L), int(Feedback.IMU), int(Feedback.ALL)
DRIVE_TRIPPED = int(DriveState.WATCHDOG_TRIPPED)  # and above (FAULT): the drive is not applying torque
_perf = time.perf_counter


class Supervisor:
    """Watchdogs, plausibility checks and the safety state machine ``safety`` of one firmware."""

    __slots__ = (
        "sp",
        "safety",
        "drv_r",
        "drv_l",
        "imu",
        "host",
        "hb_seen",
        "max_missed",
        "ride_through_ticks",
        "imu_monitor",
        "enc_monitor",
        "tq_r",
        "tq_l",
        "miss_r",
        "miss_l",
        "miss_imu",
        "missed_feedback",
        "consecutive_missed",
        "imu_gap",
        "enc_gap",
        "imu_wheels",
        "imu_wheels_primed",
        "imu_new",
        "host_seen_tick",
        "host_lost",
        "host_timeout_ticks",
        "host_timeouts",
        "heartbeat_timeouts",
        "wall_check",
        "slipping",
        "slip_pause_ticks",
        "slip_pause_left",
        "slip_skipped_ticks",
        "arm_request",
        "ready_miss_ticks",
        "need_r",
        "need_l",
        "gaps_r",
        "gaps_l",
        "ngap_r",
        "ngap_l",
        "rate_ok_r",
        "rate_ok_l",
        "refusal",
        "refusal_side",
        "refusal_ticks",
    )

    def __init__(
        self,
        sp: SafetyParams,
        drv_r,
        drv_l,
        imu,
        host,
        hb_seen: dict,
        period_s: float,
        r_wheel_m: float,
        d_track_m: float,
        rate_hz: float,
    ) -> None:
        self.sp = sp
        self.safety = S.SafetyStateMachine(sp.enable_edge)
        self.drv_r, self.drv_l, self.imu, self.host = drv_r, drv_l, imu, host
        self.hb_seen = hb_seen  # device name -> perf_counter time of its last heartbeat (the loop writes it)
        #: ticks a device's feedback may be missing in a row: the ride-through budget (ticks bridged
        #: by a prediction) where it is longer than max_missed_ticks
        self.ride_through_ticks = int(sp.ride_through_s * rate_hz + 1e-9)
        self.max_missed = max(sp.max_missed_ticks, self.ride_through_ticks)
        self.imu_monitor = ImuMonitor(sp, period_s)
        self.enc_monitor = EncoderMonitor(sp, r_wheel_m, d_track_m, period_s)
        #: the controller declared wheel slip at its last step (the loop sets it; firmware_py/slip.py):
        #: the encoder check skips its windows, at most slip_pause_ticks in a row
        self.slipping = False
        self.slip_pause_ticks = int(sp.encoder_slip_pause_s * rate_hz + 1e-9)
        self.slip_pause_left = self.slip_pause_ticks
        self.slip_skipped_ticks = 0  # ticks the encoder check skipped for slip (not reset)
        self.tq_r = TorqueMonitor(sp)
        self.tq_l = TorqueMonitor(sp)
        self.miss_r = self.miss_l = self.miss_imu = 0
        self.missed_feedback = 0
        self.consecutive_missed = 0
        self.imu_gap = self.enc_gap = 1
        self.imu_wheels = 0.0  # both wheels' angle sum at the IMU monitor's last sample, in rad
        self.imu_wheels_primed = False
        #: the IMU's feedback of this tick is a new sample (always, on CAN; a serial IMU's last sample
        #: is held for a few ticks, and the plausibility monitor must see it once)
        self.imu_new = True
        self.host_seen_tick = -1
        self.host_lost = False
        self.host_timeout_ticks = int(round(sp.host_timeout_s * rate_hz))
        self.host_timeouts = 0
        self.heartbeat_timeouts = 0
        self.wall_check = 0
        #: the host's enable is accepted in READY: the drives arm (the loop's send_commands); in
        #: every state but this and BALANCING they are held disarmed
        self.arm_request = False
        #: READY: a drive's feedback may be missing this long before FEEDBACK_TIMEOUT (torque is off:
        #: time to measure a cyclic feedback's rate, READY_FEEDBACK_S); BALANCING: max_missed
        self.ready_miss_ticks = max(self.max_missed, int(READY_FEEDBACK_S * rate_hz))
        #: a drive whose feedback is cyclic (an ODrive's estimates, on its own clock) has its rate
        #: measured in READY before it may be armed: the last RATE_GAPS gaps between its fresh
        #: frames (ticks; -1: before the first frame); a feedback that answers each Sync or each
        #: command (twip, CubeMars) has the loop's rate by construction
        self.need_r = drv_r.feedback_cyclic
        self.need_l = drv_l.feedback_cyclic
        self.gaps_r = [0] * RATE_GAPS
        self.gaps_l = [0] * RATE_GAPS
        self.ngap_r = self.ngap_l = -1
        #: the drive's feedback rate fits the loop (a median gap of one tick): only then may it be
        #: armed (a rate that does not fit is refused, the drive never armed)
        self.rate_ok_r = not self.need_r
        self.rate_ok_l = not self.need_l
        #: why the firmware refused to arm (REFUSED_*; 0: it did not), which drive (0 R, 1 L) and
        #: the figure (the feedback's period in ticks, or the control mode read back)
        self.refusal = REFUSED_NONE
        self.refusal_side = -1
        self.refusal_ticks = 0

    def host_seen(self, tick: int) -> None:
        """A valid DriveCmd arrived during ``tick``."""
        self.host_seen_tick = tick
        self.host_lost = False

    def skipped(self, ticks: int) -> None:
        """Ticks that could not start on time: the next samples are further apart."""
        self.imu_gap += ticks
        self.enc_gap += ticks

    def drive_status(self, monitor: TorqueMonitor, commanded_nm: float, measured_nm: float) -> None:
        """A drive's status frame: while BALANCING, a drive whose measured torque stays far below
        the command trips."""
        sm = self.safety
        if sm.state == S.BALANCING and monitor.update(commanded_nm, measured_nm):
            sm.trip(S.F_DRIVER_NO_TORQUE)

    def supervise(self, got: int, tick: int) -> int:
        """Supervise tick ``tick`` whose fresh feedback is ``got`` (Feedback bits); returns the
        state before the host's flags were applied (the loop's controller reset / hold decision)."""
        sm = self.safety
        mx = self.max_missed
        ready = sm.state == S.READY
        # a drive's fresh feedback; in READY, until its rate is known, its gap since the last one
        # (miss + 1 ticks) is measured: the loop needs one every tick
        if got & FB_R:
            if ready and not self.rate_ok_r:
                self._rate(0, self.miss_r + 1)
            self.miss_r = 0
        else:
            self.miss_r += 1
        if got & FB_L:
            if ready and not self.rate_ok_l:
                self._rate(1, self.miss_l + 1)
            self.miss_l = 0
        else:
            self.miss_l += 1
        self.miss_imu = 0 if got & FB_IMU else self.miss_imu + 1
        if ready and (self.drv_r.refused or self.drv_l.refused):
            self.refuse(REFUSED_READBACK, 0 if self.drv_r.refused else 1)
        if got != FB_ALL:
            self.missed_feedback += 1
            self.consecutive_missed += 1
            # an expected cycle without a frame widens the E2E counter window (Profile 1's
            # MaxDeltaCounter), so the frame after a loss is OK_SOME_LOST, not a sequence error
            if not got & FB_R:
                self.drv_r.missed_tick()
            if not got & FB_L:
                self.drv_l.missed_tick()
            if not got & FB_IMU:
                self.imu.checker.timeout_tick()
            lim = self.ready_miss_ticks if ready else mx
            if self.miss_imu > mx:
                sm.trip(S.F_IMU_TIMEOUT)
            elif self.miss_r > lim or self.miss_l > lim:
                sm.trip(S.F_FEEDBACK_TIMEOUT)
        else:
            self.consecutive_missed = 0
        h = self.host
        self.wall_check -= 1
        if self.wall_check <= 0:
            self.wall_check = WALL_CHECK_TICKS
            self._wall_checks(tick)
        was = sm.state
        # READY -> BALANCING only with fresh devices: this tick's feedback complete, both drives
        # armed (an ODrive in CLOSED_LOOP_CONTROL per its heartbeat; the twip drive always is) and
        # every heartbeat recent; the host's enable waits for them
        enable = h.enable and (sm.state != S.READY or self._devices_fresh(got))
        sm.host(enable, h.estop, h.fault_reset)
        self.arm_request = (
            sm.state == S.READY
            and h.enable
            and not h.estop
            and sm.enable_low_seen
            and self.rate_ok_r
            and self.rate_ok_l
        )
        if sm.state != S.BALANCING:
            return was
        if was != S.BALANCING:
            # BALANCING (re)starts: the monitors start from this tick's samples, never from those
            # of an earlier BALANCING (a robot re-enabled after READY or a reset has moved since)
            self.reset_monitors()
        # plausibility, while BALANCING (inline: this runs every tick)
        m, r, l = self.imu, self.drv_r, self.drv_l
        if got & FB_IMU and self.imu_new:
            # the wheels' step since the last IMU sample (both wheels, rad), not their angle from
            # the start: the frozen-IMU check must not depend on how far the robot has travelled
            wheels = r.position_rad + l.position_rad
            step = wheels - self.imu_wheels if self.imu_wheels_primed else 0.0
            self.imu_wheels = wheels
            self.imu_wheels_primed = True
            if self.imu_monitor.update(m.pitch_rad, m.pitch_rate_rps, m.yaw_rate_rps, step, self.imu_gap):
                sm.trip(S.F_IMU_IMPLAUSIBLE)
            self.imu_gap = 1
        else:
            self.imu_gap += 1
        if got == FB_ALL:
            if self.slipping and self.slip_pause_left > 0:
                self.slip_pause_left -= 1
                self.slip_skipped_ticks += 1
                self.enc_monitor.restart(r.position_rad, l.position_rad)
            else:
                if not self.slipping:
                    self.slip_pause_left = self.slip_pause_ticks
                if self.enc_monitor.update(r.position_rad, l.position_rad, m.yaw_rate_rps, self.enc_gap):
                    sm.trip(S.F_ENCODER_IMPLAUSIBLE)
            self.enc_gap = 1
        else:
            self.enc_gap += 1
        if (r.state >= DRIVE_TRIPPED and self.miss_r == 0) or (l.state >= DRIVE_TRIPPED and self.miss_l == 0):
            if was == S.BALANCING:  # drive reports watchdog trip or fault while we command it
                sm.trip(S.F_DRIVER_FAULT)
        return was

    def _devices_fresh(self, got: int) -> bool:
        """May READY arm: this tick's feedback complete, both drives armed, every heartbeat recent."""
        if got != FB_ALL or not (self.drv_r.armed and self.drv_l.armed):
            return False
        if not (self.rate_ok_r and self.rate_ok_l):
            return False  # a cyclic feedback's rate not known yet
        hb_old = _perf() - self.sp.heartbeat_timeout_s
        seen = self.hb_seen
        return seen["DRV_R"] >= hb_old and seen["DRV_L"] >= hb_old and seen["IMU"] >= hb_old

    def _rate(self, side: int, gap: int) -> None:
        """READY: a fresh feedback of drive ``side`` ``gap`` ticks after the last; once RATE_GAPS
        gaps are in, their median decides: one tick, the rate fits (``rate_ok_*``); more, the
        firmware refuses to arm, the median named. Runs only until the rate is known."""
        if side == 0:
            cyclic, gaps, n = self.need_r, self.gaps_r, self.ngap_r
        else:
            cyclic, gaps, n = self.need_l, self.gaps_l, self.ngap_l
        if not cyclic:
            n = RATE_GAPS  # answers each Sync or command: nothing to measure
        elif n < 0:
            n = 0  # the first frame: the gaps start from it
        else:
            gaps[n] = gap
            n += 1
        if side == 0:
            self.ngap_r = n
        else:
            self.ngap_l = n
        if n < RATE_GAPS:
            return
        median = 1 if not cyclic else 0
        if cyclic:
            # the median of RATE_GAPS ints without sorting (nothing allocated): the smallest gap
            # that at least half of them do not exceed
            for g in gaps:
                below = 0
                for h in gaps:
                    if h <= g:
                        below += 1
                if below * 2 > RATE_GAPS and (median == 0 or g < median):
                    median = g
        if median <= 1:
            if side == 0:
                self.rate_ok_r = True
            else:
                self.rate_ok_l = True
        else:
            self.refusal_ticks = median
            self.refuse(REFUSED_FEEDBACK_RATE, side)

    def refuse(self, why: int, side: int) -> None:
        """Refuse to arm (FAULT BAD_CONFIG, latched): ``why`` a REFUSED_* code, ``side`` 0 (R) or 1 (L).
        The loop's status names it (``refusal``) from these numbers."""
        if self.safety.state == S.FAULT:
            return
        self.refusal = why
        self.refusal_side = side
        if why == REFUSED_READBACK:
            d = self.drv_r if side == 0 else self.drv_l
            self.refusal_ticks = d.mode_read
        self.safety.trip(S.F_BAD_CONFIG)

    def _wall_checks(self, tick: int) -> None:
        sm = self.safety
        # the host's silence is counted in ticks (control time: the same in lockstep and in real
        # time); the references go to zero and the robot keeps balancing
        if self.host_seen_tick >= 0 and tick - self.host_seen_tick > self.host_timeout_ticks:
            if not self.host_lost:
                self.host_lost = True
                self.host_timeouts += 1
            self.host.stop()
        hb_old = _perf() - self.sp.heartbeat_timeout_s
        seen = self.hb_seen
        if seen["DRV_R"] < hb_old or seen["DRV_L"] < hb_old or seen["IMU"] < hb_old:
            if sm.state == S.READY or sm.state == S.BALANCING:
                self.heartbeat_timeouts += 1
                sm.trip(S.F_HEARTBEAT_TIMEOUT)

    def reset_monitors(self) -> None:
        """BALANCING (re)starts: the monitors start from the next samples."""
        self.imu_monitor.reset()
        self.imu_wheels_primed = False
        self.enc_monitor.reset()
        self.slipping = False
        self.slip_pause_left = self.slip_pause_ticks
        self.tq_r.reset()
        self.tq_l.reset()
