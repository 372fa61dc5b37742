"""An emulated CubeMars / T-Motor AK motor in MIT mode: the ``cubemars-mit`` profile seen from the motor.

The frames, ranges and sources are those of :mod:`hal.cubemars` (its docstring lists [M], [BK], [BKm],
[DF], [TC], [AF]); this module follows the motor firmware's published lineage, Ben Katz's mini-cheetah
controller, where the CubeMars manual is silent. What it does, and where from:

* Off (not in motor mode) at power-up; ``FF..FC`` enters motor mode, ``FF..FD`` leaves it, ``FF..FE`` sets
  the present position to zero, in any mode [M p.48; BKm onMsgReceived].
* A command frame is taken only in motor mode; one received while off is dropped [BKm: ``else if(state ==
  MOTOR_MODE) unpack_cmd``]. The last command is kept across exit and re-enter: leaving motor mode does
  not clear it [BKm: reset_foc clears the current loop only], so re-entering applies it again until a new
  command arrives. [DF] saw exactly that on AK80-6/AK80-9 ("the motor 'remembers' the last command. And
  this causes an initial kick") and sends a zero command before the exit frame.
* In motor mode the applied torque is T = Kp*(p_des - p) + Kd*(v_des - v) + t_ff [BK foc.c torque_control],
  limited to the model's torque range (the firmware limits the current to I_MAX, whose torque is the
  range's end [BK pack_reply: -I_MAX*KT*GR .. I_MAX*KT*GR]); zero when off.
* Every frame on the motor's ID, special or not, is answered by one reply [BKm, BK] on the master ID:
  byte0 the motor ID, position 16 | velocity 12 | torque 12, and on 8-byte firmware temperature and error
  code. Quantised as the firmware does: ``(int)((x - min) * (2^bits - 1) / span)`` (a C cast: truncation
  toward zero) of the unclamped value, the byte stores keeping the low bits, so position, velocity and
  torque wrap modulo 2^bits past their ranges [BK can.c pack_reply; TC: "The TMotor will wrap around to
  -max at the limits for all values it returns"]. ``single_precision=True`` does that arithmetic in
  IEEE single precision as the STM32 firmware does [BK: ``float``]; the default is double precision.
* Watchdog: the firmware's "CAN Timeout (cycles)(0 = none)" [BK fsm.c, BKm]: after more than that many
  40 kHz control cycles [BKm "This runs at 40 kHz"; BK hw_config.h DT = .000025] without a frame on its
  ID, Kp, Kd and t_ff are set to 0 (zero torque) until the next command. ``timeout_cycles=0`` (none) is
  the default: the only AK setting found [AF] is 0, and the CubeMars manual does not mention it.

Not emulated: the reported torque is the firmware's q-axis current times KT*GR, in [BKm] the filtered
``i_q_filt`` (the filter ``i_q_filt = 0.99*i_q_filt + 0.01*i_q`` per 40 kHz cycle of [BK] foc.c, a
2.5 ms time constant; [BK] itself reports the unfiltered ``i_q``); here :meth:`EmulatedAk.reply`
reports the torque it is given. The motor's silence of about a second after the zero frame ([TC]
"This code will shut off communication with the motor for about a second", [DF] waits 1.5 s) is not
emulated either.

Wheel side in, wheel side out: ``direction`` and ``gear`` are those of the :class:`hal.cubemars.CubeMarsDrive`
that talks to it (motor angle = direction * gear * wheel angle; wheel torque = direction * gear * motor
torque), applied in one factor set in ``__init__``.

The server's drive node (``twip-sim --drives cubemars-mit --drive-model NAME``): :class:`AkMotorNode` wraps one
:class:`EmulatedAk` with the interface :mod:`sim_bus.server` uses (``read_ids``/``tx_ids``, ``on_frame``,
``replies = True`` and ``send_reply``, and the rest as no-ops: MIT mode has no cyclic frame, no
heartbeat and no status frame). The reply goes out right after the frame it answers, with the wheel
position and velocity of the simulator's last sample (its sensor reading: the encoder as the plant
sampled it at the last Sync) and the torque the plant applies at that moment, i.e. before the new
command acts: [BK] packs the reply in the receive interrupt before it unpacks the command
(stm32f4xx_it.c ``CAN1_RX0_IRQHandler``). :func:`make_node` is the profile's factory for
:func:`sim_bus.server.make_drive_nodes`.

Never imports ``firmware_py``.
"""

