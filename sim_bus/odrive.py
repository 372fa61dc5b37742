"""An emulated ODrive axis (firmware 0.5.x, CANSimple) for ``twip-sim --drives odrive-0.5``: the
``hal.odrive`` profile seen from the other side, with the frames of ``dbc/odrive-0.5.dbc``.

What it does, each from ODrive's ``Firmware/communication/can/can_simple.cpp`` and ``axis.cpp``
(0.5.x), never compared with a real ODrive:

* Every frame to the axis (``node_id << 5 | cmd``) feeds the watchdog. Set_Axis_State moves the
  axis (CLOSED_LOOP_CONTROL 8 only from IDLE without an axis error; IDLE 1 at any time);
  Set_Controller_Mode stores the modes; Set_Input_Torque the motor torque set point; Clear_Errors
  clears the axis error. Closed loop in TORQUE_CONTROL applies ``input_torque`` (clamped to the
  motor's ``torque_limit_nm``); any other state applies none.
* Watchdog (``enable_watchdog``, ``watchdog_timeout_s``): in closed loop, no frame for the timeout
  sets AXIS_ERROR_WATCHDOG_TIMER_EXPIRED and the axis goes IDLE (no torque) until Clear_Errors and a
  new Set_Axis_State. Off when ``watchdog_timeout_s`` is 0 (ODrive's default is off).
* Start state (``start``, ``twip-sim --drive-start``, the robot file's ``[sim] drive_start``): as a
  crash or another tool leaves the axis. ``idle`` (power-up: IDLE, POSITION_CONTROL, ODrive's
  default), ``armed`` (CLOSED_LOOP_CONTROL in TORQUE_CONTROL holding ``start_torque_nm``: a firmware
  killed while balancing, with ODrive's watchdog off by default), ``velocity`` (CLOSED_LOOP_CONTROL
  in VELOCITY_CONTROL with input_vel 0: as odrivetool or a velocity-mode program leaves it),
  ``error`` (IDLE with an axis error: 0.5 MOTOR_FAILED, 0.6 DRV_FAULT, cleared by Clear_Errors).
* VELOCITY_CONTROL in closed loop: ``torque = vel_gain * (input_vel - vel_estimate) + input_torque``
  (controller.cpp: input_torque is the feed-forward; the velocity integrator and the limits'
  ramps are left out), ``vel_gain`` ODrive's default 1/6 N m per turn/s, motor side. The torque
  follows the wheel's velocity at each sample (``answer``).
* 0.6 RxSdo/TxSdo (with ``control_mode_endpoint``, the ID the firmware's robot file names): a read
  of that endpoint is answered at once with the control mode in force (the low byte of Value);
  any other endpoint, or a write, is not answered (the real axis would: nothing here needs it).
* Cyclic frames on the simulator's clock (sim time in lockstep): Heartbeat every
  ``heartbeat_rate_ms`` (axis error, state), Get_Encoder_Estimates every ``encoder_rate_ms``
  (motor turns and turns/s as float32, from the simulated encoder: direction and gear as
  configured). A remote request (RTR) for Get_Encoder_Estimates is answered at once.

Never imports ``firmware_py``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Callable

from hal.codec import CodecSet
from hal.odrive import (
    CLOSED_LOOP,
    CONTROL_MODE,
    IDLE,
    SDO_FIELDS,
    SDO_READ,
    SDO_READ_FIELDS,
    TORQUE_CONTROL,
    odrive_database,
    watchdog_error,
)

from .config import DRIVE_STARTS as START_STATES  # where an axis may start: power-up, or as a crash leaves it

if TYPE_CHECKING:
    from hal.drives import DriveConfig

__all__ = ["ODriveAxisNode", "START_STATES", "VEL_GAIN_NM_PER_TURN_S"]

#: ODrive's default controller.config.vel_gain (0.5.x and 0.6: 1/6 N m per turn/s, motor side)
VEL_GAIN_NM_PER_TURN_S = 1.0 / 6.0
VELOCITY_CONTROL = CONTROL_MODE["VELOCITY_CONTROL"]
#: the axis error an ``error`` start shows, per firmware line (a fault Clear_Errors clears)
START_ERROR = {"0.5": "MOTOR_FAILED", "0.6": "DRV_FAULT"}

Send = Callable[[Any], None]
_TWO_PI = 2.0 * math.pi


class ODriveAxisNode:
    """One emulated ODrive axis driving wheel ``side`` ("R" or "L")."""

    __slots__ = (
        "replies",
        "start",
        "start_torque_nm",
        "vel_gain",
        "input_vel",
        "vel_motor",
        "_sdo_rx",
        "_sdo_tx",
        "_id_sdo",
        "mode_endpoint",
        "sdo_pending",
        "sdo_reads",
        "side",
        "node_id",
        "direction",
        "gear_ratio",
        "torque_limit_nm",
        "watchdog_s",
        "hb_period_s",
        "enc_period_s",
        "_hb",
        "_est",
        "_set_state",
        "_set_mode",
        "_set_torque",
        "_id_state",
        "_id_mode",
        "_id_torque",
        "_id_clear",
        "_id_est",
        "read_ids",
        "tx_ids",
        "axis_state",
        "axis_error",
        "control_mode",
        "input_mode",
        "input_torque_nm",
        "torque_nm",
        "last_rx_s",
        "next_hb_s",
        "next_enc_s",
        "tripped",
        "sync_tick",
        "hb_error",
        "hb_state",
        "wall_heartbeat",
        "good_frames",
        "bad_frames",
        "trips",
        "rev_per_rad",
        "version",
        "err_watchdog",
        "_tq",
        "tq_period_s",
        "next_tq_s",
        "_hb_zeros",
    )

    def __init__(
        self,
        side: str,
        node_id: int,
        direction: int = 1,
        gear_ratio: float = 1.0,
        torque_limit_nm: float = 12.0,
        watchdog_timeout_s: float = 0.1,
        heartbeat_rate_ms: float = 100.0,
        encoder_rate_ms: float = 2.0,
        version: str = "0.5",
        torques_rate_ms: float = 10.0,
        start: str = "idle",
        start_torque_nm: float = 0.0,
        control_mode_endpoint: int | None = None,
    ) -> None:
        if side not in ("R", "L"):
            raise ValueError(f"ODriveAxisNode.side: 'R' or 'L', got {side!r}")
        if start not in START_STATES:
            raise ValueError(f"ODriveAxisNode.start: one of {', '.join(START_STATES)}, got {start!r}")
        if control_mode_endpoint is not None and version != "0.6":
            raise ValueError("ODriveAxisNode: control_mode_endpoint needs firmware 0.6 (RxSdo/TxSdo)")
        self.start = start
        self.start_torque_nm = float(start_torque_nm)
        self.vel_gain = VEL_GAIN_NM_PER_TURN_S
        self.mode_endpoint = -1 if control_mode_endpoint is None else int(control_mode_endpoint)
        #: the server's send_reply hook after every frame routed here: the TxSdo answer
        self.replies = self.mode_endpoint >= 0
        self.sdo_reads = 0
        if not (encoder_rate_ms > 0.0 and heartbeat_rate_ms > 0.0):
            raise ValueError("ODriveAxisNode: encoder_rate_ms and heartbeat_rate_ms must be > 0")
        self.side = side
        self.node_id = int(node_id)
        self.direction = int(direction)
        self.gear_ratio = float(gear_ratio)
        self.torque_limit_nm = float(torque_limit_nm) / self.gear_ratio  # motor side
        self.watchdog_s = float(watchdog_timeout_s)
        self.hb_period_s = heartbeat_rate_ms * 1e-3
        self.enc_period_s = encoder_rate_ms * 1e-3
        self.version = version
        db = odrive_database(node_id, version)
        self.err_watchdog = watchdog_error(version)
        names = ("Heartbeat", "Get_Encoder_Estimates", "Set_Axis_State", "Set_Controller_Mode", "Set_Input_Torque")
        sdo = ("RxSdo", "TxSdo") if self.replies else ()
        c = CodecSet(db, names=names + (("Get_Torques",) if version == "0.6" else ()) + sdo)
        self._sdo_rx = c["RxSdo"] if sdo else None
        self._sdo_tx = c["TxSdo"] if sdo else None
        self._id_sdo = self._sdo_rx.frame_id if sdo else -1
        if sdo:
            self._sdo_rx.require_fields(*SDO_READ_FIELDS)
            self._sdo_tx.require_fields(*SDO_FIELDS)
        # 0.6: Get_Torques every torques_msg_rate_ms (0.6's axis.config.can.torques_msg_rate_ms)
        self._tq = c["Get_Torques"] if version == "0.6" else None
        self.tq_period_s = torques_rate_ms * 1e-3
        self._hb_zeros = (0,) * (len(c["Heartbeat"].signal_names) - 2)
        self._hb, self._est = c["Heartbeat"], c["Get_Encoder_Estimates"]
        self._set_state, self._set_mode, self._set_torque = (
            c["Set_Axis_State"],
            c["Set_Controller_Mode"],
            c["Set_Input_Torque"],
        )
        self._id_state, self._id_mode = self._set_state.frame_id, self._set_mode.frame_id
        self._id_torque = self._set_torque.frame_id
        self._id_clear = db.get_message_by_name("Clear_Errors").frame_id
        self._id_est = self._est.frame_id
        self.read_ids = frozenset(range(self.node_id << 5, (self.node_id << 5) + 32)) - {self._hb.frame_id}
        self.tx_ids = frozenset(
            (self._hb.frame_id, self._est.frame_id)
            + ((self._tq.frame_id,) if self._tq else ())
            + ((self._sdo_tx.frame_id,) if self._sdo_tx else ())
        )
        self.rev_per_rad = self.direction * self.gear_ratio / _TWO_PI
        self.good_frames = self.bad_frames = self.trips = 0
        self.reset()

    def reset(self) -> None:
        self.axis_state = IDLE
        self.axis_error = 0
        self.control_mode = 3  # POSITION_CONTROL: ODrive's default control mode
        self.input_mode = 1
        self.input_torque_nm = 0.0
        self.torque_nm = 0.0
        self.last_rx_s = 0.0
        self.next_hb_s = 0.0
        self.next_enc_s = 0.0
        self.next_tq_s = 0.0
        self.tripped = False
        self.sync_tick = 0
        self.input_vel = 0.0  # turns/s, motor side (VELOCITY_CONTROL's set point)
        self.vel_motor = 0.0  # the motor's velocity at the last sample, turns/s
        self.sdo_pending = False
        st = self.start
        if st == "armed":
            self.axis_state, self.control_mode = CLOSED_LOOP, TORQUE_CONTROL
            self.input_torque_nm = self.start_torque_nm / self.gear_ratio * self.direction
        elif st == "velocity":
            self.axis_state, self.control_mode = CLOSED_LOOP, VELOCITY_CONTROL
        elif st == "error":
            self.axis_error = self._error_bit(START_ERROR[self.version])
        self.hb_error, self.hb_state = self.axis_error, self.axis_state
        self._update_torque()
        #: the server sends the Heartbeat on the wall clock (real time, and before the first Sync
        #: in lockstep: there is no sim clock yet, and the state a crash left must show): not in answer()
        self.wall_heartbeat = False

    # the server's drive-node interface (as sim_bus.devices.MotorDriverNode)
    @property
    def cmd_id(self) -> int:
        return self._id_torque

    twip_node = None  # a DBC of its own (sim_bus.drives.EmulatedDrive)
    error_kind = "odrive"

    def error_field(self, side: str) -> tuple[int, int]:
        """(ENCODER_FAILED, or MISSING_ESTIMATE where the line has no such bit; the Axis_Error field's
        largest value)."""
        sig = odrive_database(self.node_id, self.version).get_message_by_name("Heartbeat")
        table = {str(v): int(k) for k, v in sig.get_signal_by_name("Axis_Error").choices.items()}
        return next(table[n] for n in ("ENCODER_FAILED", "MISSING_ESTIMATE") if n in table), 0xFFFFFFFF

    def set_error(self, bits: int, on: bool) -> None:
        """The axis error set, the axis IDLE (no torque); it keeps the error until Clear_Errors, as
        the real axis does: ``on`` False changes nothing."""
        if on:
            self.axis_error |= bits
            self.axis_state = IDLE
            self._update_torque()

    def _error_bit(self, name: str) -> int:
        sig = odrive_database(self.node_id, self.version).get_message_by_name("Heartbeat")
        return {str(v): int(k) for k, v in sig.get_signal_by_name("Axis_Error").choices.items()}[name]

    def _update_torque(self) -> None:
        if self.axis_state == CLOSED_LOOP and self.control_mode == TORQUE_CONTROL:
            t = self.input_torque_nm
        elif self.axis_state == CLOSED_LOOP and self.control_mode == VELOCITY_CONTROL:
            # controller.cpp: the velocity loop, input_torque its feed-forward
            t = self.vel_gain * (self.input_vel - self.vel_motor) + self.input_torque_nm
        else:
            self.torque_nm = 0.0
            return
        lim = self.torque_limit_nm
        t = lim if t > lim else (-lim if t < -lim else t)
        # wheel torque = direction * gear * motor torque
        self.torque_nm = self.direction * self.gear_ratio * t

    def on_frame(self, aid: int, data: Any, now: float, remote: bool = False) -> bool:
        """One frame to this axis at ``now`` [s]; True when the applied torque may have changed."""
        self.last_rx_s = now  # can_simple.cpp do_command: axis.watchdog_feed() for every frame
        if remote:
            return False  # answered by the server (answer_remote), nothing changes
        if aid == self._id_torque:
            if len(data) != 8:
                self.bad_frames += 1
                return False
            (self.input_torque_nm,) = self._set_torque.decode(data)
            if self.input_torque_nm != self.input_torque_nm:  # NaN: ignored
                self.input_torque_nm = 0.0
        elif aid == self._id_state:
            if len(data) != 8:
                self.bad_frames += 1
                return False
            (req,) = self._set_state.decode(data)
            req &= 0xFFFF  # can_getSignal<int32_t>(msg, 0, 16, true)
            if req == IDLE:
                self.axis_state = IDLE
            elif req == CLOSED_LOOP and self.axis_error == 0:
                self.axis_state = CLOSED_LOOP
                self.tripped = False
            elif req == CLOSED_LOOP:
                self.bad_frames += 1  # refused with an axis error (the axis stays IDLE)
        elif aid == self._id_mode:
            if len(data) != 8:
                self.bad_frames += 1
                return False
            self.control_mode, self.input_mode = self._set_mode.decode(data)
        elif aid == self._id_clear:
            self.axis_error = 0
        elif aid == self._id_sdo:
            if len(data) != 8:
                self.bad_frames += 1
                return False
            opcode, endpoint, _res, _value = self._sdo_rx.decode(data)  # SDO_READ_FIELDS
            self.sdo_pending = opcode == SDO_READ and endpoint == self.mode_endpoint
            self.good_frames += 1
            return False
        else:
            return False
        self.good_frames += 1
        self._update_torque()
        return True

    # as MotorDriverNode.on_cmd (the server routes the command ID here)
    def on_cmd(self, data: Any, now: float) -> bool:
        return self.on_frame(self._id_torque, data, now)

    def poll(self, now: float) -> bool:
        """The watchdog at ``now`` [s]; True when it trips now."""
        if self.watchdog_s > 0.0 and self.axis_state == CLOSED_LOOP and now - self.last_rx_s >= self.watchdog_s:
            self.axis_error |= self.err_watchdog
            self.axis_state = IDLE
            self.tripped = True
            self.trips += 1
            self._update_torque()
            return True
        return False

    def deadline(self) -> float:
        if self.watchdog_s > 0.0 and self.axis_state == CLOSED_LOOP:
            return self.last_rx_s + self.watchdog_s
        return math.inf

    def send_reply(self, send: Send, reading: Any, plant: Any) -> None:
        """After a frame routed here (``replies``: 0.6 with an endpoint): the TxSdo answer of a read."""
        if self.sdo_pending:
            self.sdo_pending = False
            self.sdo_reads += 1
            send(self._sdo_tx.encode(0, self.mode_endpoint, 0, self.control_mode))

    def _send_estimates(self, send: Send, reading: Any) -> None:
        if self.side == "R":
            pos, vel = reading.enc_r_rad, reading.wheel_vel_r_rps
        else:
            pos, vel = reading.enc_l_rad, reading.wheel_vel_l_rps
        k = self.rev_per_rad
        send(self._est.encode(pos * k, vel * k))

    def answer(self, send: Send, reading: Any, tick: int, t_s: float) -> None:
        """The cyclic frames due at ``t_s`` [s, the simulator's clock]: Get_Encoder_Estimates
        every encoder period, the Heartbeat every heartbeat period."""
        if self.control_mode == VELOCITY_CONTROL and self.axis_state == CLOSED_LOOP:
            # the velocity loop's torque follows the wheel (the server applies it at the next Sync)
            vel = reading.wheel_vel_r_rps if self.side == "R" else reading.wheel_vel_l_rps
            self.vel_motor = vel * self.rev_per_rad
            self._update_torque()
        if t_s + 1e-9 >= self.next_enc_s:
            self._send_estimates(send, reading)
            self.next_enc_s += self.enc_period_s
            if self.next_enc_s <= t_s:
                self.next_enc_s = t_s + self.enc_period_s
        if self._tq is not None and t_s + 1e-9 >= self.next_tq_s:
            t = self.torque_nm / (self.direction * self.gear_ratio)  # motor side, as applied
            send(self._tq.encode(self.input_torque_nm, t))
            self.next_tq_s += self.tq_period_s
            if self.next_tq_s <= t_s:
                self.next_tq_s = t_s + self.tq_period_s
        if not self.wall_heartbeat and t_s + 1e-9 >= self.next_hb_s:
            self.hb_error, self.hb_state = self.axis_error, self.axis_state
            self.send_heartbeat(send)
            self.next_hb_s += self.hb_period_s
            if self.next_hb_s <= t_s:
                self.next_hb_s = t_s + self.hb_period_s

    def fault_aliases(self) -> dict:
        """The twip drive frames whose role this axis's frames play (sim_bus.faults aliases)."""
        s = self.side
        return {f"MotorFb_{s}": self._est, f"Heartbeat_DRV_{s}": self._hb, f"MotorStatus_{s}": self._hb}

    def answer_remote(self, aid: int, send: Send, reading: Any) -> None:
        if aid == self._id_est:
            self._send_estimates(send, reading)

    def wall_tick(self, send: Send, started: bool = True) -> None:
        """The server's 10 Hz wall-clock heartbeat: in real time the axis's own (the state now),
        in lockstep the keep-alive of the last sim-clock one. Before the simulation has started
        (no Sync yet: no sim clock for the cyclic frames) 0.6's Get_Torques comes with it, so the
        torque a start state holds, and its end, are on the bus."""
        if self.wall_heartbeat:
            self.hb_error, self.hb_state = self.axis_error, self.axis_state
        self.send_heartbeat(send)
        if not started and self._tq is not None:
            send(self._tq.encode(self.input_torque_nm, self.torque_nm / (self.direction * self.gear_ratio)))

    def send_heartbeat(self, send: Send) -> None:
        """The Heartbeat with the state of the last one due on the simulator's clock: the server
        also sends it on the wall clock (10 Hz) so that a slow lockstep run keeps the firmware's
        heartbeat timeout (wall time) fed; the state it reports still changes at sim-clock
        instants only, so a lockstep run stays deterministic."""
        send(self._hb.encode(self.hb_error, self.hb_state, *self._hb_zeros))

    def send_feedback(self, send: Send, reading: Any, tick: int) -> None:  # twip-only frame
        return None

    def send_status(self, send: Send, applied_torque_nm: float) -> None:
        """After a watchdog trip (the server calls it while the drive is tripped): the Heartbeat
        with the state now, as the real axis keeps sending it (Get_Iq answers an RTR only). The
        server's decimated status slot calls it on every 5th tick too: an axis that is not tripped
        sends nothing there (its heartbeat has its own period, heartbeat_rate_ms)."""
        if not self.tripped:
            return
        self.hb_error, self.hb_state = self.axis_error, self.axis_state
        self.send_heartbeat(send)


def make_node(side: str, config: DriveConfig, watchdog_s: float, options: dict) -> ODriveAxisNode:
    """The emulated axis of ``config`` (hal.drives.DriveConfig); ``options``: encoder_rate_ms,
    heartbeat_rate_ms, watchdog_timeout_s (default ``watchdog_s``)."""
    opts = {"watchdog_timeout_s": watchdog_s, **options}
    c = config
    if c.control_mode_endpoint is not None:
        opts.setdefault("control_mode_endpoint", c.control_mode_endpoint)
    return ODriveAxisNode(
        side, c.node_id, c.direction, c.gear_ratio, c.torque_limit_nm, version=c.profile.split("-", 1)[1], **opts
    )


class ODriveSimProfile:
    """The ODrive axis emulation (sim_bus.drives): it starts in the state ``drive_start`` names."""

    has_start_state = True

    def make_node(
        self, side: str, config: DriveConfig, codecs: Any, watchdog_s: float, options: dict
    ) -> ODriveAxisNode:
        return make_node(side, config, watchdog_s, options)


SIM_PROFILE = ODriveSimProfile()
