"""Simulated bus nodes of ``twip-sim``: motor drivers, IMU, scenario (HOST) node, truth frames,
heartbeats, and :class:`SimServer` that runs them against a python-can bus.

The protocol is ``docs/bus-protocol.md``; every frame is in ``dbc/twip.dbc``. One control tick k:
FW sends ``Sync(k)``; the simulator answers with ``DriveCmd`` (at its 20 ms DBC cycle and on each
change of the command), ``MotorFb_R``, ``MotorFb_L``, ``ImuMotion``, every 5th tick ``ImuAccel``, ``MotorStatus_R/L``, then ``TruthPose``, ``TruthVel``,
``TruthTerrain``, ``TruthTorque``, ``TruthDist``; FW answers with ``MotorCmd_R/L`` for tick k.

Two clocks:

* lockstep (default): on a new ``Sync(k)`` physics first advances one period per new tick
  (``Sync_PeriodUs``) with the torques last commanded, then the scenario's payload events and the
  command due at t_k are applied, then the devices sample and answer. The order per tick is that
  of ``tools/inprocess.py`` (events, command, sample; torques act over [t_k, t_k+1]), so a
  lockstep bus run reproduces the one-process run. A repeated ``Sync(k)`` is answered again (fresh
  E2E alive counters, same values) without advancing or re-sampling.
* real time: physics follows ``time.perf_counter()`` from the first Sync on, advanced in whole
  physics substeps before each sample, before each torque change and on receive timeouts; a Sync
  makes the devices sample now.

Hot path: every node holds its own compiled codecs (one reusable ``can.Message`` per frame ID) and
E2E protectors; no cantools call and no message construction per frame.

Never imports ``firmware_py``.
"""

from __future__ import annotations

import logging
import math
import time
from functools import lru_cache
from typing import Any, Callable

from hal.bus import NodeBus
from hal.codec import CodecSet
from hal.e2e import VALID, E2EChecker, E2EProtector, E2EStatus

from .plant import Payload, Plant, PlantParams
from .scenarios import Scenario
from .sensors import SensorParams, SensorReading, Sensors
from .terrain import Terrain

__all__ = [
    "MotorDriverNode",
    "ImuNode",
    "ScenarioNode",
    "TruthNode",
    "HeartbeatNode",
    "SimServer",
    "SimStats",
    "make_codecs",
    "payload_of",
    "wrap_int24",
    "SIM_TX_NAMES",
    "STATE_PRE_OPERATIONAL",
    "STATE_OPERATIONAL",
    "STATE_STOPPED",
]

# NMT-like heartbeat states (Heartbeat_*_State)
STATE_STOPPED = 4
STATE_OPERATIONAL = 5
STATE_PRE_OPERATIONAL = 127

# MotorFb_*_State
DRV_OFF = 0
DRV_TORQUE = 1
DRV_WATCHDOG = 2

# MotorStatus_*_Faults bit of a tripped command watchdog (docs/bus-protocol.md, "Watchdog": bit 0)
STATUS_EVERY_TICKS = 5  # MotorStatus_R/L on every 5th Sync
LOCKSTEP_STALL_S = 1.0  # lockstep: wall time without a Sync before the drives' watchdog clock runs on
FAULT_WATCHDOG = 1 << 5  # bit 5: command watchdog (dbc/twip.dbc, MotorStatus_*_Faults)

HEARTBEAT_PERIOD_S = 0.1  # 10 Hz of wall time
STATUS_PERIOD_S = 0.05  # MotorStatus while the watchdog is tripped: 20 Hz of wall time
IMU_ACCEL_DECIMATION = 5  # ImuAccel every 5th tick
DRIVE_PERIOD_S = 0.02  # DriveCmd's DBC cycle time (GenMsgCycleTime 20 ms)
FAST_FRAMES = 8  # frames the simulator takes back to back before its loop's bookkeeping again
DEFAULT_PERIOD_US = 2000
_MAX_GAP_TICKS = 1000  # a Sync jump beyond this is a re-numbering, not lost Syncs: advance one tick
_TWO_PI = 2.0 * math.pi

