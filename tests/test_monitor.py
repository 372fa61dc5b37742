"""The plausibility monitors (firmware_py/monitor.py), each on its own and through the supervisor:
the cases that must trip and the cases that must not.

- the frozen-IMU check reads the wheels' step since the last sample, not their angle from the start
  (a far-travelled robot whose IMU repeats a value does not trip; a moving one does);
- the jump check's bound widens with the gap (imu_pitch_accel_max_radps2 T^2 / 4): a firmware
  paused for 150 ms in real time is no IMU jump, a real jump after the same stall still is.
"""

import math

import can
import pytest

from firmware_py import loop as fw_loop
from firmware_py import safety as S
from firmware_py.controller import Controller
from firmware_py.loop import FirmwareLoop
from firmware_py.monitor import EncoderMonitor, ImuMonitor, TorqueMonitor
from firmware_py.params import ControllerParams, SafetyParams
from hal.codec import CodecSet
from hal.e2e import E2EProtector
from hal.protocol import Feedback

CODECS = CodecSet.from_dbc()
DT = 0.002
SP = SafetyParams()


class NullBus:
    def send(self, msg, timeout=None):
        return True

    def recv(self, timeout=None):
        return None


def balancing_loop(**safety):
    loop = FirmwareLoop(NullBus(), Controller(ControllerParams(mode="pid")), CODECS, safety=SafetyParams(**safety))
    loop.safety.boot_done()
    loop.safety.devices_seen()
    loop.hb_seen.update({n: 1e18 for n in loop.hb_seen})  # heartbeats fresh: this test is about values
    loop.host.enable = True
    return loop


def tick(loop, k, pitch, rate, yaw, wheel_r, wheel_l):
    loop.tick = k
    m = loop.imu
    m.pitch_rad, m.pitch_rate_rps, m.yaw_rate_rps = pitch, rate, yaw
    loop.drv_r.position_rad, loop.drv_l.position_rad = wheel_r, wheel_l
    loop.decide(Feedback.ALL)
    loop.send_commands(k)


# -- the frozen-IMU check reads the wheel step ------------------------------------------------------
@pytest.mark.parametrize("start_rad", [0.0, 500.0])
def test_repeating_imu_on_a_standing_robot_does_not_trip_however_far_it_travelled(start_rad):
    """500 rad of wheel angle is 64 m from the start: the robot stands, its IMU repeats one value
    for 60 samples (a quiet sensor at rest). Before the fix the check summed the wheels' absolute
    angles as if they were steps (1000 rad a sample) and tripped after imu_stuck_ticks."""
    loop = balancing_loop()
    for k in range(60):
        tick(loop, k, 0.01, 0.0, 0.0, start_rad, start_rad)
    assert loop.safety.state == S.BALANCING, S.FAULT_NAMES[loop.safety.fault]
    assert loop.sup.imu_monitor.stuck_count == 0


@pytest.mark.parametrize("start_rad", [0.0, 500.0])
def test_frozen_imu_on_a_moving_robot_trips(start_rad):
    """The wheels turn 0.01 rad a tick each (0.6 m/s), the IMU is frozen bit for bit: IMU implausible
    after imu_stuck_ticks samples, wherever the robot started."""
    loop = balancing_loop()
    for k in range(60):
        tick(loop, k, 0.01, 0.0, 0.0, start_rad + 0.01 * k, start_rad + 0.01 * k)
        if loop.safety.state != S.BALANCING:
            break
    assert loop.safety.state == S.FAULT and loop.safety.fault == S.F_IMU_IMPLAUSIBLE
    assert SP.imu_stuck_ticks <= k <= SP.imu_stuck_ticks + 1
    assert loop.sup.imu_monitor.stuck_count == 1


def test_wheel_step_restarts_with_balancing():
    """After a FAULT and a reset the first sample has no step (the wheels moved meanwhile)."""
    loop = balancing_loop()
    tick(loop, 0, 0.01, 0.0, 0.0, 0.0, 0.0)
    loop.sup.reset_monitors()
    loop.sup.imu_monitor.primed = True  # primed: a step would be counted if it were taken
    for k in range(1, 40):
        tick(loop, k, 0.01, 0.0, 0.0, 300.0, 300.0)
    assert loop.safety.state == S.BALANCING


# -- ImuMonitor on its own ---------------------------------------------------------------------------
def test_imu_monitor_consistent_motion_does_not_trip():
    m = ImuMonitor(SP, DT)
    for k in range(2000):
        t = k * DT
        assert not m.update(0.1 * math.sin(5 * t), 0.5 * math.cos(5 * t), 0.0, 0.0, 1)
    assert m.jump_count == 0 and m.stuck_count == 0


