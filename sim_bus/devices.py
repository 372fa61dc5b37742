"""Simulated devices of ``twip-sim``: motor drivers, IMU, scenario (HOST) node, truth frames and
heartbeats, each encoding its own frames (:class:`sim_bus.server.SimServer` runs them on a bus).

The protocol is ``docs/bus-protocol.md``; every frame is in ``dbc/twip.dbc``. Per control tick k the
devices answer ``Sync(k)`` with ``DriveCmd`` (at its 20 ms DBC cycle and on each change of the
command), ``MotorFb_R``, ``MotorFb_L``, ``ImuMotion``, every 5th tick ``ImuAccel``, ``MotorStatus_R/L``,
then ``TruthPose``, ``TruthVel``, ``TruthTerrain``, ``TruthTorque``, ``TruthDist``.

Hot path: every node holds its own compiled codecs (one reusable ``can.Message`` per frame ID) and
E2E protectors; no cantools call and no message construction per frame. The codec helpers
(:func:`make_codecs`, :data:`SIM_TX_NAMES`) are shared with ``sim_bus/faults.py``; this module imports
neither the fault injection nor the server.

Never imports ``firmware_py``.
"""

from __future__ import annotations

import math
from typing import Any, Callable

from hal.codec import CodecSet
from hal.dbc import default_database
from hal.drivecmd import DRIVE_PERIOD_S as _DRIVE_PERIOD_S
from hal.drivecmd import DriveCmdTx
from hal.e2e import VALID, E2EChecker, E2EProtector, E2EStatus
from hal.protocol import ControlMode, DriveMode, DriveState, ImuStatus, NmtState

from .plant import Plant, PlantParams
from .scenarios import Scenario
from .sensors import SensorReading
from .world import payload_of

__all__ = [
    "MotorDriverNode",
    "ImuNode",
    "ScenarioNode",
    "TruthNode",
    "HeartbeatNode",
    "make_codecs",
    "wrap_int24",
    "SIM_TX_NAMES",
    "STATE_PRE_OPERATIONAL",
    "STATE_OPERATIONAL",
    "STATE_STOPPED",
]

# NMT-like heartbeat states (Heartbeat_*_State) and the drive's own state (MotorFb_*_State), as
# plain ints from the DBC's value tables
STATE_STOPPED, STATE_OPERATIONAL, STATE_PRE_OPERATIONAL = (
    int(NmtState[n]) for n in ("STOPPED", "OPERATIONAL", "PRE_OPERATIONAL")
)
DRV_OFF, DRV_TORQUE, DRV_WATCHDOG = (int(DriveState[n]) for n in ("OFF", "TORQUE", "WATCHDOG_TRIPPED"))
_DRV_FAULT = int(DriveState.FAULT)
_CMD_OFF, _CMD_TORQUE = int(DriveMode.OFF), int(DriveMode.TORQUE)  # MotorCmd_*_Mode
_IMU_OK, _IMU_SATURATED = int(ImuStatus.OK), int(ImuStatus.SATURATED)
_MODE_PID = int(ControlMode.PID)  # DriveCmd_Mode the scenario host sends
MOTOR_CMD_FIELDS = ("Crc", "Alive", "Mode", "TorqueCmd", "Tick")  # a MotorCmd as decoded (require_fields)

# MotorStatus_*_Faults bit of a tripped command watchdog (docs/bus-protocol.md, "Watchdog": bit 0)
FAULT_WATCHDOG = 1 << 5  # bit 5: command watchdog (dbc/twip.dbc, MotorStatus_*_Faults)

IMU_ACCEL_DECIMATION = 5  # ImuAccel every 5th tick
DRIVE_PERIOD_S = _DRIVE_PERIOD_S  # DriveCmd's GenMsgCycleTime, s (hal.drivecmd)
_TWO_PI = 2.0 * math.pi