from __future__ import annotations

import math
import struct
from typing import TYPE_CHECKING, Any, Callable

import can

from hal.cubemars import (
    DEFAULT_MODEL,
    ENTER_FRAME,
    EXIT_FRAME,
    FIELD_BITS,
    POSITION_BITS,
    REPLY_LENGTHS,
    ZERO_FRAME,
    AkModel,
    cubemars_database,
    get_model,
    master_id_for,
    reply_codec,
    uint_to_float,
)

from .config import DRIVE_STARTS as START_STATES

if TYPE_CHECKING:
    from hal.drives import DriveConfig

__all__ = ["EmulatedAk", "AkMotorNode", "make_node", "LOOP_HZ", "firmware_uint"]

Send = Callable[[Any], None]

LOOP_HZ = 40_000  # the control loop the CAN timeout counts in [BKm, BK hw_config.h DT = .000025 s]
_F32 = struct.Struct("<f")
_INT_MAX = 2**31 - 1


def _f32(x: float) -> float:
    """Round a double to the nearest single (an exact emulation of one float op when applied per op)."""
    return _F32.unpack(_F32.pack(x))[0]


def firmware_uint(x: float, x_min: float, x_max: float, bits: int, single: bool = False) -> int:
    """The firmware's float_to_uint on an unclamped value [BK math_ops.c]: a C ``(int)`` cast of
    ``(x - x_min) * (2^bits - 1) / span``, truncating toward zero; not yet reduced to ``bits`` (the
    caller's byte stores keep the low bits). NaN gives 0 and +-inf saturate, as ARM's VCVT does."""
    if single:
        r = _f32(_f32(_f32(_f32(x) - _f32(x_min)) * float((1 << bits) - 1)) / _f32(_f32(x_max) - _f32(x_min)))
    else:
        r = (x - x_min) * ((1 << bits) - 1) / (x_max - x_min)
    if r != r:
        return 0
    if r >= _INT_MAX:
        return _INT_MAX
    if r <= -_INT_MAX - 1:
        return -_INT_MAX - 1
    return int(r)


#: twip-sim --drive-start (sim_bus.config.DRIVE_STARTS): the states a crash or another host leaves
#: a "velocity" start: the damping a velocity-hold program leaves (N m s/rad, motor side; [M]'s Kd range 0..5)
START_KD = 1.0
#: an "error" start: ERROR_CODES 1, over temperature ([TC]), which a host cannot clear
START_ERROR_CODE = 1