def test_imu_monitor_jump_trips():
    m = ImuMonitor(SP, DT)
    for _ in range(10):
        m.update(0.02, 0.0, 0.0, 0.0, 1)
    assert not m.implausible
    assert m.update(0.02 + 1.5 * SP.imu_jump_rad, 0.0, 0.0, 0.0, 1)
    assert m.jump_count == 1


def test_imu_monitor_step_below_the_noise_bound_does_not_trip():
    m = ImuMonitor(SP, DT)
    for k in range(100):
        assert not m.update(0.02 + (0.8 * SP.imu_jump_rad if k % 2 else 0.0), 0.0, 0.0, 0.0, 1)


def test_imu_monitor_gap_widens_the_bound_by_accel_t_squared_over_four():
    """A step of 0.3 rad the gyro's trapezoid does not explain: a jump after one period, within
    the bound after 150 ms (0.02 + 110 * 0.15^2 / 4 = 0.64 rad), a jump again beyond it."""
    periods = 75
    bound = SP.imu_jump_rad + SP.imu_pitch_accel_max_radps2 * (periods * DT) ** 2 / 4
    for step, gap, trips in ((0.3, 1, True), (0.3, periods, False), (bound + 0.01, periods, True)):
        m = ImuMonitor(SP, DT)
        m.update(0.0, 0.0, 0.0, 0.0, 1)
        assert m.update(step, 0.0, 0.0, 0.0, gap) is trips, (step, gap)


def test_imu_monitor_frozen_with_gyro_rate_trips_and_quiet_gyro_does_not():
    m = ImuMonitor(SP, DT)
    for _ in range(SP.imu_stuck_ticks + 2):
        m.update(0.05, 0.5, 0.0, 0.0, 1)  # the gyro says 0.5 rad/s, the pitch never moves
    assert m.implausible and m.stuck_count >= 1
    m = ImuMonitor(SP, DT)
    for _ in range(200):
        assert not m.update(0.05, 0.0, 0.0, 0.0, 1)


# -- EncoderMonitor ----------------------------------------------------------------------------------
R, D = 0.127, 0.47


def test_encoder_monitor_agreeing_yaw_does_not_trip():
    m = EncoderMonitor(SP, R, D, DT)
    yaw_rate = 0.5
    dphi = yaw_rate * DT * D / R / 2  # each wheel's share of the yaw per tick
    for k in range(500):
        assert not m.update(k * dphi, -k * dphi, yaw_rate, 1)


def test_encoder_monitor_stuck_wheel_trips():
    m = EncoderMonitor(SP, R, D, DT)
    for k in range(200):
        m.update(0.0, 0.02 * k, 0.0, 1)  # the right encoder stuck, the left turns, no gyro yaw
    assert m.implausible and m.mismatch_count >= 1


# -- TorqueMonitor -----------------------------------------------------------------------------------
def test_torque_monitor_dead_driver_trips_live_one_does_not():
    dead, live, small = TorqueMonitor(SP), TorqueMonitor(SP), TorqueMonitor(SP)
    for _ in range(SP.driver_torque_frames):
        dead.update(5.0, 0.1)
        live.update(5.0, 4.0)
        small.update(0.5 * SP.driver_torque_min_nm, 0.0)  # a command too small to judge
    assert dead.implausible and not live.implausible and not small.implausible


def test_torque_monitor_one_good_frame_restarts_the_count():
    m = TorqueMonitor(SP)
    for _ in range(5):
        for _ in range(SP.driver_torque_frames - 1):
            m.update(-5.0, 0.0)
        m.update(-5.0, -4.5)
    assert not m.implausible


# -- a firmware paused for 150 ms in real time ---------------------------------------------------------
class Clock:
    """perf_counter and sleep of the firmware loop, on a clock of the test's own: a stall is a
    jump of this clock, the same on every machine (nothing here depends on the host's speed)."""

    def __init__(self):
        self.t = 100.0

    def perf(self):
        return self.t

    def sleep(self, s):
        self.t += max(0.0, s)


