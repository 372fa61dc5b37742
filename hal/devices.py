"""Device classes: what the controller needs from the motor drivers and the IMU, nothing of CAN.

Each device owns its compiled codecs, its reusable TX message and its E2E state. The loop hands it
received frame data (``on_*``) and reads plain attributes; the device checks E2E, decodes into
preallocated fields and never lets a bad frame change them.
"""

from __future__ import annotations

import math

from .codec import CodecSet
from .e2e import E2EChecker, E2EProtector, E2EStatus, e2e_crc
from .protocol import ControlMode, DriveMode, DriveState, ImuStatus

_GOOD = (E2EStatus.OK, E2EStatus.OK_SOME_LOST, E2EStatus.INITIAL)
_MODE_OFF, _MODE_TORQUE = int(DriveMode.OFF), int(DriveMode.TORQUE)
_IMU_SATURATED = int(ImuStatus.SATURATED)
_DRIVE_OFF, _IMU_OK, _MODE_PID = int(DriveState.OFF), int(ImuStatus.OK), int(ControlMode.PID)  # before any frame
# the signals each frame decodes to, in the DBC's order (checked at start-up: require_fields)
MOTOR_CMD_FIELDS = ("Crc", "Alive", "Mode", "TorqueCmd", "Tick")
MOTOR_FB_FIELDS = ("Crc", "Alive", "State", "Position", "Velocity", "Tick")
MOTOR_STATUS_FIELDS = ("TorqueMeas", "Faults", "BusVoltage", "Temperature", "Tick")
IMU_MOTION_FIELDS = ("Crc", "Alive", "Status", "Pitch", "PitchRate", "YawRate", "Tick")
IMU_ACCEL_FIELDS = ("Crc", "Alive", "AccX", "AccY", "AccZ", "Roll")
DRIVE_CMD_FIELDS = ("Crc", "Alive", "Mode", "Enable", "EStop", "VelRef", "YawRateRef", "FaultReset")
_TWO_PI = 2.0 * math.pi
_INT24 = 1 << 24
_HALF24 = 1 << 23