#: Every frame the simulator sends (its TX IDs are registered in the NodeBus to drop the echo).
SIM_TX_NAMES = (
    "DriveCmd", "MotorFb_R", "MotorFb_L", "ImuMotion", "ImuAccel", "MotorStatus_R", "MotorStatus_L",
    "TruthPose", "TruthVel", "TruthTerrain", "TruthTorque", "TruthDist",
    "Heartbeat_DRV_R", "Heartbeat_DRV_L", "Heartbeat_IMU", "Heartbeat_SIM", "Heartbeat_HOST",
)

Send = Callable[[Any], None]


@lru_cache(maxsize=1)
def _database():
    from hal.dbc import load_database

    return load_database()


def make_codecs() -> CodecSet:
    """A fresh compiled codec set (its reusable messages belong to one sender only)."""
    return CodecSet(_database())


def wrap_int24(counts: int) -> int:
    """Encoder counts wrapped into the int24 two's-complement range of MotorFb_*_Position."""
    return ((int(counts) + 0x800000) & 0xFFFFFF) - 0x800000


def payload_of(ev) -> Payload | None:
    """The plant payload of a scenario PayloadEvent (mass 0: taken off)."""
    if ev.mass_kg <= 0:
        return None
    return Payload(mass_kg=ev.mass_kg, forward_m=ev.forward_m, lateral_m=ev.lateral_m,
                   height_m=ev.height_m)


# --------------------------------------------------------------------------------------------------
# devices