class StallBus:
    """The devices of one firmware in real time: each Sync is answered at once with DriveCmd
    (enable), MotorFb_R/L and ImuMotion sampled at the Sync's time from the pitch trajectory
    ``pitch(t)``; the firmware stalls ``stall_s`` once, right after collecting tick ``stall_tick``."""

    def __init__(self, clock, pitch, rate, stall_tick, stall_s, bias=None):
        self.clock, self.pitch, self.rate = clock, pitch, rate
        self.stall_tick, self.stall_s = stall_tick, stall_s
        self.bias = bias or (lambda k: 0.0)
        self.queue = []
        self.prot = {n: E2EProtector(CODECS[n]) for n in ("MotorFb_R", "MotorFb_L", "ImuMotion", "DriveCmd")}
        self.id_sync = CODECS["Sync"].frame_id
        self.ticks = []
        self.stalled = False

    def _frame(self, name, *values):
        m = CODECS[name].encode(*values)
        if name in self.prot:
            self.prot[name].protect(m.data)
        return can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data), is_extended_id=False)

    def send(self, msg, timeout=None):
        if msg.arbitration_id == self.id_sync:
            k = CODECS["Sync"].decode(msg.data)[0]
            self.ticks.append(k)
            t = self.clock.t - 100.0
            self.queue += [
                self._frame("DriveCmd", 0, 0, 0, 1, 0, 0.0, 0.0, 0),
                self._frame("MotorFb_R", 0, 0, 1, 0, 0.0, k & 0xFF),
                self._frame("MotorFb_L", 0, 0, 1, 0, 0.0, k & 0xFF),
                self._frame("ImuMotion", 0, 0, 0, self.pitch(t) + self.bias(k), self.rate(t), 0.0, k & 0xFF),
            ]
        return True

    def recv(self, timeout=None):
        if self.queue:
            m = self.queue.pop(0)
            if not self.queue and not self.stalled and self.ticks and self.ticks[-1] == self.stall_tick:
                self.stalled = True
                self.clock.t += self.stall_s  # the firmware is paused (GC, a page fault, the OS)
            return m
        self.clock.t += timeout or 0.0
        return None


A, W = 0.05, 20.0  # pitch 0.05 sin(20 t): 1 rad/s, 20 rad/s^2 at most (a robot balancing hard)


def stalled_run(bias=None, ticks=250, stall_tick=60, stall_s=0.150, monkeypatch=None):
    clock = Clock()
    monkeypatch.setattr(fw_loop, "_perf", clock.perf)
    monkeypatch.setattr(fw_loop.time, "sleep", clock.sleep)
    bus = StallBus(clock, lambda t: A * math.sin(W * t), lambda t: A * W * math.cos(W * t), stall_tick, stall_s, bias)
    loop = FirmwareLoop(bus, Controller(ControllerParams(mode="pid")), CODECS, realtime=True)
    loop.safety.boot_done()
    loop.safety.devices_seen()
    loop.hb_seen.update({n: 1e18 for n in loop.hb_seen})
    loop.run(ticks)
    return loop, bus


def test_a_150_ms_stall_in_real_time_is_no_imu_jump(monkeypatch):
    """The trapezoid of the two rates 150 ms apart misses this pitch's step by 0.065 rad (3 times the
    fixed 0.02 rad bound of before); the bound after the gap is 0.02 + 110 * 0.15^2 / 4 = 0.64 rad."""
    loop, bus = stalled_run(monkeypatch=monkeypatch)
    assert loop.skipped_ticks >= 70  # the stall was seen as a stall: ~74 ticks skipped
    assert loop.sup.imu_monitor.jump_count == 0
    assert loop.safety.state == S.BALANCING, S.FAULT_NAMES[loop.safety.fault]


def test_a_real_jump_after_the_same_stall_is_still_caught(monkeypatch):
    """A 0.03 rad bias jump 20 ticks after the stall: the bound is back at 0.02 rad, IMU implausible."""
    loop, bus = stalled_run(bias=lambda k: 0.03 if k >= 60 + 75 + 20 else 0.0, monkeypatch=monkeypatch)
    assert loop.skipped_ticks >= 70
    assert loop.safety.state == S.FAULT and loop.safety.fault == S.F_IMU_IMPLAUSIBLE
    assert loop.sup.imu_monitor.jump_count == 1


def test_a_jump_beyond_the_widened_bound_across_the_stall_is_caught(monkeypatch):
    """0.8 rad of bias appearing during the stall (0.74 rad net of the trapezoid's own miss) is beyond
    0.02 + 110 * 0.15^2 / 4 = 0.64 rad."""
    loop, bus = stalled_run(bias=lambda k: 0.8 if k > 60 else 0.0, monkeypatch=monkeypatch)
    assert loop.safety.state == S.FAULT and loop.safety.fault == S.F_IMU_IMPLAUSIBLE


def test_re_enabling_after_ready_does_not_compare_with_samples_from_before():
    """BALANCING, then READY (Enable 0) while the robot is moved 0.2 rad, then Enable 1: the IMU
    monitor starts from the new samples. Before, the supervisor ran the monitor on the arming tick
    with the last sample of the earlier BALANCING (the loop reset it one step too late): an IMU
    jump, FAULT, on every re-enable of a robot that moved (found by twip soak)."""
    loop = balancing_loop()
    for k in range(20):
        tick(loop, k, 0.2, 0.0, 0.0, 0.0, 0.0)
    loop.host.enable = False
    for k in range(20, 30):
        tick(loop, k, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert loop.safety.state == S.READY
    loop.host.enable = True
    for k in range(30, 60):
        tick(loop, k, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert loop.safety.state == S.BALANCING, S.FAULT_NAMES[loop.safety.fault]
    assert loop.sup.imu_monitor.jump_count == 0