class MotorDriver:
    """One wheel's motor driver: torque command out, wheel angle and velocity (relative to the body) in."""

    __slots__ = (
        "side",
        "cmd",
        "cmd_msg",
        "protector",
        "fb",
        "checker",
        "status_codec",
        "rad_per_count",
        "max_rate",
        "last_raw",
        "counts",
        "position_rad",
        "velocity_rps",
        "state",
        "tick8",
        "torque_meas_nm",
        "faults",
        "status_updates",
        "updates",
        "rejected",
        "out_of_range",
        "stale",
        "primed",
        "fb_id",
        "status_id",
        "read_ids",
        "tx_ids",
        "armed",
    )

    TAKE_NONE, TAKE_FEEDBACK, TAKE_STATUS, TAKE_HEARTBEAT = 0, 1, 2, 3
    #: its feedback answers each Sync: its rate is the loop's (hal.odrive's is cyclic)
    feedback_cyclic = False
    #: never refuses to be armed (hal.odrive's may: a control mode read back wrong)
    refused = 0

    def __init__(
        self, codecs: CodecSet, side: str, counts_per_rev: int = 16384, max_wheel_rate_rps: float = 300.0
    ) -> None:
        if side not in ("R", "L"):
            raise ValueError(f"side must be 'R' or 'L', got {side!r}")
        self.side = side
        self.cmd = codecs[f"MotorCmd_{side}"]
        self.cmd_msg = self.cmd.msg
        self.protector = E2EProtector(self.cmd)
        self.fb = codecs[f"MotorFb_{side}"]
        self.checker = E2EChecker(self.fb)
        self.status_codec = codecs[f"MotorStatus_{side}"]
        self.cmd.require_fields(*MOTOR_CMD_FIELDS)
        self.fb.require_fields(*MOTOR_FB_FIELDS)
        self.status_codec.require_fields(*MOTOR_STATUS_FIELDS)
        self.fb_id, self.status_id = self.fb.frame_id, self.status_codec.frame_id
        self.read_ids = frozenset((self.fb_id, self.status_id))
        self.tx_ids = frozenset((self.cmd.frame_id,))
        self.armed = True  # the twip drive arms with the command's Mode: nothing to wait for
        self.rad_per_count = _TWO_PI / counts_per_rev
        self.max_rate = max_wheel_rate_rps
        self.updates = 0
        self.rejected = 0
        self.out_of_range = 0
        self.stale = 0
        self.status_updates = 0
        self.torque_meas_nm = 0.0
        self.faults = 0
        self.reset()

    def reset(self) -> None:
        self.last_raw = 0
        self.counts = 0
        self.position_rad = 0.0
        self.velocity_rps = 0.0
        self.state = _DRIVE_OFF
        self.tick8 = -1
        self.primed = False

    def take(self, aid: int, data, k8: int) -> int:
        """One received frame of this drive (the loop's drive interface, as ``hal.odrive``):
        TAKE_FEEDBACK for a fresh MotorFb of tick ``k8``, TAKE_STATUS for a MotorStatus, else
        TAKE_NONE; 5 for a frame of the wrong length (the loop counts it). (Its heartbeat is the
        DBC's Heartbeat_DRV_*, which the loop reads itself.)"""
        if len(data) != 8:
            return 5
        if aid == self.fb_id:
            return 1 if self.on_feedback(data, k8) else 0
        if aid == self.status_id:
            self.on_status(data)
            return 2
        return 0

    def missed_tick(self) -> None:
        """A tick without fresh feedback: widen the E2E counter window (Profile 1)."""
        self.checker.timeout_tick()

    def command(self, torque_nm: float, tick: int, enabled: bool, arm: bool = False):
        """Encode the torque command for ``tick`` (E2E protected); returns the message to send.
        ``arm`` is the drive interface's (``hal.odrive``): the twip drive needs no arming."""
        if enabled:
            self.cmd.encode(0, 0, _MODE_TORQUE, torque_nm, tick & 0xFFFF)
        else:
            self.cmd.encode(0, 0, _MODE_OFF, 0.0, tick & 0xFFFF)
        self.protector.protect(self.cmd_msg.data)
        return self.cmd_msg

    def describe(self) -> str:
        """The drive in a message."""
        return f"twip drive {self.side}"

    def rate_hint(self, period_ms: float) -> str:
        return "its MotorFb answers each Sync: check the bus (twip doctor)"

    def wait_frame(self, now: float):
        """The device wait's frame (the drive interface's, as ``hal.odrive``): none. The twip drive
        applies torque only on a MotorCmd in torque mode of the tick it is in, and its command
        watchdog drops it within 0.1 s of the last one, so a killed firmware leaves nothing armed."""
        return None

    def disarm_now(self, tick: int):
        """The last command of a run: torque mode off."""
        return self.command(0.0, tick, False)

    def on_feedback(self, data, tick8: int = -1) -> bool:
        """Take a MotorFb frame; False (and counted) if E2E rejects it, if it answers another tick
        than ``tick8`` (a late or replayed frame: stale), or if a value is out of range."""
        _crc, _alive, state, raw, velocity, tick = self.fb.decode(data)  # MOTOR_FB_FIELDS
        if tick8 >= 0 and tick != tick8 and data[0] == e2e_crc(data, self.fb.frame_id):
            # a genuine frame of another tick (late, delayed, replayed): not used, and it must not
            # move the alive-counter reference either, or the next fresh frame would be rejected
            self.stale += 1
            return False
        if self.checker.check(data) not in _GOOD:
            self.rejected += 1
            return False
        if not -self.max_rate <= velocity <= self.max_rate:
            self.out_of_range += 1
            return False
        if self.primed:
            d = (raw - self.last_raw) % _INT24
            if d >= _HALF24:
                d -= _INT24
            self.counts += d
        else:
            self.counts = raw
            self.primed = True
        self.last_raw = raw
        self.position_rad = self.counts * self.rad_per_count
        self.velocity_rps = velocity
        self.state = state
        self.tick8 = tick
        self.updates += 1
        return True

    def on_status(self, data) -> None:
        """MotorStatus (not E2E protected): measured torque and fault bits."""
        torque, faults, _volts, _temp, _tick = self.status_codec.decode(data)  # MOTOR_STATUS_FIELDS
        self.torque_meas_nm = torque
        self.faults = faults
        self.status_updates += 1