class MotorDriverNode:
    """One simulated wheel motor driver (``side`` "R" or "L").

    Receives ``MotorCmd_<side>`` (E2E checked: a frame whose status is not INITIAL/OK/OK_SOME_LOST
    is ignored; WRONG_CRC, WRONG_SEQUENCE, WRONG_LENGTH and unknown modes count in ``bad_frames``,
    REPEATED in ``repeated``). Holds the commanded torque ``torque_nm``. The command watchdog
    (wall clock, ``watchdog_s``) arms on the first valid command; when it trips the torque drops to
    zero, ``state`` becomes 2 and bit 5 (command watchdog) of the faults is set; the next valid command re-arms it.
    """

    __slots__ = (
        "side", "watchdog_s",
        # codecs
        "_cmd", "_fb", "_status", "checker", "_fb_tx",
        # States
        "torque_nm", "state", "faults", "armed", "tripped", "last_cmd_s", "cmd_tick", "sync_tick",
        # Counters
        "good_frames", "bad_frames", "repeated", "trips",
        # constants reported in MotorStatus
        "bus_voltage_v", "temperature_degc",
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

    def on_cmd(self, data: Any, now: float) -> bool:
        """Handle one received MotorCmd payload at wall time ``now`` [s]; True if applied."""
        st = self.checker.check(data)
        if st not in VALID:
            if st is E2EStatus.REPEATED:
                self.repeated += 1
            else:
                self.bad_frames += 1
            return False
        v = self._cmd.decode(data)
        mode = v[2]
        if mode == 1:
            self.torque_nm = v[3]
            self.state = DRV_TORQUE
        elif mode == 0:
            self.torque_nm = 0.0
            self.state = DRV_OFF
        else:
            self.bad_frames += 1
            return False
        self.cmd_tick = v[4]
        self.last_cmd_s = now
        self.armed = True
        if self.tripped:
            self.tripped = False
            self.faults &= ~FAULT_WATCHDOG
        self.good_frames += 1
        return True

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
        msg = self._fb.encode(0, 0, self.state, ((pos + 0x800000) & 0xFFFFFF) - 0x800000, vel,
                              tick & 0xFF)
        self._fb_tx.protect(msg.data)
        send(msg)

    def send_status(self, send: Send, applied_torque_nm: float) -> None:
        """MotorStatus_<side>: measured (= applied) torque, faults, supply, temperature, tick."""
        send(self._status.encode(applied_torque_nm, self.faults, self.bus_voltage_v,
                                 self.temperature_degc, self.sync_tick & 0xFFFF))


class ImuNode:
    """The simulated IMU: ``ImuMotion`` every tick, ``ImuAccel`` every 5th tick (k % 5 == 0).

    The plant has no roll and no lateral specific force model: ``AccY`` and ``Roll`` are 0.
    ``ImuMotion_Status`` is 2 (SATURATED) when a value exceeds its field, else 0 (OK).
    """

    __slots__ = ("_motion", "_accel", "_motion_tx", "_accel_tx", "decimation")

    def __init__(self, codecs: CodecSet | None = None, decimation: int = IMU_ACCEL_DECIMATION) -> None:
        codecs = make_codecs() if codecs is None else codecs
        self._motion = codecs["ImuMotion"]
        self._accel = codecs["ImuAccel"]
        self._motion_tx = E2EProtector(self._motion)
        self._accel_tx = E2EProtector(self._accel)
        self.decimation = int(decimation)

    def send_motion(self, send: Send, reading: SensorReading, tick: int) -> None:
        p = reading.imu_pitch_rad
        w = reading.imu_pitch_rate_rps
        q = reading.imu_yaw_rate_rps
        status = 2 if (abs(w) > 8.19 or abs(q) > 8.19 or abs(p) > 3.2767) else 0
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

    __slots__ = ("scenario", "events", "ev_i", "cmds", "cmd_i", "v_ref_mps", "yaw_rate_ref_rps",
                 "_drive", "_drive_tx", "mode", "_sent_v", "_sent_q", "_next_drive_s", "drive_period_s")

    def __init__(self, scenario: Scenario, codecs: CodecSet | None = None,
                 drive_period_s: float = DRIVE_PERIOD_S) -> None:
        codecs = make_codecs() if codecs is None else codecs
        if not drive_period_s >= 0.0:
            raise ValueError(f"drive_period_s must be >= 0 s, got {drive_period_s!r}")
        self.drive_period_s = float(drive_period_s)
        self.scenario = scenario
        self.events = tuple(sorted(scenario.payload_events, key=lambda e: e.t_s))
        self.cmds = tuple(scenario.commands)
        if not self.cmds:
            raise ValueError(f"scenario {scenario.name!r} has no commands")
        self._drive = codecs["DriveCmd"]
        self._drive_tx = E2EProtector(self._drive)
        self.mode = 0
        self.reset()

    def reset(self) -> None:
        self.ev_i = 0
        self.cmd_i = 0
        self._sent_v = self._sent_q = math.nan  # nothing sent yet: the first answer sends
        self._next_drive_s = -math.inf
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
        self._sent_v, self._sent_q = v, q
        self._next_drive_s = t_s + self.drive_period_s - 1e-9
        msg = self._drive.encode(0, 0, self.mode, 1, 0, v, q, 0)
        self._drive_tx.protect(msg.data)
        send(msg)


class TruthNode:
    """Simulator-only truth frames: TruthPose, TruthVel, TruthTerrain, TruthTorque, TruthDist.

    TruthDist is the true lumped disturbance D of ``M0(theta) q'' + N0(theta, q') = B tau + D`` in
    the coordinates [x, theta, psi] of the firmware's NDOB: M0, N0 the flat-ground model of the
    robot without payload (the plant's own base parameters, alpha = 0), q'' the plant's true
    accelerations at the sample and tau the torques actually applied. So D collects slope,
    payload, friction and the motor lag's part of the applied torque.
    """

    __slots__ = ("_pose", "_vel", "_terrain", "_torque", "_dist",
                 "_m11", "_m22", "_m33_0", "_dd", "_mbl", "_mbgl", "_inv_r", "_hd_r")

    def __init__(self, params: PlantParams = PlantParams(), codecs: CodecSet | None = None) -> None:
        codecs = make_codecs() if codecs is None else codecs
        self._pose = codecs["TruthPose"]
        self._vel = codecs["TruthVel"]
        self._terrain = codecs["TruthTerrain"]
        self._torque = codecs["TruthTorque"]
        self._dist = codecs["TruthDist"]
        p = params
        r = p.r_wheel_m
        self._m11 = p.m_body_kg + 2.0 * p.m_wheel_kg + 2.0 * p.j_wheel_kgm2 / (r * r)
        self._m22 = p.m_body_kg * p.l_com_m ** 2 + p.i2_kgm2
        self._m33_0 = p.i3_kgm2 + 2.0 * p.k_wheel_kgm2 + 0.5 * p.d_track_m ** 2 * (p.m_wheel_kg + p.j_wheel_kgm2 / (r * r))
        self._dd = p.i3_kgm2 - p.i1_kgm2 - p.m_body_kg * p.l_com_m ** 2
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
        send(self._torque.encode(plant.tau_r_applied_nm, plant.tau_l_applied_nm,
                                 sim_time_us & 0xFFFFFFFF))
        d1, d2, d3 = self.disturbance(plant)
        send(self._dist.encode(d1, d2, d3, t16))


class HeartbeatNode:
    """Heartbeats of the simulated nodes DRV_R, DRV_L, IMU, SIM, HOST (one state for all)."""

    NODES = ("DRV_R", "DRV_L", "IMU", "SIM", "HOST")

    __slots__ = ("_codecs", "counter", "state")

    def __init__(self, codecs: CodecSet | None = None) -> None:
        codecs = make_codecs() if codecs is None else codecs
        self._codecs = tuple(codecs[f"Heartbeat_{n}"] for n in self.NODES)
        self.counter = 0
        self.state = STATE_PRE_OPERATIONAL

    def send_all(self, send: Send, state: int | None = None) -> None:
        st = self.state if state is None else state
        c = self.counter
        for codec in self._codecs:
            send(codec.encode(st, c))
        self.counter = (c + 1) & 0xFFFF


# --------------------------------------------------------------------------------------------------
# server


def _format_fault_counts(counts: dict) -> str:
    from .faults import format_counts  # fault injection hook

    return format_counts(counts)


class SimStats:
    """Counters of one :meth:`SimServer.run`."""

    __slots__ = ("ticks", "repeats", "sync_backwards", "sync_gaps", "last_tick", "sim_time_s",
                 "frames_sent", "frames_received", "bad_frames", "bad_other", "tx_errors", "own_dropped",
                 "wall_s", "exit_reason", "codec_clamps", "lag_skipped_s",
                 "faults")  # fault injection hook: counts per fault (sim_bus/faults.py)

    def __init__(self) -> None:
        self.ticks = 0  # distinct Sync ticks answered
        self.repeats = 0  # repeated Syncs answered again
        self.sync_backwards = 0  # Syncs older than the last one (ignored)
        self.sync_gaps = 0  # new Syncs that skipped ticks (physics advanced over them)
        self.last_tick = -1
        self.sim_time_s = 0.0
        self.frames_sent = 0
        self.frames_received = 0  # not counting own echoes dropped by the NodeBus
        self.bad_frames = 0  # all bad frames (set at the end): bad_other + the drivers' bad MotorCmds
        self.bad_other = 0  # Syncs of a wrong length or with period 0
        self.tx_errors = 0
        self.own_dropped = 0
        self.wall_s = 0.0
        self.exit_reason = ""
        self.codec_clamps = 0
        self.lag_skipped_s = 0.0  # real time: wall time the physics could not catch up with
        self.faults: dict = {}  # fault injection hook: {spec text: counts} (live, sim_bus/faults.py)

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__slots__}

    def summary(self) -> str:
        return (f"twip-sim: {self.exit_reason}: ticks={self.ticks} sim_time={self.sim_time_s:.3f}s "
                f"frames sent={self.frames_sent} received={self.frames_received} "
                f"bad={self.bad_frames} repeats={self.repeats} tx_errors={self.tx_errors} "
                f"wall={self.wall_s:.2f}s"
                + (f" {_format_fault_counts(self.faults)}" if self.faults else ""))  # fault hook