#: Every frame the simulator sends (its TX IDs are registered in the NodeBus to drop the echo).
SIM_TX_NAMES = (
    "DriveCmd",
    "MotorFb_R",
    "MotorFb_L",
    "ImuMotion",
    "ImuAccel",
    "MotorStatus_R",
    "MotorStatus_L",
    "TruthPose",
    "TruthVel",
    "TruthTerrain",
    "TruthTorque",
    "TruthDist",
    "Heartbeat_DRV_R",
    "Heartbeat_DRV_L",
    "Heartbeat_IMU",
    "Heartbeat_SIM",
    "Heartbeat_HOST",
)

Send = Callable[[Any], None]


def make_codecs() -> CodecSet:
    """A fresh compiled codec set (its reusable messages belong to one sender only)."""
    return CodecSet(default_database())


def wrap_int24(counts: int) -> int:
    """Encoder counts wrapped into the int24 two's-complement range of MotorFb_*_Position."""
    return ((int(counts) + 0x800000) & 0xFFFFFF) - 0x800000


class MotorDriverNode:
    """One simulated wheel motor driver (``side`` "R" or "L").

    Receives ``MotorCmd_<side>`` (E2E checked: a frame whose status is not INITIAL/OK/OK_SOME_LOST
    is ignored; WRONG_CRC, WRONG_SEQUENCE, WRONG_LENGTH and unknown modes count in ``bad_frames``,
    REPEATED in ``repeated``). Holds the commanded torque ``torque_nm``. The command watchdog
    (wall clock, ``watchdog_s``) arms on the first valid command; when it trips the torque drops to
    zero, ``state`` becomes 2 and bit 5 (command watchdog) of the faults is set; the next valid command re-arms it.
    """

    replies = False  # no frame answers each command (the server's send_reply hook)
    error_kind = "twip"  # sim_bus.drives.EmulatedDrive

    __slots__ = (
        "side",
        "watchdog_s",
        # codecs
        "_cmd",
        "_fb",
        "_status",
        "checker",
        "_fb_tx",
        # States
        "torque_nm",
        "state",
        "faults",
        "armed",
        "tripped",
        "last_cmd_s",
        "cmd_tick",
        "sync_tick",
        # Counters
        "good_frames",
        "bad_frames",
        "repeated",
        "trips",
        # constants reported in MotorStatus
        "bus_voltage_v",
        "temperature_degc",
    )

    def __init__(self, side: str, codecs: CodecSet | None = None, watchdog_s: float = 0.1) -> None:
        if side not in ("R", "L"):
            raise ValueError(f"MotorDriverNode.side: must be 'R' or 'L', got {side!r}")
        if not (watchdog_s > 0.0 and math.isfinite(watchdog_s)):
            raise ValueError(f"MotorDriverNode.watchdog_s: must be a finite number > 0 s, got {watchdog_s!r}")
        codecs = make_codecs() if codecs is None else codecs
        self.side = side
        self.watchdog_s = float(watchdog_s)
        self._cmd = codecs[f"MotorCmd_{side}"]
        self._fb = codecs[f"MotorFb_{side}"]
        self._status = codecs[f"MotorStatus_{side}"]
        self._cmd.require_fields(*MOTOR_CMD_FIELDS)
        self.checker = E2EChecker(self._cmd)
        self._fb_tx = E2EProtector(self._fb)
        self.bus_voltage_v = 24.0  # [V] nominal supply
        self.temperature_degc = 25.0  # [degC]
        self.good_frames = 0
        self.bad_frames = 0
        self.repeated = 0
        self.trips = 0
        self.reset()

    def reset(self) -> None:
        self.torque_nm = 0.0
        self.state = DRV_OFF
        self.faults = 0
        self.armed = False
        self.tripped = False
        self.last_cmd_s = 0.0
        self.cmd_tick = -1
        self.sync_tick = 0

    @property
    def cmd_id(self) -> int:
        return self._cmd.frame_id

    @property
    def twip_node(self) -> str:
        """The twip DBC node it is (sim_bus.drives.EmulatedDrive)."""
        return f"DRV_{self.side}"

    def error_field(self, side: str) -> tuple[int, int]:
        """(the bit MotorStatus_*_Faults' DBC comment calls "encoder error", the field's largest value)."""
        from hal.catalogue import bit_names

        msg = default_database().get_message_by_name(f"MotorStatus_{self.side}")
        field = next(s for s in msg.signals if s.name.endswith("_Faults"))
        names = {n: b for b, n in bit_names(field).items()}
        return names["encoder error"], (1 << field.length) - 1

    def set_error(self, bits: int, on: bool) -> None:
        """The driver reports ``bits`` in its faults, in state FAULT with no torque (or no longer)."""
        if on:
            self.faults |= bits
            self.state = _DRV_FAULT
            self.torque_nm = 0.0
        else:
            self.faults &= ~bits
            self.state = DRV_OFF

    def on_cmd(self, data: Any, now: float) -> bool:
        """Handle one received MotorCmd payload at wall time ``now`` [s]; True if applied."""
        st = self.checker.check(data)
        if st not in VALID:
            if st is E2EStatus.REPEATED:
                self.repeated += 1
            else:
                self.bad_frames += 1
            return False
        _crc, _alive, mode, torque_nm, tick = self._cmd.decode(data)  # MOTOR_CMD_FIELDS
        if mode == _CMD_TORQUE:
            self.torque_nm = torque_nm
            self.state = DRV_TORQUE
        elif mode == _CMD_OFF:
            self.torque_nm = 0.0
            self.state = DRV_OFF
        else:
            self.bad_frames += 1
            return False
        self.cmd_tick = tick
        self.last_cmd_s = now
        self.armed = True
        if self.tripped:
            self.tripped = False
            self.faults &= ~FAULT_WATCHDOG
        self.good_frames += 1
        return True

    # the server's drive-node interface (as sim_bus.odrive.ODriveAxisNode)
    @property
    def read_ids(self) -> frozenset:
        return frozenset((self._cmd.frame_id,))

    @property
    def tx_ids(self) -> frozenset:
        return frozenset((self._fb.frame_id, self._status.frame_id))

    def on_frame(self, aid: int, data: Any, now: float, remote: bool = False) -> bool:
        return False if remote else self.on_cmd(data, now)

    def answer(self, send: Send, reading: SensorReading, tick: int, t_s: float) -> None:
        self.send_feedback(send, reading, tick)

    def poll(self, now: float) -> bool:
        """Check the command watchdog at wall time ``now`` [s]; True when it trips now."""
        if self.armed and not self.tripped and now - self.last_cmd_s >= self.watchdog_s:
            self.tripped = True
            self.torque_nm = 0.0
            self.state = DRV_WATCHDOG
            self.faults |= FAULT_WATCHDOG
            self.trips += 1
            return True
        return False

    def deadline(self) -> float:
        """Wall time [s] at which the watchdog would trip (inf when not armed or tripped)."""
        if self.armed and not self.tripped:
            return self.last_cmd_s + self.watchdog_s
        return math.inf

    def send_feedback(self, send: Send, reading: SensorReading, tick: int) -> None:
        """MotorFb_<side> of the sample ``reading`` for Sync tick ``tick``."""
        if self.side == "R":
            pos, vel = reading.enc_r_counts, reading.wheel_vel_r_rps
        else:
            pos, vel = reading.enc_l_counts, reading.wheel_vel_l_rps
        msg = self._fb.encode(0, 0, self.state, ((pos + 0x800000) & 0xFFFFFF) - 0x800000, vel, tick & 0xFF)
        self._fb_tx.protect(msg.data)
        send(msg)

    def send_status(self, send: Send, applied_torque_nm: float) -> None:
        """MotorStatus_<side>: measured (= applied) torque, faults, supply, temperature, tick."""
        send(
            self._status.encode(
                applied_torque_nm, self.faults, self.bus_voltage_v, self.temperature_degc, self.sync_tick & 0xFFFF
            )
        )


