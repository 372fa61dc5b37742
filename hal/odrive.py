"""The ``odrive-0.5`` drive profile: an ODrive axis (firmware 0.5.x, CANSimple) driving one wheel.

Everything on the wire comes from ``dbc/odrive-0.5.dbc`` (the project's own DBC, checked message by
message against ODrive's published ``odrive-cansimple.dbc`` for 0.5.6 in ``tests/test_odrive.py``).
The behaviour is that of ODrive's ``Firmware/communication/can/can_simple.cpp`` (0.5.x) and
``axis.cpp``, read from the source, never tried on a real ODrive here:

* IDs: standard 11-bit, ``node_id << 5 | cmd_id`` (node IDs 0..63).
* Arming (the host's enable accepted in READY, or BALANCING): always the whole sequence from IDLE,
  whatever the axis reported before: an axis in any other state (CLOSED_LOOP_CONTROL left by a
  killed firmware or by odrivetool, in any control mode) first gets Set_Axis_State IDLE every tick
  until a Heartbeat shows IDLE; then Clear_Errors when the heartbeat shows an axis error,
  Set_Controller_Mode (TORQUE_CONTROL 1, PASSTHROUGH 1), on 0.6 with ``control_mode_endpoint``
  set an RxSdo read of ``axis0.controller.config.control_mode`` whose TxSdo answer must be
  TORQUE_CONTROL (else the drive ``refused``: the firmware will not balance), Set_Axis_State
  (CLOSED_LOOP_CONTROL 8), then Set_Input_Torque 0 N m every tick until a Heartbeat shows
  CLOSED_LOOP_CONTROL with no axis error: only then is the drive ``armed`` and may the firmware go
  BALANCING. An axis found in closed loop is never taken as armed: the heartbeat does not carry the
  control mode, so only a closed loop this profile asked for after seeing IDLE counts. A request
  that has not taken effect after ``ARM_RETRY_S`` starts the sequence again.
* Disarmed (every other state: WAIT_DEVICES, READY without the host's enable, FAULT, ESTOP):
  Set_Axis_State IDLE every tick (the active hold: whatever another program does to the axis, it
  is sent back to IDLE within a tick). While the firmware waits for its devices (no ticks yet,
  :meth:`ODriveDrive.wait_frame`), IDLE goes out as soon as a Heartbeat shows any state but IDLE
  and then every ``DISARM_REPEAT_S`` until one shows IDLE, and every ``HOLD_REPEAT_S`` after that.
* What can be verified: the axis state and error (Heartbeat, both lines); the control mode only on
  0.6, through its endpoint (RxSdo/TxSdo, ``flat_endpoints.json`` of the firmware version: the
  endpoint IDs change between versions, so the robot file gives it, ``drives.control_mode_endpoint``);
  on 0.5 CANSimple has no way to read the mode back (docs/devices/odrive.md).
* Watchdog: every frame to the axis feeds it (``do_command`` calls ``axis.watchdog_feed()``);
  Set_Input_Torque goes out every tick. With ``axis.config.enable_watchdog`` and
  ``watchdog_timeout`` set, a silent firmware leaves the axis with
  AXIS_ERROR_WATCHDOG_TIMER_EXPIRED (0x800) and IDLE (no torque); it needs Clear_Errors and a new
  Set_Axis_State. The watchdog is the ODrive's configuration, not something the firmware can set
  over CANSimple 0.5: ``docs/devices/odrive.md`` says what to configure.
* Feedback: Get_Encoder_Estimates (motor turns, turns/s, float32), cyclic every
  ``axis.config.can.encoder_rate_ms`` (10 ms by default: set it to the control period, 2 ms at
  500 Hz), not tagged with the tick. A frame taken while a tick is collected is that tick's
  feedback; its age is at most one encoder period plus the bus latency. The Heartbeat (cyclic,
  ``heartbeat_rate_ms``, 100 ms by default) carries the axis state and error and is the device's
  heartbeat for the firmware's heartbeat timeout.
* No E2E: no CRC, no alive counter. A corrupted float is caught only when it is not finite or out
  of the plausible range; a replayed, delayed or stuck estimate cannot be told from a fresh one
  (the firmware's encoder-vs-gyro plausibility monitor is the only net). Measured torque (Get_Iq)
  answers a remote request only: this profile does not request it, so the torque plausibility
  monitor has no input with an ODrive (``torque_meas_nm`` stays NaN-free at 0 and
  ``status_updates`` at 0).

Direction (+1/-1) and gear ratio (motor turns per wheel turn) are applied here and nowhere else:
wheel angle = direction * 2 pi * motor turns / gear; motor torque = direction * wheel torque / gear,
clamped to ``torque_limit_nm`` (wheel side) first.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import TYPE_CHECKING, Any, Callable

import can

from .codec import CodecSet
from .dbc import dbc_path, load_database
from .drives import BaseProfile
from .e2e import NoE2E
from .protocol import DriveState

if TYPE_CHECKING:
    from cantools.database.can import Database

    from hal.catalogue import DeviceSpec
    from hal.drives import DoctorContext, DriveConfig, DriveEnv

__all__ = [
    "ODRIVE_DBC",
    "odrive_database",
    "ODriveDrive",
    "axis_ids",
    "AXIS_STATE",
    "AXIS_ERROR",
    "make_drive",
    "bus_ids",
    "bus_messages",
    "record_commands",
    "DEFAULT_BITRATE",
    "PROFILE_05",
    "PROFILE_06",
]

#: ODrive's default CAN bit rate (odrv.can.config.baud_rate, 250000)
DEFAULT_BITRATE = 250_000

ODRIVE_DBC = dbc_path("odrive-0.5.dbc")
#: the firmware lines: 0.5.x (ODrive v3.x) and 0.6 (ODrive Pro, S1, Micro), whose Heartbeat, error
#: bits and Clear_Errors differ (dbc/odrive-0.6.dbc says how)
DBCS = {"0.5": ODRIVE_DBC, "0.6": ODRIVE_DBC.with_name("odrive-0.6.dbc")}
#: the Heartbeat's signals per line, in the DBC's order (the first two are error and state)
HB_LAYOUT = {
    "0.5": ("Axis_Error", "Axis_State", "Motor_Error_Flag", "Encoder_Error_Flag", "Controller_Error_Flag")
    + ("Trajectory_Done_Flag",),
    "0.6": ("Axis_Error", "Axis_State", "Procedure_Result", "Trajectory_Done_Flag"),
}
NODE_SHIFT = 5  # can_simple.hpp: NUM_CMD_ID_BITS
MAX_NODE_ID = 0x3F
USED = (
    "Heartbeat",
    "Set_Axis_State",
    "Get_Encoder_Estimates",
    "Set_Controller_Mode",
    "Set_Input_Torque",
)
HB_FIELDS = ("Axis_Error", "Axis_State", "Motor_Error_Flag", "Encoder_Error_Flag", "Controller_Error_Flag")
EST_FIELDS = ("Pos_Estimate", "Vel_Estimate")
SDO_FIELDS = ("Reserved0", "Endpoint_ID", "Reserved1", "Value")  # TxSdo, in the DBC's order
SDO_READ_FIELDS = ("Opcode", "Endpoint_ID", "Reserved", "Value")  # RxSdo
ARM_RETRY_S = 0.5
#: a position estimate may be off its constant-rate prediction by this much per tick squared, rad
#: (2500 rad/s^2 at 500 Hz: far above what the robot's wheels do, far below a flipped exponent)
POS_STEP_TOL_RAD = 0.01
#: the device wait (no ticks): IDLE again this often until a Heartbeat shows IDLE, s (10 ticks at
#: 500 Hz; in ticks the disarmed drive gets IDLE every tick)
DISARM_REPEAT_S = 0.02
#: ... and this often once it does (the active hold: one heartbeat period), s
HOLD_REPEAT_S = 0.1
# the arming sequence (ODriveDrive.arm_step)
_ARM_START, _ARM_IDLE_WAIT, _ARM_CLEAR, _ARM_MODE, _ARM_READ, _ARM_READ_WAIT, _ARM_CLOSE, _ARM_WAIT = range(8)
#: ODriveDrive.refused: why this axis may not be balanced on (0: it may)
REFUSED_NONE, REFUSED_READBACK = 0, 1
_TWO_PI = 2.0 * math.pi
_DRIVE_OFF, _DRIVE_TORQUE = int(DriveState.OFF), int(DriveState.TORQUE)
_DRIVE_WATCHDOG, _DRIVE_FAULT = int(DriveState.WATCHDOG_TRIPPED), int(DriveState.FAULT)


def _values(db: Any, message: str, signal: str) -> dict[str, int]:
    sig = db.get_message_by_name(message).get_signal_by_name(signal)
    return {str(v): int(k) for k, v in sig.choices.items()}


@lru_cache(maxsize=None)
def _template(version: str = "0.5") -> Database:
    return load_database(DBCS[version])


def watchdog_error(version: str) -> int:
    """The axis error bit WATCHDOG_TIMER_EXPIRED of a firmware line (0x800 in 0.5, 0x1000000 in 0.6)."""
    return _values(_template(version), "Heartbeat", "Axis_Error")["WATCHDOG_TIMER_EXPIRED"]


AXIS_STATE = _values(_template(), "Heartbeat", "Axis_State")
AXIS_ERROR = _values(_template(), "Heartbeat", "Axis_Error")
CONTROL_MODE = _values(_template(), "Set_Controller_Mode", "Control_Mode")
INPUT_MODE = _values(_template(), "Set_Controller_Mode", "Input_Mode")
IDLE, CLOSED_LOOP = AXIS_STATE["IDLE"], AXIS_STATE["CLOSED_LOOP_CONTROL"]
ERROR_WATCHDOG = AXIS_ERROR["WATCHDOG_TIMER_EXPIRED"]
TORQUE_CONTROL, PASSTHROUGH = CONTROL_MODE["TORQUE_CONTROL"], INPUT_MODE["PASSTHROUGH"]
SDO_READ = _values(_template("0.6"), "RxSdo", "Opcode")["READ"]


def odrive_database(node_id: int, version: str = "0.5") -> Database:
    """The ODrive DBC (firmware line ``version``) with every frame ID moved to node ``node_id``
    (``node_id << 5 | cmd_id``)."""
    if not 0 <= int(node_id) <= MAX_NODE_ID:
        raise ValueError(f"ODrive node_id: 0..{MAX_NODE_ID}, got {node_id!r}")
    if version not in DBCS:
        raise ValueError(f"ODrive firmware line: one of {', '.join(DBCS)}, got {version!r}")
    db = load_database(DBCS[version])
    for m in db.messages:
        m.frame_id = (int(node_id) << NODE_SHIFT) | m.frame_id
    db.refresh()
    return db


def axis_ids(node_id: int) -> range:
    """Every standard ID the axis ``node_id`` answers to or sends (its 32 command IDs)."""
    base = int(node_id) << NODE_SHIFT
    return range(base, base + (1 << NODE_SHIFT))


class ODriveDrive:
    """Firmware side of one ODrive axis (see the module docstring). The loop's drive interface:
    ``read_ids``/``tx_ids``, ``take(aid, data, k8)``, ``command(torque_nm, tick, on, arm)``,
    ``missed_tick()``; the supervisor reads ``position_rad``, ``velocity_rps``, ``state`` (the DBC's
    DriveState numbering), ``armed``."""

    TAKE_NONE, TAKE_FEEDBACK, TAKE_STATUS, TAKE_HEARTBEAT = 0, 1, 2, 3
    #: the encoder estimates are cyclic on the drive's own clock (encoder_rate_ms), not an answer
    #: to the tick: the supervisor measures their rate before it lets READY arm
    feedback_cyclic = True
    __slots__ = (
        "side",
        "node_id",
        "direction",
        "gear_ratio",
        "torque_limit_nm",
        "max_rate",
        "rate_hz",
        "codecs",
        "hb",
        "est",
        "set_state",
        "set_mode",
        "set_torque",
        "clear_msg",
        "fb_id",
        "hb_id",
        "read_ids",
        "tx_ids",
        "pos_scale",
        "torque_scale",
        "position_rad",
        "velocity_rps",
        "torque_meas_nm",
        "faults",
        "state",
        "axis_state",
        "axis_error",
        "hb_count",
        "armed",
        "arm_step",
        "arm_wait",
        "retry_ticks",
        "updates",
        "rejected",
        "out_of_range",
        "stale",
        "status_updates",
        "arm_requests",
        "checker",
        "primed",
        "last_k8",
        "step_rate",
        "jump_run",
        "jumps",
        "version",
        "err_watchdog",
        "tq_id",
        "torques",
        "tq_scale",
        "sdo_read",
        "sdo_answer",
        "sdo_id",
        "mode_endpoint",
        "mode_read",
        "refused",
        "next_idle_s",
        "idle_msg",
    )

    def __init__(
        self,
        side: str,
        node_id: int,
        direction: int = 1,
        gear_ratio: float = 1.0,
        torque_limit_nm: float = 5.0,
        max_wheel_rate_rps: float = 300.0,
        rate_hz: float = 500.0,
        version: str = "0.5",
        control_mode_endpoint: int | None = None,
    ) -> None:
        if side not in ("R", "L"):
            raise ValueError(f"side must be 'R' or 'L', got {side!r}")
        if control_mode_endpoint is not None and version != "0.6":
            raise ValueError(f"ODrive {side}: control_mode_endpoint needs firmware 0.6 (RxSdo/TxSdo); 0.5 has none")
        if direction not in (1, -1):
            raise ValueError(f"ODrive {side} direction: +1 or -1, got {direction!r}")
        if not (gear_ratio > 0.0 and math.isfinite(gear_ratio)):
            raise ValueError(f"ODrive {side} gear_ratio: a finite number > 0, got {gear_ratio!r}")
        if not (torque_limit_nm > 0.0 and math.isfinite(torque_limit_nm)):
            raise ValueError(f"ODrive {side} torque_limit_nm: a finite number > 0 N m, got {torque_limit_nm!r}")
        self.side = side
        self.node_id = int(node_id)
        self.direction = int(direction)
        self.gear_ratio = float(gear_ratio)
        self.torque_limit_nm = float(torque_limit_nm)
        self.max_rate = float(max_wheel_rate_rps)
        self.rate_hz = float(rate_hz)
        self.version = version
        db = odrive_database(node_id, version)
        self.err_watchdog = watchdog_error(version)
        sdo = control_mode_endpoint is not None
        used = USED + (("Get_Torques",) if version == "0.6" else ()) + (("RxSdo", "TxSdo") if sdo else ())
        self.codecs = c = CodecSet(db, names=used)
        self.hb, self.est = c["Heartbeat"], c["Get_Encoder_Estimates"]
        self.set_state, self.set_mode, self.set_torque = (
            c["Set_Axis_State"],
            c["Set_Controller_Mode"],
            c["Set_Input_Torque"],
        )
        self.hb.require_fields(*HB_LAYOUT[version])
        self.est.require_fields(*EST_FIELDS)
        clear = db.get_message_by_name("Clear_Errors")
        self.clear_msg = can.Message(
            arbitration_id=clear.frame_id, is_extended_id=False, data=bytearray(clear.length), dlc=clear.length
        )
        self.fb_id, self.hb_id = self.est.frame_id, self.hb.frame_id
        # 0.6: Get_Torques (cyclic when torques_msg_rate_ms is set) feeds the torque monitor
        self.torques = c["Get_Torques"] if version == "0.6" else None
        self.tq_id = self.torques.frame_id if self.torques is not None else -1
        # 0.6 with control_mode_endpoint: the control mode read back (RxSdo read, TxSdo answer)
        self.mode_endpoint = -1 if control_mode_endpoint is None else int(control_mode_endpoint)
        self.sdo_read = c["RxSdo"] if sdo else None
        self.sdo_answer = c["TxSdo"] if sdo else None
        self.sdo_id = c["TxSdo"].frame_id if sdo else -1
        if sdo:
            c["TxSdo"].require_fields(*SDO_FIELDS)
            c["RxSdo"].require_fields(*SDO_READ_FIELDS)
        self.read_ids = frozenset(
            (self.fb_id, self.hb_id)
            + ((self.tq_id,) if self.torques is not None else ())
            + ((self.sdo_id,) if sdo else ())
        )
        self.tx_ids = frozenset(
            (self.set_state.frame_id, self.set_mode.frame_id, self.set_torque.frame_id, clear.frame_id)
            + ((c["RxSdo"].frame_id,) if sdo else ())
        )
        # the hold's frame, a message of its own: encode() rewrites one message per frame ID, and
        # Set_Axis_State also carries CLOSED_LOOP_CONTROL
        idle = self.set_state.encode(IDLE)
        self.idle_msg = can.Message(
            arbitration_id=idle.arbitration_id, is_extended_id=False, data=bytearray(idle.data), dlc=idle.dlc
        )
        # motor turns -> wheel angle [rad]; wheel torque [N m] -> motor torque [N m]
        self.pos_scale = self.direction * _TWO_PI / self.gear_ratio
        self.torque_scale = self.direction / self.gear_ratio
        self.tq_scale = self.direction * self.gear_ratio  # motor torque -> wheel torque
        self.retry_ticks = max(1, int(round(ARM_RETRY_S * self.rate_hz)))
        self.jumps = 0
        self.updates = self.rejected = self.out_of_range = self.stale = self.status_updates = 0
        self.arm_requests = 0
        self.checker = NoE2E()
        self.torque_meas_nm = 0.0
        self.faults = 0
        self.reset()

    def reset(self) -> None:
        self.position_rad = self.velocity_rps = 0.0
        self.state = _DRIVE_OFF
        self.axis_state = -1  # no heartbeat yet
        self.axis_error = 0
        self.hb_count = 0
        self.primed = False
        self.last_k8 = -1
        self.step_rate = math.nan  # wheel rate from the last two accepted positions, rad per tick
        self.jump_run = 0
        self.armed = False
        self.arm_step = _ARM_START
        self.arm_wait = 0
        self.mode_read = -1  # the control mode the TxSdo answer gave (-1: none yet)
        self.refused = REFUSED_NONE
        self.next_idle_s = 0.0  # the device wait's next IDLE (perf_counter s)

    # -- receive ------------------------------------------------------------------------------
    def take(self, aid: int, data, k8: int) -> int:
        """One received frame of this axis: TAKE_FEEDBACK (fresh encoder estimates for the tick
        being collected, ``k8`` >= 0), TAKE_HEARTBEAT, or TAKE_NONE (not used, or rejected); 5 for
        a frame of the wrong length (the loop counts it)."""
        if len(data) != 8:
            return 5
        if aid == self.fb_id:
            pos_rev, vel_rev_s = self.est.decode(data)  # EST_FIELDS
            position = pos_rev * self.pos_scale
            velocity = vel_rev_s * self.pos_scale
            # not finite (a corrupted float) or beyond the plausible rate: not used
            if not (-self.max_rate <= velocity <= self.max_rate) or not (-1e9 < position < 1e9):
                self.out_of_range += 1
                return 0
            # no CRC: a corrupted position that is still finite is caught by its step. Predicted
            # from the last two accepted positions (constant rate), it may be off by POS_STEP_TOL_RAD
            # per tick squared (a wheel acceleration of 2500 rad/s^2 at 500 Hz); three in a row
            # re-prime (a real jump, e.g. after a reset of the encoder estimate, is taken)
            gap = 1
            if k8 >= 0 and self.last_k8 >= 0:
                gap = ((k8 - self.last_k8) & 0xFF) or 1
            if self.primed:
                step = position - self.position_rad
                if self.step_rate != self.step_rate:  # no rate yet (NaN): the plausible-rate bound
                    tol = self.max_rate / self.rate_hz * gap
                    err = step
                else:
                    tol = POS_STEP_TOL_RAD * gap * gap
                    err = step - self.step_rate * gap
                if (err > tol or err < -tol) and self.jump_run < 2:
                    self.jump_run += 1
                    self.jumps += 1
                    self.out_of_range += 1
                    return 0
                # a rate from two agreeing positions; after a taken jump, none yet
                self.step_rate = step / gap if self.jump_run == 0 else math.nan
            self.primed = True
            self.jump_run = 0
            self.last_k8 = k8
            self.position_rad = position
            self.velocity_rps = velocity
            self.updates += 1
            return 1 if k8 >= 0 else 0
        if aid == self.hb_id:
            v = self.hb.decode(data)  # HB_LAYOUT[version]: error and state first
            error, state = v[0], v[1]
            self.axis_error = error
            self.axis_state = state
            self.faults = error
            self.hb_count += 1
            if error:
                self.state = _DRIVE_WATCHDOG if error & self.err_watchdog else _DRIVE_FAULT
                self.armed = False
            elif state == CLOSED_LOOP:
                self.state = _DRIVE_TORQUE  # in closed loop: it may apply torque, whoever armed it
                # armed only by the closed loop this profile requested after seeing IDLE: an axis
                # found in closed loop (another program's, in an unknown control mode) never is
                self.armed = self.armed or self.arm_step == _ARM_WAIT
            else:
                self.state = _DRIVE_OFF
                if self.armed:
                    self.arm_step = _ARM_START  # it left closed loop: arm again from IDLE if wanted
                self.armed = False
            if state != IDLE and not self.armed:
                self.next_idle_s = 0.0  # the device wait sends IDLE at once
            return 3
        sdo = self.sdo_answer
        if aid == self.sdo_id and sdo is not None:
            _r0, endpoint, _r1, value = sdo.decode(data)  # SDO_FIELDS
            if endpoint == self.mode_endpoint:
                self.mode_read = value & 0xFF  # ControlMode is a uint8 enum; the value field is 32 bits
                self.status_updates += 1
            return 0
        tq = self.torques
        if aid == self.tq_id and tq is not None:
            _target, estimate = tq.decode(data)
            if estimate == estimate:  # not NaN
                self.torque_meas_nm = estimate * self.tq_scale
                self.status_updates += 1
                return 2
            self.out_of_range += 1
        return 0

    def missed_tick(self) -> None:
        """A tick without fresh feedback: nothing to track (no alive counter)."""

    def describe(self) -> str:
        """The drive in a message: ``odrive-0.6 node 3``."""
        return f"odrive-{self.version} node {self.node_id}"

    def rate_hint(self, period_ms: float) -> str:
        """What to change for a feedback period of ``period_ms``: the robot file's key and the drive's."""
        key = "axis.config.can.encoder_rate_ms" if self.version == "0.5" else "axis0.config.can.encoder_msg_rate_ms"
        return f"drives.encoder_rate_ms = {period_ms:g} in the robot file, and {key} = {period_ms:g} on the ODrive"

    def refusal_text(self) -> str:
        """Why this axis may not be balanced on (``refused``)."""
        names = {v: k for k, v in CONTROL_MODE.items()}
        got = names.get(self.mode_read, str(self.mode_read))
        return (
            f"its control mode read back {got} ({self.mode_read}) after Set_Controller_Mode TORQUE_CONTROL: "
            f"check drives.control_mode_endpoint ({self.mode_endpoint}) against the firmware's flat_endpoints.json "
            "(axis0.controller.config.control_mode)"
        )

    # -- send ---------------------------------------------------------------------------------
    def disarm_now(self, tick: int):
        """The last command of a run: Set_Axis_State IDLE (the motor off)."""
        self.arm_step = 0
        return self.set_state.encode(IDLE)

    def wait_frame(self, now: float):
        """The device wait's frame at ``now`` (perf_counter s), or None: Set_Axis_State IDLE as soon as
        a Heartbeat shows any state but IDLE (``take`` sets ``next_idle_s`` to 0), again every
        ``DISARM_REPEAT_S`` until one shows IDLE, then every ``HOLD_REPEAT_S``. Nothing before the
        first heartbeat (no axis seen yet)."""
        if self.axis_state == -1 or now < self.next_idle_s:
            return None
        self.next_idle_s = now + (HOLD_REPEAT_S if self.axis_state == IDLE else DISARM_REPEAT_S)
        return self.idle_msg

    def command(self, torque_nm: float, tick: int, on: bool, arm: bool = False):
        """The one frame of this tick: the wheel torque while ``on`` and armed; else the next step
        of arming (``arm``: the host's enable is accepted, or BALANCING) or the hold (IDLE)."""
        if on and self.armed:
            lim = self.torque_limit_nm
            t = lim if torque_nm > lim else (-lim if torque_nm < -lim else torque_nm)
            return self.set_torque.encode(t * self.torque_scale)
        if not arm:
            # disarmed: IDLE every tick, whatever the axis reports (another program may arm it)
            self.arm_step = _ARM_START
            self.armed = False
            return self.idle_msg
        if self.armed:
            return self.set_torque.encode(0.0)
        step = self.arm_step
        if step == _ARM_START:
            self.arm_requests += 1
            self.arm_wait = self.retry_ticks
            self.mode_read = -1
            if self.axis_state != IDLE:
                # closed loop left by someone else, a calibration, ...: IDLE first, the whole
                # sequence from there (its control mode cannot be seen in the heartbeat)
                self.arm_step = _ARM_IDLE_WAIT
                return self.idle_msg
            step = _ARM_CLEAR
        if step == _ARM_IDLE_WAIT:
            if self.axis_state != IDLE:
                self.arm_wait -= 1
                if self.arm_wait <= 0:
                    self.arm_step = _ARM_START
                return self.idle_msg
            step = _ARM_CLEAR
        if step == _ARM_CLEAR:
            self.arm_step = _ARM_MODE
            if self.axis_error:
                return self.clear_msg
            step = _ARM_MODE
        if step == _ARM_MODE:
            self.arm_step = _ARM_READ if self.sdo_read is not None else _ARM_CLOSE
            return self.set_mode.encode(TORQUE_CONTROL, PASSTHROUGH)
        rx = self.sdo_read
        if step == _ARM_READ and rx is not None:
            self.arm_step = _ARM_READ_WAIT
            self.arm_wait = self.retry_ticks
            return rx.encode(SDO_READ, self.mode_endpoint, 0, 0)
        if step == _ARM_READ_WAIT:
            m = self.mode_read
            if m < 0:
                self.arm_wait -= 1
                if self.arm_wait <= 0:
                    self.arm_step = _ARM_START  # no answer: again from IDLE
                return self.idle_msg
            if m != TORQUE_CONTROL:
                # the mode did not take (or the endpoint is not control_mode): never balance on it
                self.refused = REFUSED_READBACK
                self.arm_step = _ARM_START
                return self.idle_msg
            self.refused = REFUSED_NONE
            step = _ARM_CLOSE
        if step == _ARM_CLOSE:
            self.arm_step = _ARM_WAIT
            self.arm_wait = self.retry_ticks
            return self.set_state.encode(CLOSED_LOOP)
        # _ARM_WAIT: for the heartbeat in closed loop (take() arms)
        self.arm_wait -= 1
        if self.arm_wait <= 0:
            self.arm_step = _ARM_START  # not armed in time: again from IDLE
        return self.set_torque.encode(0.0)


# -- the profile (hal.drives) -------------------------------------------------------------------
def line_of(config: DriveConfig) -> str:
    """The firmware line of a DriveConfig's profile: odrive-0.5 -> "0.5", odrive-0.6 -> "0.6"."""
    return config.profile.split("-", 1)[1]


def make_drive(side: str, config: DriveConfig, max_wheel_rate_rps: float, rate_hz: float) -> ODriveDrive:
    c = config
    return ODriveDrive(
        side,
        c.node,
        c.direction,
        c.gear_ratio,
        c.torque_limit_nm,
        max_wheel_rate_rps,
        rate_hz,
        line_of(c),
        c.control_mode_endpoint,
    )


def bus_ids(config: DriveConfig) -> range:
    return axis_ids(config.node)


def bus_messages(config: DriveConfig) -> list:
    out = []
    for m in odrive_database(config.node, line_of(config)).messages:
        m.name = f"ODrive{config.node}_{m.name}"
        out.append(m)
    return out


def record_commands(config: DriveConfig, side: str) -> dict:
    """Set_Input_Torque -> the wheel torque (direction and gear); the arming and disarming frames
    take the place of a tick's torque command: no torque (None)."""
    db = odrive_database(config.node, line_of(config))
    m = db.get_message_by_name("Set_Input_Torque")
    k = config.direction * config.gear_ratio
    out: dict[int, Callable[..., float] | None] = {
        m.frame_id: lambda data, m=m, k=k: m.decode(bytes(data))["Input_Torque"] * k
    }
    for name in ("Set_Axis_State", "Set_Controller_Mode", "Clear_Errors") + (
        ("RxSdo",) if line_of(config) == "0.6" else ()
    ):
        out[db.get_message_by_name(name).frame_id] = None
    return out


def doctor_device(config: DriveConfig, side: str, ctx: DoctorContext) -> DeviceSpec:
    """The doctor's catalogue entry of an ODrive node: its 32 IDs ``N << 5 | cmd``, the commands
    the firmware sends listed under the firmware, Heartbeat (axis state and error by the names of
    the line's ``VAL_`` tables) and Get_Encoder_Estimates on the drive's own clock (the robot file's
    ``encoder_rate_ms`` and ``heartbeat_rate_ms``)."""
    from .catalogue import CLOCK_DEVICE, CLOCK_DEVICE_HB, DeviceSpec, Expect, MsgSpec, value_names

    enc_ms = float(ctx.options.get("encoder_rate_ms", 2.0))
    hb_ms = float(ctx.options.get("heartbeat_rate_ms", 100.0))
    line = line_of(config)
    db = odrive_database(config.node, line)
    codecs = CodecSet(db)
    key = f"ODrive node {config.node_id}"
    dev = DeviceSpec(key, f"{config.profile} drive {side}", config.profile, True, kind="odrive", side=side)
    hb = db.get_message_by_name("Heartbeat")
    dev.info = {
        "node_id": config.node_id,
        "axis_error": value_names(hb, "Axis_Error"),
        "axis_state": value_names(hb, "Axis_State"),
        "flags": tuple(s.name for s in hb.signals if s.name.endswith("_Error_Flag")),
        "encoder_rate_ms": enc_ms,
        "heartbeat_rate_ms": hb_ms,
    }
    dev.judge_signal = _doctor_signal
    fw = ctx.fw
    known = set()
    for m in db.messages:
        known.add(m.frame_id)
        name = f"ODrive{config.node_id}.{m.name}"
        codec = codecs[m.name]
        if "FW" in m.senders:
            ctx.add(fw, MsgSpec(m.frame_id, name, fw.key, None, "command", codec))
            continue
        exp, role, watch = None, "other", ()
        if m.name == "Heartbeat":
            role = "heartbeat"
            watch = ("Axis_Error", "Axis_State") + dev.info["flags"]
            exp = Expect(CLOCK_DEVICE_HB, period_s=hb_ms * 1e-3, why=f"heartbeat_rate_ms {hb_ms:g}")
        elif m.name == "Get_Encoder_Estimates":
            role = "feedback"
            exp = Expect(CLOCK_DEVICE, period_s=enc_ms * 1e-3, why=f"encoder_rate_ms {enc_ms:g}")
        ctx.add(dev, MsgSpec(m.frame_id, name, key, exp, role, codec, watch))
    for aid in axis_ids(config.node):
        if aid not in known:  # a command ID of this node that the DBC does not use
            ctx.add(dev, MsgSpec(aid, f"ODrive{config.node_id} cmd 0x{aid & 0x1F:02X} (not in {line}'s DBC)", key))
    return dev


def _doctor_signal(dev: DeviceSpec, sig: str, values: dict, latest: Any, count: int, v: Any, state: dict) -> bool:
    """The doctor's judgement of one watched Heartbeat signal (``v``: hal.catalogue.Judgement);
    False: not one of this drive's."""
    from .catalogue import bits_text

    if sig == "Axis_Error":
        errs = 0
        for raw in values:
            errs |= int(raw)
        names = dev.info["axis_error"]
        state["axis_error"] = bits_text(latest, names)
        if errs:
            frames = sum(n for raw, n in values.items() if raw)
            v.problem(f"in error: Axis_Error 0x{errs:X} {bits_text(errs, names)} in {frames} of {count} heartbeats")
    elif sig == "Axis_State":
        state["axis_state"] = dev.info["axis_state"].get(latest, f"unknown {latest}")
    elif sig.endswith("_Error_Flag"):
        n = sum(c for raw, c in values.items() if raw)
        if n:
            v.problem(f"in error: {sig} set in {n} of {count} heartbeats")
    else:
        return False
    return True


class ODriveProfile(BaseProfile):
    """``odrive-0.5`` and ``odrive-0.6``: an ODrive axis per wheel (CANSimple, a DBC per line)."""

    default_nodes = (3, 5)
    #: CANSimple: a 6-bit node ID
    node_range = (0, MAX_NODE_ID)
    node_what = "ODrive node ID"
    default_bitrate = DEFAULT_BITRATE

    def __init__(self, line: str) -> None:
        self.line = line
        self.name = f"odrive-{line}"
        #: 0.6 can read the control mode back (RxSdo/TxSdo): the endpoint ID is its setting
        self.settings = ("control_mode_endpoint",) if line == "0.6" else ()

    def check(self, config: DriveConfig) -> None:
        ep = config.control_mode_endpoint
        if ep is not None and (isinstance(ep, bool) or not 0 <= ep <= 0xFFFF):
            raise ValueError(
                f"drive control_mode_endpoint: an endpoint ID 0..65535, for odrive-0.6 only (0.5 has no RxSdo), "
                f"got {ep!r} for {config.profile}"
            )

    def make_drive(self, side: str, config: DriveConfig, env: DriveEnv) -> ODriveDrive:
        return make_drive(side, config, env.max_wheel_rate_rps, env.rate_hz)

    def bus_ids(self, config: DriveConfig) -> range:
        return bus_ids(config)

    def bus_messages(self, config: DriveConfig) -> list:
        return bus_messages(config)

    def record_commands(self, config: DriveConfig, side: str) -> dict:
        return record_commands(config, side)

    def dbc_name(self) -> str:
        return DBCS[self.line].name

    def doctor_device(self, config: DriveConfig, side: str, ctx: DoctorContext) -> DeviceSpec:
        return doctor_device(config, side, ctx)


PROFILE_05 = ODriveProfile("0.5")
PROFILE_06 = ODriveProfile("0.6")