class Imu:
    """The IMU: pitch from the gravity vertical (rad), pitch and yaw rates (rad/s); and, where the
    loop reads ImuAccel, the specific force along the body's x and z axes (m/s^2)."""

    __slots__ = (
        "motion",
        "checker",
        "accel",
        "accel_checker",
        "max_pitch",
        "max_rate",
        "pitch_rad",
        "pitch_rate_rps",
        "yaw_rate_rps",
        "status",
        "tick8",
        "updates",
        "rejected",
        "out_of_range",
        "stale",
        "acc_x_mps2",
        "acc_z_mps2",
        "accel_updates",
        "accel_rejected",
    )

    def __init__(self, codecs: CodecSet, max_pitch_rad: float = 1.5, max_rate_rps: float = 8.0) -> None:
        self.motion = codecs["ImuMotion"]
        self.motion.require_fields(*IMU_MOTION_FIELDS)
        self.checker = E2EChecker(self.motion)
        self.accel = codecs["ImuAccel"]
        self.accel.require_fields(*IMU_ACCEL_FIELDS)
        self.accel_checker = E2EChecker(self.accel)
        self.accel_updates = 0
        self.accel_rejected = 0
        self.max_pitch = max_pitch_rad
        self.max_rate = max_rate_rps
        self.updates = 0
        self.rejected = 0
        self.out_of_range = 0
        self.stale = 0
        self.reset()

    def reset(self) -> None:
        self.pitch_rad = self.pitch_rate_rps = self.yaw_rate_rps = 0.0
        self.acc_x_mps2 = self.acc_z_mps2 = 0.0
        self.status = _IMU_OK
        self.tick8 = -1

    def on_accel(self, data) -> bool:
        """Take an ImuAccel frame (specific force along the body's x and z axes, m/s^2; the slip
        detector's, ``firmware_py/slip.py``); False (and counted) if E2E rejects it."""
        if self.accel_checker.check(data) not in _GOOD:
            self.accel_rejected += 1
            return False
        _crc, _alive, ax, _ay, az, _roll = self.accel.decode(data)  # IMU_ACCEL_FIELDS
        self.acc_x_mps2 = ax
        self.acc_z_mps2 = az
        self.accel_updates += 1
        return True

    def on_motion(self, data, tick8: int = -1) -> bool:
        """Take an ImuMotion frame; False (and counted) if E2E rejects it, if it is stale (another
        tick than ``tick8``) or out of range."""
        _crc, _alive, status, pitch, rate, yaw_rate, tick = self.motion.decode(data)  # IMU_MOTION_FIELDS
        if tick8 >= 0 and tick != tick8 and data[0] == e2e_crc(data, self.motion.frame_id):
            self.stale += 1  # another tick's genuine frame: not used, sequence state untouched
            return False
        if self.checker.check(data) not in _GOOD:
            self.rejected += 1
            return False
        mp, mr = self.max_pitch, self.max_rate
        if status == _IMU_SATURATED or not (-mp <= pitch <= mp and -mr <= rate <= mr and -mr <= yaw_rate <= mr):
            self.out_of_range += 1  # saturated or beyond the plausible range: not used
            return False
        self.status = status
        self.pitch_rad = pitch
        self.pitch_rate_rps = rate
        self.yaw_rate_rps = yaw_rate
        self.tick8 = tick
        self.updates += 1
        return True


class HostLink:
    """The host's drive command: velocity and yaw-rate references, enable, e-stop, fault reset."""

    __slots__ = (
        "codec",
        "checker",
        "max_speed",
        "max_yaw_rate",
        "v_ref_mps",
        "yaw_rate_ref_rps",
        "mode",
        "enable",
        "estop",
        "fault_reset",
        "updates",
        "rejected",
        "out_of_range",
    )

    def __init__(self, codecs: CodecSet, max_speed_mps: float = 2.0, max_yaw_rate_rps: float = 2.0) -> None:
        self.codec = codecs["DriveCmd"]
        self.codec.require_fields(*DRIVE_CMD_FIELDS)
        self.checker = E2EChecker(self.codec)
        self.max_speed = max_speed_mps
        self.max_yaw_rate = max_yaw_rate_rps
        self.out_of_range = 0
        self.v_ref_mps = self.yaw_rate_ref_rps = 0.0
        self.mode = _MODE_PID
        self.enable = self.estop = self.fault_reset = False
        self.updates = 0
        self.rejected = 0

    def stop(self) -> None:
        """Host silent: references to zero (keep balancing, stop driving)."""
        self.v_ref_mps = 0.0
        self.yaw_rate_ref_rps = 0.0

    def on_drive(self, data) -> bool:
        if self.checker.check(data) not in _GOOD:
            self.rejected += 1
            return False
        _crc, _alive, mode, enable, estop, v_ref, yaw_ref, fault_reset = self.codec.decode(data)  # DRIVE_CMD_FIELDS
        if estop:
            self.estop = True  # an e-stop is acted on whatever else the frame says
        if not (-self.max_speed <= v_ref <= self.max_speed and -self.max_yaw_rate <= yaw_ref <= self.max_yaw_rate):
            self.out_of_range += 1
            return False
        self.mode = mode
        self.enable = bool(enable)
        self.estop = bool(estop)
        self.v_ref_mps = v_ref
        self.yaw_rate_ref_rps = yaw_ref
        self.fault_reset = bool(fault_reset)
        self.updates += 1
        return True