class ImuNode:
    """The simulated IMU: ``ImuMotion`` every tick, ``ImuAccel`` every 5th tick (k % 5 == 0).

    The plant has no roll and no lateral specific force model: ``AccY`` and ``Roll`` are 0.
    ``ImuMotion_Status`` is 2 (SATURATED) when a value exceeds its field, else 0 (OK).
    """

    __slots__ = ("_motion", "_accel", "_motion_tx", "_accel_tx", "decimation", "_max_pitch", "_max_rate")

    def __init__(self, codecs: CodecSet | None = None, decimation: int = IMU_ACCEL_DECIMATION) -> None:
        codecs = make_codecs() if codecs is None else codecs
        self._motion = codecs["ImuMotion"]
        self._accel = codecs["ImuAccel"]
        self._motion_tx = E2EProtector(self._motion)
        self._accel_tx = E2EProtector(self._accel)
        self.decimation = int(decimation)
        # the fields' largest values (the DBC's ranges): beyond them the IMU reports SATURATED
        sig = {x.name: x for x in self._motion.signals}
        self._max_pitch = sig["ImuMotion_Pitch"].maximum
        self._max_rate = min(sig["ImuMotion_PitchRate"].maximum, sig["ImuMotion_YawRate"].maximum)

    def send_motion(self, send: Send, reading: SensorReading, tick: int) -> None:
        p = reading.imu_pitch_rad
        w = reading.imu_pitch_rate_rps
        q = reading.imu_yaw_rate_rps
        r = self._max_rate
        status = _IMU_SATURATED if (abs(w) > r or abs(q) > r or abs(p) > self._max_pitch) else _IMU_OK
        msg = self._motion.encode(0, 0, status, p, w, q, tick & 0xFF)
        self._motion_tx.protect(msg.data)
        send(msg)

    def send_accel(self, send: Send, reading: SensorReading, tick: int) -> None:
        if tick % self.decimation:
            return
        msg = self._accel.encode(0, 0, reading.imu_acc_x_mps2, 0.0, reading.imu_acc_z_mps2, 0.0)
        self._accel_tx.protect(msg.data)
        send(msg)