class EmulatedAk:
    """One AK motor in MIT mode. ``on_frame`` takes what the host sends to :attr:`frame_id`;
    ``applied_torque_nm`` is what the plant gets; ``reply`` builds the frame it answers with on
    :attr:`reply_id`. Counters: ``frames`` (handled), ``commands`` (taken), ``commands_while_off``
    (dropped), ``enters``, ``exits``, ``zeros``, ``timeouts``, ``not_handled`` (not 8 bytes)."""

    __slots__ = (
        "model",
        "motor_id",
        "frame_id",
        "reply_id",
        "reply_length",
        "timeout_cycles",
        "timeout_s",
        "single_precision",
        "temperature_c",
        "error_code",
        "_k",
        "enabled",
        "p_des",
        "v_des",
        "kp",
        "kd",
        "t_ff",
        "zero_offset_rad",
        "last_motor_position_rad",
        "motor_torque_nm",
        "last_rx_s",
        "timed_out",
        "buf",
        "frames",
        "commands",
        "commands_while_off",
        "enters",
        "exits",
        "zeros",
        "timeouts",
        "not_handled",
    )

    def __init__(
        self,
        model: str | AkModel = DEFAULT_MODEL,
        motor_id: int = 1,
        master_id: int = 0,
        direction: int = 1,
        gear: float = 1.0,
        reply_length: int = 8,
        timeout_cycles: int = 0,
        single_precision: bool = False,
        temperature_c: int = 25,
        error_code: int = 0,
    ) -> None:
        if direction not in (1, -1):
            raise ValueError(f"direction must be +1 or -1, got {direction!r}")
        if not gear > 0:
            raise ValueError(f"gear must be positive, got {gear!r}")
        if reply_length not in REPLY_LENGTHS:
            raise ValueError(f"reply_length must be 6 or 8, got {reply_length!r}")
        if not 0 <= timeout_cycles <= 100_000:  # [BK] setup menu: "0 100000"
            raise ValueError(f"timeout_cycles is 0..100000, got {timeout_cycles!r}")
        self.model = get_model(model)
        self.motor_id = motor_id
        self.frame_id = motor_id
        self.reply_id = master_id
        self.reply_length = reply_length
        self.timeout_cycles = timeout_cycles
        self.timeout_s = timeout_cycles / LOOP_HZ
        self.single_precision = single_precision
        self.temperature_c = temperature_c
        self.error_code = error_code
        self._k = direction * float(gear)  # wheel -> motor angle and velocity; motor -> wheel torque
        self.buf = bytearray(reply_length)
        self.enabled = False
        self.p_des = self.v_des = self.kp = self.kd = self.t_ff = 0.0
        self.zero_offset_rad = 0.0  # motor side: the shaft angle the zero frame found
        self.last_motor_position_rad = 0.0  # motor side, before the zero offset
        self.motor_torque_nm = 0.0
        self.last_rx_s = -math.inf
        self.timed_out = False
        self.frames = self.commands = self.commands_while_off = 0
        self.enters = self.exits = self.zeros = self.timeouts = self.not_handled = 0

    def on_frame(self, data, now_s: float, frame_id: int | None = None) -> bool:
        """Take the data of a frame sent to the motor (``frame_id``, if given, must be :attr:`frame_id`).
        True if it was for this motor and handled: the motor then answers with :meth:`reply`."""
        if frame_id is not None and frame_id != self.frame_id:
            return False
        if len(data) != 8:
            self.not_handled += 1  # what the firmware makes of other lengths is not documented: not handled
            return False
        self.frames += 1
        self.last_rx_s = now_s  # any frame on its ID restarts the CAN timeout [BKm]
        if data == ENTER_FRAME:
            self.enabled = True
            self.enters += 1
        elif data == EXIT_FRAME:
            self.enabled = False
            self.exits += 1
        elif data == ZERO_FRAME:
            self.zero_offset_rad = self.last_motor_position_rad
            self.zeros += 1
        elif self.enabled:
            m = self.model
            self.p_des = uint_to_float((data[0] << 8) | data[1], m.p_min, m.p_max, POSITION_BITS)
            self.v_des = uint_to_float((data[2] << 4) | (data[3] >> 4), m.v_min, m.v_max, FIELD_BITS)
            self.kp = uint_to_float(((data[3] & 0xF) << 8) | data[4], m.kp_min, m.kp_max, FIELD_BITS)
            self.kd = uint_to_float((data[5] << 4) | (data[6] >> 4), m.kd_min, m.kd_max, FIELD_BITS)
            self.t_ff = uint_to_float(((data[6] & 0xF) << 8) | data[7], m.t_min, m.t_max, FIELD_BITS)
            self.timed_out = False
            self.commands += 1
        else:
            self.commands_while_off += 1
        return True

    def applied_torque_nm(self, position_rad: float, velocity_rps: float, now_s: float | None = None) -> float:
        """The torque the motor applies now (wheel side) at the true wheel ``position_rad`` and
        ``velocity_rps``: zero when off; with ``now_s`` and a CAN timeout set, zero once timed out."""
        k = self._k
        raw = position_rad * k
        self.last_motor_position_rad = raw
        if not self.enabled:
            self.motor_torque_nm = 0.0
            return 0.0
        if self.timeout_cycles and now_s is not None and now_s - self.last_rx_s > self.timeout_s:
            if not self.timed_out:
                self.timeouts += 1
                self.timed_out = True
            self.kp = self.kd = self.t_ff = 0.0  # [BKm] MOTOR_MODE: the commands zeroed, p_des/v_des kept
        m = self.model
        t = (
            self.kp * (self.p_des - (raw - self.zero_offset_rad))
            + self.kd * (self.v_des - velocity_rps * k)
            + self.t_ff
        )
        if t > m.t_max:
            t = m.t_max
        elif t < m.t_min:
            t = m.t_min
        self.motor_torque_nm = t
        return t * k

    def reply(self, position_rad: float, velocity_rps: float, torque_nm: float) -> bytearray:
        """The reply frame for the true wheel position, velocity and the applied (wheel) torque, quantised
        and wrapped as the firmware does; one preallocated buffer, to send on :attr:`reply_id`."""
        k = self._k
        raw = position_rad * k
        self.last_motor_position_rad = raw
        m, s = self.model, self.single_precision
        p = firmware_uint(raw - self.zero_offset_rad, m.p_min, m.p_max, POSITION_BITS, s)
        v = firmware_uint(velocity_rps * k, m.v_min, m.v_max, FIELD_BITS, s)
        t = firmware_uint(torque_nm / k, m.t_min, m.t_max, FIELD_BITS, s)
        buf = self.buf
        buf[0] = self.motor_id & 0xFF
        buf[1] = (p >> 8) & 0xFF  # uint8 stores keep the low bits: the 16-bit code wraps [BK pack_reply]
        buf[2] = p & 0xFF
        buf[3] = (v >> 4) & 0xFF
        buf[4] = (((v & 0xF) << 4) + (t >> 8)) & 0xFF  # "+" as in [BK]: a torque code past 4095 carries
        buf[5] = t & 0xFF
        if self.reply_length == 8:
            buf[6] = self.temperature_c & 0xFF
            buf[7] = self.error_code & 0xFF
        return buf