class SimServer:
    """The simulator on one bus: plant, sensors and every simulated node, driven by Sync.

    Parameters
    ----------
    scenario : Scenario
        Terrain, drive commands and payload events (``sim_bus.scenarios.build``).
    bus : NodeBus or can.BusABC
        Opened by the caller, who also shuts it down (``with``). The simulator's TX IDs are added
        to a NodeBus (a plain python-can bus is wrapped in one) so that its echo is dropped.
    realtime : bool
        False: lockstep (one period per new Sync tick); True: physics on the wall clock.
    watchdog_s : float
        Motor drivers' command watchdog [s of wall time].
    idle_timeout_s : float
        Exit after this long [s] without Sync once ticking has started.
    physics_rate_hz : float
        RK4 substep rate of the plant [Hz].
    log : logging.Logger or None
    max_wall_s : float or None
        Exit after this long [s] of wall time whatever happens.
    clock : callable
        Wall clock in s (``time.perf_counter``); injectable for tests.
    faults : sequence of str or FaultSpec, or None
        Fault injection (``sim_bus/faults.py``); None or empty: none (no behaviour change). The
        counts per fault are in ``stats.faults`` (live) and in the summary line.
    """

    __slots__ = (
        "scenario", "bus", "realtime", "watchdog_s", "idle_timeout_s", "physics_rate_hz", "log",
        "max_wall_s", "clock", "codecs", "plant", "sensors", "reading",
        "drv_r", "drv_l", "imu", "host", "truth", "heartbeat", "stats",
        "_sync", "_hb_fw", "_id_sync", "_id_cmd_r", "_id_cmd_l", "_id_hb_fw",
        "_started", "_last_tick", "_period_us", "_seg_t0", "_seg_n", "_sim_us", "_t_s",
        "_rt_t0", "_rt_sub", "_rt_h", "_last_sync_wall", "_stop_reason", "_tx_fail_run", "_next_status",
        "lockstep_poll_s", "faults",  # fault injection hook
    )

    def __init__(self, scenario: Scenario, bus: Any, realtime: bool = False, watchdog_s: float = 0.1,
                 idle_timeout_s: float = 2.0, physics_rate_hz: float = 2000.0, log: Any = None,
                 max_wall_s: float | None = None, clock: Callable[[], float] = time.perf_counter,
                 sensor_params: SensorParams | None = None, faults: Any = None,
                 lockstep_poll_s: float = 0.0, drive_period_s: float = DRIVE_PERIOD_S) -> None:
        if not (idle_timeout_s > 0.0):
            raise ValueError(f"SimServer.idle_timeout_s: must be > 0 s, got {idle_timeout_s!r}")
        if max_wall_s is not None and not (max_wall_s > 0.0):
            raise ValueError(f"SimServer.max_wall_s: must be > 0 s or None, got {max_wall_s!r}")
        if not 0.0 <= lockstep_poll_s <= 1.0:
            raise ValueError(f"SimServer.lockstep_poll_s: must be in [0, 1] s, got {lockstep_poll_s!r}")
        self.scenario = scenario
        self.lockstep_poll_s = float(lockstep_poll_s)
        self.realtime = bool(realtime)
        self.watchdog_s = float(watchdog_s)
        self.idle_timeout_s = float(idle_timeout_s)
        self.physics_rate_hz = float(physics_rate_hz)
        self.log = log if log is not None else logging.getLogger("twip.sim")
        self.max_wall_s = max_wall_s
        self.clock = clock
        self.codecs = codecs = make_codecs()
        # the world, exactly as tools/inprocess.make_world builds it
        terrain = Terrain.from_segments(scenario.terrain)
        params = PlantParams(friction_enabled=scenario.friction, physics_rate_hz=self.physics_rate_hz)
        self.plant = Plant(params, terrain)
        self.plant.reset()
        self.sensors = Sensors(sensor_params or SensorParams(), seed=scenario.seed)
        self.reading = self.sensors.reading
        # nodes
        self.drv_r = MotorDriverNode("R", codecs, watchdog_s)
        self.drv_l = MotorDriverNode("L", codecs, watchdog_s)
        self.imu = ImuNode(codecs)
        self.host = ScenarioNode(scenario, codecs, drive_period_s)
        self.truth = TruthNode(params, codecs)
        self.heartbeat = HeartbeatNode(codecs)
        self._sync = codecs["Sync"]
        self._hb_fw = codecs["Heartbeat_FW"]
        self._id_sync = self._sync.frame_id
        self._id_cmd_r = self.drv_r.cmd_id
        self._id_cmd_l = self.drv_l.cmd_id
        self._id_hb_fw = self._hb_fw.frame_id
        # the bus, with our own TX IDs dropped on receive
        tx_ids = [codecs[n].frame_id for n in SIM_TX_NAMES]
        # the simulator reads Sync, the motor commands and the firmware's heartbeat, nothing else
        read = {self._id_sync, self._id_cmd_r, self._id_cmd_l, self._id_hb_fw}
        ignored = [m.frame_id for m in codecs if m.frame_id not in read and m.frame_id not in tx_ids]
        if not isinstance(bus, NodeBus):
            bus = NodeBus(bus, tx_ids, ignored)
        else:
            bus.add_tx_ids(tx_ids)
            bus.add_ignored_ids(ignored)
        self.bus = bus
        self.stats = SimStats()
        self._stop_reason = ""
        self._tx_fail_run = 0
        self._next_status = math.inf
        self._reset_clock()
        # --- fault injection hook (sim_bus/faults.py): None without faults (no behaviour change) ---
        self.faults = None
        if faults:
            from .faults import FaultInjector

            self.faults = FaultInjector(faults, seed=scenario.seed, codecs=codecs, out=self._bus_send,
                                        sensors=self.sensors)
            if self.faults.extra_tx_ids:
                bus.add_tx_ids(self.faults.extra_tx_ids)
            self.stats.faults = self.faults.counts
        # --- end fault injection hook ---

    def _reset_clock(self) -> None:
        self._started = False
        self._last_tick = -1
        self._period_us = DEFAULT_PERIOD_US
        self._seg_t0 = 0.0
        self._seg_n = 0
        self._sim_us = 0
        self._t_s = 0.0
        self._rt_t0 = 0.0
        self._rt_sub = 0
        self._rt_h = 1.0 / self.physics_rate_hz
        self._last_sync_wall = 0.0

    # -- control ------------------------------------------------------------------------------
    def request_stop(self, reason: str = "stop requested") -> None:
        """Ask ``run`` to end at its next loop turn (safe from a signal handler)."""
        self._stop_reason = reason

    # -- sending ------------------------------------------------------------------------------
    def _send(self, msg) -> None:
        if self.faults is not None:  # fault injection hook: the injector sends via _bus_send
            self.faults.send(msg)
            return
        self._bus_send(msg)

    def _bus_send(self, msg) -> None:
        try:
            self.bus.send(msg)
        except Exception as exc:  # noqa: BLE001 - a transient TX failure must not kill the run
            self.stats.tx_errors += 1
            self._tx_fail_run += 1
            if self._tx_fail_run == 1:
                self.log.warning("send of 0x%X failed: %s", msg.arbitration_id, exc)
            if self._tx_fail_run > 100:
                raise
            return
        self._tx_fail_run = 0
        self.stats.frames_sent += 1

    def _answer(self, tick: int) -> None:
        """Every device's answer to Sync(tick), in the protocol's order."""
        send = self._send
        r = self.reading
        plant = self.plant
        if self.faults is not None:  # fault injection hook: flood, encoder-stuck
            self.faults.begin_answer(tick, self._t_s, r)
        self.drv_r.sync_tick = tick
        self.drv_l.sync_tick = tick
        self.host.send_drive(send, self._t_s)
        self.drv_r.send_feedback(send, r, tick)
        self.drv_l.send_feedback(send, r, tick)
        self.imu.send_motion(send, r, tick)
        self.imu.send_accel(send, r, tick)
        if tick % STATUS_EVERY_TICKS == 0:  # MotorStatus is decimated (its DBC cycle time)
            self.drv_r.send_status(send, plant.tau_r_applied_nm)
            self.drv_l.send_status(send, plant.tau_l_applied_nm)
        self.truth.send_truth(send, plant, tick, self._sim_us)
        if self.faults is not None:  # fault injection hook: delayed frames due now, after the answer
            self.faults.end_answer(tick)

    # -- physics ------------------------------------------------------------------------------
    def _apply_torques(self) -> None:
        if self.faults is not None:  # fault injection hook: driver-dead
            self.plant.command_torque(*self.faults.torques(self.drv_r.torque_nm, self.drv_l.torque_nm,
                                                           self._t_s))
            return
        self.plant.command_torque(self.drv_r.torque_nm, self.drv_l.torque_nm)

    def _drv_now(self, now: float) -> float:
        """The drivers' watchdog clock. Real time: the wall clock. Lockstep: sim time, so that a
        machine stall between two ticks is no missed command; plus the wall time beyond
        LOCKSTEP_STALL_S without any Sync, so that a dead firmware still trips the drives."""
        if self.realtime:
            return now
        stall = now - self._last_sync_wall - LOCKSTEP_STALL_S if self._started else 0.0
        return self._t_s + (stall if stall > 0.0 else 0.0)

    def _drv_wake(self, deadline: float, now: float) -> float:
        """Wall time at which a driver deadline (in the watchdog clock) falls due."""
        if self.realtime or deadline == math.inf:
            return deadline
        return self._last_sync_wall + LOCKSTEP_STALL_S + max(0.0, deadline - self._t_s)

    def _poll_watchdogs(self, now: float) -> None:
        dnow = self._drv_now(now)
        tr = self.drv_r.poll(dnow)
        tl = self.drv_l.poll(dnow)
        if tr or tl:
            self.log.warning("command watchdog tripped (R=%s L=%s) after tick %d",
                             self.drv_r.tripped, self.drv_l.tripped, self._last_tick)
            if self.realtime:
                self._rt_advance(now)
            self._apply_torques()
            self._next_status = now

    def _rt_advance(self, now: float) -> None:
        """Real time: advance the plant in whole substeps up to wall time ``now``."""
        if not self._started:
            return
        h = self._rt_h
        n = int((now - self._rt_t0) / h) - self._rt_sub
        if n < 1:
            return
        cap = int(self.physics_rate_hz)  # at most 1 s of physics per call; the rest is skipped
        if n > cap:
            skipped = n - cap
            self._rt_t0 += skipped * h
            self.stats.lag_skipped_s += skipped * h
            n = cap
        self.plant.advance(n * h)
        self._rt_sub += n
        self._t_s = self._rt_sub * h
        self._sim_us = int(round(self._t_s * 1e6))
        self.host.update(self.plant, self._t_s)

    def _on_sync(self, tick: int, period_us: int, now: float) -> None:
        st = self.stats
        if period_us <= 0:
            st.bad_other += 1
            period_us = self._period_us
        if not self._started:
            self._started = True
            self.heartbeat.state = STATE_OPERATIONAL
            self._period_us = period_us
            self._rt_t0 = now
            steps = 0
        elif tick == self._last_tick:
            st.repeats += 1
            self._last_sync_wall = now
            if self.realtime:
                self._rt_advance(now)
                if self.faults is not None:  # fault injection hook: sensor faults
                    self.faults.before_sample(self._t_s)
                self.sensors.sample(self.plant)
            self._answer(tick)
            return
        else:
            steps = (tick - self._last_tick) & 0xFFFFFFFF
            if steps >= 0x80000000:
                st.sync_backwards += 1
                return
            if steps > 1:
                st.sync_gaps += 1
                if steps > _MAX_GAP_TICKS:
                    self.log.warning("Sync jumped from %d to %d: advancing one tick", self._last_tick, tick)
                    steps = 1
        self._last_tick = tick
        self._last_sync_wall = now
        plant = self.plant
        host = self.host
        if self.realtime:
            self._rt_advance(now)
            if steps == 0:
                host.update(plant, 0.0)
        else:
            self._apply_torques()
            if period_us != self._period_us:
                self._seg_t0 = self._t_s
                self._seg_n = 0
                self._period_us = period_us
            dt = period_us * 1e-6
            for _ in range(steps):
                plant.advance(dt)
                self._seg_n += 1
                self._sim_us += period_us
                # t_k = k dt as tools/inprocess computes it (bit-identical event/command times)
                self._t_s = self._seg_t0 + self._seg_n * dt
                host.update(plant, self._t_s)
            if steps == 0:
                host.update(plant, self._t_s)
        if self.faults is not None:  # fault injection hook: sensor faults
            self.faults.before_sample(self._t_s)
        self.sensors.sample(plant)
        st.ticks += 1
        st.last_tick = tick
        self._answer(tick)

    # -- main loop ----------------------------------------------------------------------------
    def run(self) -> SimStats:
        """Serve the bus until Heartbeat_FW State 4, the idle timeout, ``max_wall_s`` or
        :meth:`request_stop`. Any exception: heartbeats State 4, then re-raised."""
        clock = self.clock
        bus = self.bus
        st = self.stats
        drv_r, drv_l = self.drv_r, self.drv_l
        take = self._take
        realtime = self.realtime
        t_start = clock()
        wall_end = math.inf if self.max_wall_s is None else t_start + self.max_wall_s
        idle = self.idle_timeout_s
        # longest recv: reacts to signals; in real time it also advances physics in the idle gaps, so a
        # Sync finds at most one substep left to integrate before the devices sample
        poll_s = 0.0005 if realtime else 0.1
        busy_s = 0.0 if realtime else self.lockstep_poll_s
        self._next_status = math.inf
        try:
            self.heartbeat.send_all(self._send)
            next_hb = t_start + HEARTBEAT_PERIOD_S
            reason = ""
            while True:
                if self._stop_reason:
                    reason = self._stop_reason
                    break
                now = clock()
                if now >= wall_end:
                    reason = "max-wall"
                    break
                if self._started and now - self._last_sync_wall >= idle:
                    reason = "idle-timeout"
                    break
                if now >= next_hb:
                    self.heartbeat.send_all(self._send)
                    next_hb += HEARTBEAT_PERIOD_S
                    if next_hb <= now:
                        next_hb = now + HEARTBEAT_PERIOD_S
                self._poll_watchdogs(now)
                if drv_r.tripped or drv_l.tripped:
                    if now >= self._next_status:
                        if drv_r.tripped:
                            drv_r.send_status(self._send, self.plant.tau_r_applied_nm)
                        if drv_l.tripped:
                            drv_l.send_status(self._send, self.plant.tau_l_applied_nm)
                        self._next_status = now + STATUS_PERIOD_S
                    wake = self._next_status
                else:
                    wake = self._drv_wake(drv_r.deadline(), now)
                    dl = self._drv_wake(drv_l.deadline(), now)
                    if dl < wake:
                        wake = dl
                if next_hb < wake:
                    wake = next_hb
                if wall_end < wake:
                    wake = wall_end
                if self._started and self._last_sync_wall + idle < wake:
                    wake = self._last_sync_wall + idle
                timeout = wake - now
                if timeout > poll_s:
                    timeout = poll_s
                elif timeout < 0.0:
                    timeout = 0.0
                msg = None
                if busy_s > 0.0 and self._started:
                    # lockstep busy-poll before blocking: an idle CPU would take its wake-up
                    # latency (tens of us on a VM) on every answer to the firmware
                    pe = clock() + (timeout if timeout < busy_s else busy_s)
                    while msg is None and clock() < pe:
                        msg = bus.recv(0.0)
                if msg is None:
                    msg = bus.recv(timeout)
                if msg is None:
                    if realtime:
                        self._rt_advance(clock())
                    continue
                # frames that are already waiting are taken at once, without the bookkeeping
                # above (a lockstep tick brings MotorCmd_R, MotorCmd_L and Sync back to back);
                # at most FAST_FRAMES in a row, so heartbeats and watchdogs keep their pace
                fast = FAST_FRAMES
                while msg is not None and not reason:
                    reason = take(msg)
                    fast -= 1
                    if fast <= 0 or self._stop_reason:
                        break
                    msg = bus.recv(0.0)
                if reason:
                    break
        except BaseException:
            self._finish(t_start, "error")
            raise
        self._finish(t_start, reason)
        return st

    def _take(self, msg) -> str:
        """Handle one received frame; returns "fw-stopped" when it is the firmware's STOPPED
        heartbeat, else ""."""
        st = self.stats
        st.frames_received += 1
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            return ""
        aid = msg.arbitration_id
        data = msg.data
        if aid == self._id_sync:
            if len(data) != 8:
                st.bad_other += 1
                return ""
            v = self._sync.decode(data)
            now = self.clock()
            self._poll_watchdogs(now)  # a trip due before this Sync acts before it
            self._on_sync(v[0], v[1], now)
        elif aid == self._id_cmd_r or aid == self._id_cmd_l:
            drv = self.drv_r if aid == self._id_cmd_r else self.drv_l
            now = self.clock()
            if self.realtime:
                self._rt_advance(now)
            if drv.on_cmd(data, self._drv_now(now)):
                self._apply_torques()
        elif aid == self._id_hb_fw:
            if len(data) == 8 and data[0] == STATE_STOPPED:
                return "fw-stopped"
        return ""

    def _finish(self, t_start: float, reason: str) -> None:
        st = self.stats
        st.exit_reason = reason
        self.heartbeat.state = STATE_STOPPED
        try:
            self.heartbeat.send_all(self._send, STATE_STOPPED)
        except Exception as exc:  # noqa: BLE001 - already ending; the bus may be gone
            self.log.warning("could not send the STOPPED heartbeats: %s", exc)
        st.wall_s = self.clock() - t_start
        st.sim_time_s = self._t_s
        st.bad_frames = st.bad_other + self.drv_r.bad_frames + self.drv_l.bad_frames
        st.own_dropped = self.bus.own_dropped
        st.codec_clamps = self.codecs.clamps
        if self.faults is not None:  # fault injection hook
            st.faults = self.faults.report()