class ScenarioNode:
    """The HOST played by the scenario: payload events and drive commands on sim time.

    ``update(plant, t_s)`` applies the payload events with ``t_ev <= t_s`` and selects the command
    in force at ``t_s`` (the same 1e-9 s tolerance and order as ``tools/inprocess.py``);
    ``send_drive`` sends ``DriveCmd`` (Enable 1, Mode 0, VelRef, YawRateRef, E2E).
    """

    __slots__ = (
        "scenario",
        "events",
        "ev_i",
        "cmds",
        "cmd_i",
        "v_ref_mps",
        "yaw_rate_ref_rps",
        "_drive",
        "mode",
        "_sent_v",
        "_sent_q",
        "_next_drive_s",
        "drive_period_s",
        "enable_edge",
        "_edge_pending",
    )

    def __init__(
        self,
        scenario: Scenario,
        codecs: CodecSet | None = None,
        drive_period_s: float = DRIVE_PERIOD_S,
        enable_edge: bool = False,
    ) -> None:
        #: a host for a firmware that arms on a rising edge only (robot file [host] enable = "edge"):
        #: its first DriveCmd has Enable 0, the next (one tick later) Enable 1
        self.enable_edge = bool(enable_edge)
        codecs = make_codecs() if codecs is None else codecs
        if not drive_period_s >= 0.0:
            raise ValueError(f"drive_period_s must be >= 0 s, got {drive_period_s!r}")
        self.drive_period_s = float(drive_period_s)
        self.scenario = scenario
        self.events = tuple(sorted(scenario.payload_events, key=lambda e: e.t_s))
        self.cmds = tuple(scenario.commands)
        if not self.cmds:
            raise ValueError(f"scenario {scenario.name!r} has no commands")
        self._drive = DriveCmdTx(codecs)  # the one DriveCmd encoder (twip host uses it too)
        self.mode = _MODE_PID
        self.reset()

    def reset(self) -> None:
        self.ev_i = 0
        self.cmd_i = 0
        self._sent_v = self._sent_q = math.nan  # nothing sent yet: the first answer sends
        self._next_drive_s = -math.inf
        self._edge_pending = self.enable_edge
        self.v_ref_mps = self.cmds[0].v_ref_mps
        self.yaw_rate_ref_rps = self.cmds[0].yaw_rate_ref_rps

    def update(self, plant: Plant, t_s: float) -> None:
        events = self.events
        while self.ev_i < len(events) and events[self.ev_i].t_s <= t_s + 1e-9:
            plant.set_payload(payload_of(events[self.ev_i]))
            self.ev_i += 1
        cmds = self.cmds
        while self.cmd_i + 1 < len(cmds) and cmds[self.cmd_i + 1].t_s <= t_s + 1e-9:
            self.cmd_i += 1
        c = cmds[self.cmd_i]
        self.v_ref_mps = c.v_ref_mps
        self.yaw_rate_ref_rps = c.yaw_rate_ref_rps

    def send_drive(self, send: Send, t_s: float, always: bool = False) -> None:
        """``DriveCmd`` every ``drive_period_s`` of sim time (default its DBC cycle time,
        ``DRIVE_PERIOD_S``; 0: on every Sync) and at once whenever the command changes
        (cycle-and-on-change), so the firmware applies a new reference on the tick it takes effect,
        as ``tools/inprocess.py`` does. ``always``: send now regardless."""
        v, q = self.v_ref_mps, self.yaw_rate_ref_rps
        if not always and v == self._sent_v and q == self._sent_q and t_s < self._next_drive_s:
            return
        cyclic = v == self._sent_v and q == self._sent_q and not always
        self._sent_v, self._sent_q = v, q
        nxt = self._next_drive_s + self.drive_period_s
        # the cycle keeps its own schedule (no drift when Syncs come at jittered wall-clock times);
        # a change, or a cycle already missed by more than a period, restarts it from now
        self._next_drive_s = nxt if cyclic and t_s < nxt else t_s + self.drive_period_s - 1e-9
        enable = 1
        if self._edge_pending:  # Enable 0 now, Enable 1 on the next answer
            self._edge_pending = False
            enable = 0
            self._next_drive_s = -math.inf
        send(self._drive.encode(self.mode, enable, False, v, q))