class AkMotorNode:
    """One emulated AK motor driving wheel ``side`` ("R" or "L") for :class:`sim_bus.server.SimServer`.

    ``torque_nm`` is the wheel torque the motor applies (what the server gives the plant): its
    Kp/Kd terms are evaluated at the wheel state of the last sample the node saw (the server holds a
    torque between frames), exact for the torque-only commands of the profile (Kp = Kd = 0).
    ``timeout_cycles`` is the motor's CAN timeout (default 0: none, see :class:`EmulatedAk`); with
    one set, :meth:`poll` zeroes the torque after that many 40 kHz cycles without a frame and the
    node is ``tripped`` until the next command.
    """

    replies = True  # the server calls send_reply after every frame routed here

    __slots__ = (
        "side",
        "motor_id",
        "master_id",
        "direction",
        "gear_ratio",
        "model",
        "reply_length",
        "timeout_cycles",
        "error_code",
        "ak",
        "reply_msg",
        "codec",
        "read_ids",
        "tx_ids",
        "torque_nm",
        "tripped",
        "sync_tick",
        "wall_heartbeat",
        "good_frames",
        "bad_frames",
        "trips",
        "replies_sent",
        "_answer",
        "_pos",
        "_vel",
        "start",
        "start_torque_nm",
    )

    def __init__(
        self,
        side: str,
        motor_id: int,
        direction: int = 1,
        gear_ratio: float = 1.0,
        model: str | AkModel = DEFAULT_MODEL,
        master_id: int | None = None,
        reply_length: int = 8,
        timeout_cycles: int = 0,
        error_code: int = 0,
        start: str = "idle",
        start_torque_nm: float = 0.0,
    ) -> None:
        if side not in ("R", "L"):
            raise ValueError(f"AkMotorNode.side: 'R' or 'L', got {side!r}")
        if start not in START_STATES:
            raise ValueError(f"AkMotorNode.start: one of {', '.join(START_STATES)}, got {start!r}")
        self.start = start
        self.start_torque_nm = float(start_torque_nm)
        self.side = side
        self.motor_id = int(motor_id)
        self.master_id = master_id_for(motor_id) if master_id is None else int(master_id)
        self.direction = int(direction)
        self.gear_ratio = float(gear_ratio)
        self.model = get_model(model)
        self.reply_length = int(reply_length)
        self.timeout_cycles = int(timeout_cycles)
        self.error_code = int(error_code)
        self.read_ids = frozenset((self.motor_id,))
        self.tx_ids = frozenset((self.master_id,))
        #: the reply as a compiled codec (sim_bus.faults aliases it to the twip drive's frames)
        self.codec = reply_codec(self.motor_id, self.master_id, self.model)
        self.good_frames = self.bad_frames = self.trips = self.replies_sent = 0
        self.wall_heartbeat = False
        self.reset()

    def reset(self) -> None:
        """Power-up: off, no command latched, position zero."""
        self.ak = EmulatedAk(
            self.model,
            self.motor_id,
            self.master_id,
            self.direction,
            self.gear_ratio,
            self.reply_length,
            self.timeout_cycles,
            error_code=self.error_code,
        )
        # python-can keeps the bytearray: every reply() rewrites this message's data in place
        self.reply_msg = can.Message(
            arbitration_id=self.master_id, is_extended_id=False, data=self.ak.buf, dlc=self.reply_length
        )
        self.torque_nm = 0.0
        self.tripped = False
        self.sync_tick = 0
        self._answer = False
        self._pos = self._vel = 0.0
        # the state a crash or another host left (twip-sim --drive-start): motor mode on with a
        # torque latched, or with damping (Kd, v_des 0: MIT mode's velocity hold), or an error code
        ak, st = self.ak, self.start
        if st in ("armed", "velocity"):
            ak.enabled = True
            if st == "armed":
                ak.t_ff = self.start_torque_nm / (self.direction * self.gear_ratio)  # motor side
            else:
                ak.kd = START_KD
            self.torque_nm = ak.applied_torque_nm(0.0, 0.0)
        elif st == "error" and not ak.error_code:
            ak.error_code = START_ERROR_CODE

    # -- the server's drive-node interface ------------------------------------------------------
    @property
    def cmd_id(self) -> int:
        return self.motor_id

    def on_frame(self, aid: int, data: Any, now: float, remote: bool = False) -> bool:
        """One frame to the motor at ``now`` [s, the server's drive clock]; True when the applied
        torque changed. A frame the motor takes (8 bytes on its ID) is answered by
        :meth:`send_reply`; others are counted in ``bad_frames`` and not answered."""
        if remote or aid != self.motor_id:
            self._answer = False
            return False
        ak = self.ak
        if not ak.on_frame(data, now):
            self._answer = False
            self.bad_frames += 1
            return False
        self._answer = True
        self.good_frames += 1
        if self.tripped and not ak.timed_out:
            self.tripped = False  # a command after the CAN timeout restores it [BKm]
        t = ak.applied_torque_nm(self._pos, self._vel, now)
        if t != self.torque_nm:
            self.torque_nm = t
            return True
        return False

    def on_cmd(self, data: Any, now: float) -> bool:
        return self.on_frame(self.motor_id, data, now)

    def send_reply(self, send: Send, reading: Any, plant: Any) -> None:
        """The motor's reply to the frame just taken: the wheel's position and velocity of the last
        sample, the torque the plant applies now (direction and gear as in :class:`EmulatedAk`)."""
        if not self._answer:
            return
        self._answer = False
        if self.side == "R":
            pos, vel, tq = reading.enc_r_rad, reading.wheel_vel_r_rps, plant.tau_r_applied_nm
        else:
            pos, vel, tq = reading.enc_l_rad, reading.wheel_vel_l_rps, plant.tau_l_applied_nm
        self._pos, self._vel = pos, vel
        self.ak.reply(pos, vel, tq)  # into reply_msg's bytes
        self.replies_sent += 1
        send(self.reply_msg)

    def answer(self, send: Send, reading: Any, tick: int, t_s: float) -> None:
        """MIT mode sends nothing on its own: only the wheel state is noted (for Kp/Kd terms)."""
        if self.side == "R":
            self._pos, self._vel = reading.enc_r_rad, reading.wheel_vel_r_rps
        else:
            self._pos, self._vel = reading.enc_l_rad, reading.wheel_vel_l_rps

    def poll(self, now: float) -> bool:
        """The motor's CAN timeout at ``now`` [s]: True when it trips now (only with
        ``timeout_cycles`` set: the documented default is none, and then this is never True)."""
        ak = self.ak
        if not ak.timeout_cycles or not ak.enabled or self.tripped or now - ak.last_rx_s <= ak.timeout_s:
            return False
        self.torque_nm = ak.applied_torque_nm(self._pos, self._vel, now)  # zeroes kp, kd, t_ff
        self.tripped = True
        self.trips += 1
        return True

    def deadline(self) -> float:
        ak = self.ak
        if ak.timeout_cycles and ak.enabled and not self.tripped:
            return ak.last_rx_s + ak.timeout_s
        return math.inf

    def send_status(self, send: Send, applied_torque_nm: float) -> None:
        """No status frame in MIT mode (the reply carries the torque)."""

    def send_feedback(self, send: Send, reading: Any, tick: int) -> None:
        """No cyclic feedback in MIT mode (the reply is the feedback)."""

    def wall_tick(self, send: Send, started: bool = True) -> None:
        """No heartbeat in MIT mode: the replies are the motor's only sign of life."""

    def answer_remote(self, aid: int, send: Send, reading: Any) -> None:
        """Remote frames are not part of MIT mode."""

    twip_node = None  # a DBC of its own (sim_bus.drives.EmulatedDrive)
    error_kind = "cubemars"

    def error_field(self, side: str) -> tuple[int, int]:
        """(ENCODER_FAULT, the reply's error byte's largest value)."""
        sig = cubemars_database(self.motor_id, self.master_id).get_message_by_name("AkMitReply")
        table = {str(v): int(k) for k, v in sig.get_signal_by_name("AkMitReply_Error").choices.items()}
        return table["ENCODER_FAULT"], 0xFF

    def set_error(self, bits: int, on: bool) -> None:
        """The reply's error code ``bits`` (0 when no longer ``on``), no torque while in error."""
        self.error_code = bits if on else 0
        self.ak.error_code = self.error_code
        if on:
            self.torque_nm = 0.0

    def fault_aliases(self) -> dict:
        """The twip drive frames whose role the reply plays (sim_bus.faults aliases): the feedback,
        and the heartbeat and status (the reply is the motor's sign of life and carries the torque)."""
        s, c = self.side, self.codec
        return {f"MotorFb_{s}": c, f"MotorStatus_{s}": c, f"Heartbeat_DRV_{s}": c}


def make_node(side: str, config: DriveConfig, watchdog_s: float, options: dict) -> AkMotorNode:
    """The emulated motor of ``config`` (hal.drives.DriveConfig, profile cubemars-mit). ``watchdog_s``
    (the twip drive's command watchdog) does not apply: the AK's CAN timeout is its own setting,
    none by default. The motor is ``config.model`` (the robot file's ``[drives] model``, the
    firmware's too) unless ``options`` names another in ``ak_model`` (``[sim] drive_model``: the
    motor the robot really has, to test a file that names the wrong one). ``options`` (twip-sim's
    drive options) may also hold ``ak_reply_length``, ``ak_timeout_cycles``, ``ak_error_code``;
    other keys (the ODrive's) are ignored."""
    c = config
    model = options.get("ak_model") or c.model
    if model is None:
        raise ValueError("cubemars-mit drive: no model given (DriveConfig.model, or the option ak_model)")
    return AkMotorNode(
        side,
        c.node_id,
        c.direction,
        c.gear_ratio,
        model=model,
        reply_length=options.get("ak_reply_length", 8),
        timeout_cycles=options.get("ak_timeout_cycles", 0),
        error_code=options.get("ak_error_code", 0),
        start=options.get("start", "idle"),
        start_torque_nm=options.get("start_torque_nm", 0.0),
    )


class AkSimProfile:
    """The CubeMars AK emulation (sim_bus.drives): it starts in the state ``drive_start`` names."""

    has_start_state = True

    def make_node(self, side: str, config: DriveConfig, codecs: Any, watchdog_s: float, options: dict) -> AkMotorNode:
        return make_node(side, config, watchdog_s, options)


SIM_PROFILE = AkSimProfile()