class TruthNode:
    """Simulator-only truth frames: TruthPose, TruthVel, TruthTerrain, TruthTorque, TruthDist.

    TruthDist is the true lumped disturbance D of ``M0(theta) q'' + N0(theta, q') = B tau + D`` in
    the coordinates [x, theta, psi] of the firmware's NDOB: M0, N0 the flat-ground model of the
    robot without payload (the plant's own base parameters, alpha = 0), q'' the plant's true
    accelerations at the sample and tau the torques actually applied. So D collects slope,
    payload, friction and the motor lag's part of the applied torque.
    """

    __slots__ = (
        "_pose",
        "_vel",
        "_terrain",
        "_torque",
        "_dist",
        "_m11",
        "_m22",
        "_m33_0",
        "_dd",
        "_mbl",
        "_mbgl",
        "_inv_r",
        "_hd_r",
    )

    def __init__(self, params: PlantParams | None = None, codecs: CodecSet | None = None) -> None:
        params = PlantParams() if params is None else params
        codecs = make_codecs() if codecs is None else codecs
        self._pose = codecs["TruthPose"]
        self._vel = codecs["TruthVel"]
        self._terrain = codecs["TruthTerrain"]
        self._torque = codecs["TruthTorque"]
        self._dist = codecs["TruthDist"]
        p = params
        r = p.r_wheel_m
        self._m11 = p.m_body_kg + 2.0 * p.m_wheel_kg + 2.0 * p.j_wheel_kgm2 / (r * r)
        self._m22 = p.m_body_kg * p.l_com_m**2 + p.i2_kgm2
        self._m33_0 = (
            p.i3_kgm2 + 2.0 * p.k_wheel_kgm2 + 0.5 * p.d_track_m**2 * (p.m_wheel_kg + p.j_wheel_kgm2 / (r * r))
        )
        self._dd = p.i3_kgm2 - p.i1_kgm2 - p.m_body_kg * p.l_com_m**2
        self._mbl = p.m_body_kg * p.l_com_m
        self._mbgl = p.m_body_kg * p.g_mps2 * p.l_com_m
        self._inv_r = 1.0 / r
        self._hd_r = 0.5 * p.d_track_m / r

    def disturbance(self, plant: Plant) -> tuple[float, float, float]:
        """(D1 [N], D2 [N m], D3 [N m]) at the plant's current state."""
        th = plant.theta_rad
        xd = plant.v_mps
        thd = plant.theta_rate_rps
        psd = plant.yaw_rate_rps
        s = math.sin(th)
        c = math.cos(th)
        mbl = self._mbl
        dd = self._dd
        m12 = mbl * c
        m33 = self._m33_0 - dd * s * s
        n1 = -mbl * s * (thd * thd + psd * psd)
        n2 = dd * s * c * psd * psd - self._mbgl * s
        n3 = mbl * s * xd * psd - 2.0 * dd * s * c * thd * psd
        tr = plant.tau_r_applied_nm
        tl = plant.tau_l_applied_nm
        ts = tr + tl
        xdd = plant.xdd_mps2
        thdd = plant.thetadd_rps2
        d1 = self._m11 * xdd + m12 * thdd + n1 - ts * self._inv_r
        d2 = m12 * xdd + self._m22 * thdd + n2 + ts
        d3 = m33 * plant.psidd_rps2 + n3 - self._hd_r * (tr - tl)
        return d1, d2, d3

    def send_truth(self, send: Send, plant: Plant, tick: int, sim_time_us: int) -> None:
        psi = plant.psi_rad
        if not -math.pi <= psi < math.pi:
            psi = (psi + math.pi) % _TWO_PI - math.pi
        send(self._pose.encode(plant.x_m, plant.theta_rad, psi))
        t16 = tick & 0xFFFF
        send(self._vel.encode(plant.v_mps, plant.theta_rate_rps, plant.yaw_rate_rps, t16))
        s = plant.s_m
        send(self._terrain.encode(plant.alpha_rad, s, plant.terrain.height_m(s)))
        send(self._torque.encode(plant.tau_r_applied_nm, plant.tau_l_applied_nm, sim_time_us & 0xFFFFFFFF))
        d1, d2, d3 = self.disturbance(plant)
        send(self._dist.encode(d1, d2, d3, t16))


class HeartbeatNode:
    """Heartbeats of the simulated nodes DRV_R, DRV_L, IMU, SIM, HOST (one state for all)."""

    NODES = ("DRV_R", "DRV_L", "IMU", "SIM", "HOST")

    __slots__ = ("_codecs", "counter", "state")

    def __init__(self, codecs: CodecSet | None = None, nodes: tuple[str, ...] | None = None) -> None:
        codecs = make_codecs() if codecs is None else codecs
        self._codecs = tuple(codecs[f"Heartbeat_{n}"] for n in (self.NODES if nodes is None else nodes))
        self.counter = 0
        self.state = STATE_PRE_OPERATIONAL

    def send_all(self, send: Send, state: int | None = None) -> None:
        st = self.state if state is None else state
        c = self.counter
        for codec in self._codecs:
            send(codec.encode(st, c))
        self.counter = (c + 1) & 0xFFFF


class TwipSimProfile:
    """The twip drive's emulated node (sim_bus.drives): no state of its own to start in."""

    has_start_state = False

    def make_node(self, side: str, config: Any, codecs: CodecSet, watchdog_s: float, options: dict) -> MotorDriverNode:
        return MotorDriverNode(side, codecs, watchdog_s)


SIM_PROFILE = TwipSimProfile()
