"""The simulator on one bus (``twip-sim``): :class:`SimServer` runs the plant, its sensors and every
simulated device (``sim_bus/devices.py``) against a python-can bus; :class:`SimStats` its counters.

The protocol is ``docs/bus-protocol.md``; every frame is in ``dbc/twip.dbc``. One control tick k:
FW sends ``Sync(k)``; the simulator answers with ``DriveCmd`` (at its 20 ms DBC cycle and on each
change of the command), ``MotorFb_R``, ``MotorFb_L``, ``ImuMotion``, every 5th tick ``ImuAccel``,
``MotorStatus_R/L``, then ``TruthPose``, ``TruthVel``, ``TruthTerrain``, ``TruthTorque``,
``TruthDist``; FW answers with ``MotorCmd_R/L`` for tick k.

Two clocks:

* lockstep (default): on a new ``Sync(k)`` physics first advances one period per new tick
  (``Sync_PeriodUs``) with the torques last commanded, then the scenario's payload events and the
  command due at t_k are applied, then the devices sample and answer. The order per tick is that
  of ``tools/inprocess.py`` (events, command, sample; torques act over [t_k, t_k+1]), so a
  lockstep bus run reproduces the one-process run. A repeated ``Sync(k)`` is answered again (fresh
  E2E alive counters, same values) without advancing or re-sampling.
  With ``host_external`` (``--host external``: twip host sends DriveCmd) a lockstep answer waits
  for the host: the answer to a Sync on the DriveCmd grid (every 20 ms of sim time, ``tick % 10
  == 0`` at 500 Hz) is sent once the host's DriveCmd for it has come (twip host on the sync clock
  sends it on that grid, after the Sync), so its command reaches the firmware in the same tick
  however late its process runs, as the scenario's commander's does: the run is deterministic.
  A host that does not answer within ``HOST_GATE_S`` (it is gone, or stalled) releases the gate
  until its next DriveCmd; a STOPPED ``Heartbeat_HOST`` (twip host ending) releases it too.
* real time: physics follows ``time.perf_counter()`` from the first Sync on, advanced in whole
  physics substeps before each sample, before each torque change and on receive timeouts; a Sync
  makes the devices sample now.

The world (plant and sensors) is :func:`sim_bus.world.make_world`'s, as for the one-process run.
Fault injection (``sim_bus/faults.py``) is imported here; it never imports the server.

Never imports ``firmware_py``.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any, Callable

from hal.bus import NodeBus
from hal.drives import default_configs
from hal.imus import DEFAULT_IMU, is_serial

from .devices import (
    DRIVE_PERIOD_S,
    SIM_TX_NAMES,
    STATE_OPERATIONAL,
    STATE_STOPPED,
    HeartbeatNode,
    ImuNode,
    ScenarioNode,
    TruthNode,
    make_codecs,
)
from .drives import make_drive_nodes
from .faults import FaultInjector, format_counts  # fault injection hook
from .scenarios import Scenario
from .sensors import SensorParams
from .world import make_world

__all__ = ["SimServer", "SimStats"]

SYNC_FIELDS = ("Tick", "PeriodUs")  # a Sync as decoded (require_fields)
STATUS_EVERY_TICKS = 5  # MotorStatus_R/L on every 5th Sync
#: real time: a receive timestamp is the frame's event time when it is at most this old when the
#: frame is handled (older: a clock step, or a transport's odd stamps; the handling time instead),
#: and at most RX_FUTURE_S ahead (the offset's measurement error)
RX_MAX_AGE_S = 0.05
RX_FUTURE_S = 0.0005
#: real time: how far behind the wall clock the physics stays while idle, in s (a frame that
#: arrived while the server was busy has its arrival still ahead of the physics: a few of the
#: handling delays' p99, ~1 ms here)
RT_IDLE_LAG_S = 0.003
#: the two reads of the server's clock around a wall-clock read must be this close for the
#: offset between the clocks to be taken (a few us when nothing preempts the reads)
WALL_OFFSET_MAX_SPREAD_S = 50e-6
#: lockstep, external host: how long an answer on the DriveCmd grid waits for the host's DriveCmd,
#: in s of wall time (less than the firmware's lockstep timeout, 1 s, so that a host gone is never
#: the firmware's missing feedback; far above a vCPU stall, 50-140 ms here)
HOST_GATE_S = 0.5
LOCKSTEP_STALL_S = 1.0  # lockstep: wall time without a Sync before the drives' watchdog clock runs on

HEARTBEAT_PERIOD_S = 0.1  # 10 Hz of wall time
STATUS_PERIOD_S = 0.05  # MotorStatus while the watchdog is tripped: 20 Hz of wall time
FAST_FRAMES = 8  # frames the simulator takes back to back before its loop's bookkeeping again
DEFAULT_PERIOD_US = 2000
_MAX_GAP_TICKS = 1000  # a Sync jump beyond this is a re-numbering, not lost Syncs: advance one tick


class SimStats:
    """Counters of one :meth:`SimServer.run`."""

    __slots__ = (
        "ticks",
        "repeats",
        "sync_backwards",
        "sync_gaps",
        "last_tick",
        "sim_time_s",
        "frames_sent",
        "frames_received",
        "bad_frames",
        "bad_other",
        "tx_errors",
        "own_dropped",
        "wall_s",
        "exit_reason",
        "codec_clamps",
        "lag_skipped_s",
        "rx_stamped",
        "rx_unstamped",
        "rx_delay_max_us",
        "rx_delay_sum_us",
        "serial_imu",
        "host_gated",
        "host_gate_timeouts",
        "faults",
    )  # fault injection hook: counts per fault (sim_bus/faults.py)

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
        # real time: frames whose event time is their receive timestamp (the kernel's), frames
        # without a usable one (the handling time instead), and how long after their arrival the
        # simulator handled them (its own wake-up latency, which a device does not have), in us
        self.rx_stamped = 0
        self.rx_unstamped = 0
        self.rx_delay_max_us = 0.0
        self.rx_delay_sum_us = 0.0
        self.serial_imu: dict | None = None  # an emulated serial IMU's samples and bytes
        # lockstep with an external host: answers that waited for its DriveCmd, and waits that
        # ended without it (HOST_GATE_S: the host stalled or gone; the run is then not deterministic)
        self.host_gated = 0
        self.host_gate_timeouts = 0
        self.faults: dict = {}  # fault injection hook: {spec text: counts} (live, sim_bus/faults.py)

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__slots__}

    def summary(self) -> str:
        return (
            f"twip-sim: {self.exit_reason}: ticks={self.ticks} sim_time={self.sim_time_s:.3f}s "
            f"frames sent={self.frames_sent} received={self.frames_received} "
            f"bad={self.bad_frames} repeats={self.repeats} tx_errors={self.tx_errors} "
            f"wall={self.wall_s:.2f}s" + (f" {format_counts(self.faults)}" if self.faults else "")
        )  # fault hook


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
        "scenario",
        "bus",
        "realtime",
        "watchdog_s",
        "idle_timeout_s",
        "physics_rate_hz",
        "log",
        "max_wall_s",
        "clock",
        "codecs",
        "plant",
        "sensors",
        "reading",
        "drv_r",
        "drv_l",
        "imu",
        "host",
        "truth",
        "heartbeat",
        "stats",
        "_sync",
        "_hb_fw",
        "_id_sync",
        "_routes",
        "_own_hb",
        "serial_imu",
        "_sim_serial",
        "_id_hb_fw",
        "_id_drive",
        "_id_hb_host",
        "_gate_wanted",
        "_gate_armed",
        "_gate_every",
        "_gate_drive_s",
        "_gate_tick",
        "_gate_deadline",
        "_started",
        "_last_tick",
        "_period_us",
        "_seg_t0",
        "_seg_n",
        "_sim_us",
        "_t_s",
        "_rt_t0",
        "_rt_h",
        "_phys_t",
        "_wall_off",
        "rx_timestamps",
        "_jit_prev_tick",
        "jitter",
        "_last_sync_wall",
        "_stop_reason",
        "_tx_fail_run",
        "_next_status",
        "lockstep_poll_s",
        "faults",  # fault injection hook
        "host_external",
    )

    def __init__(
        self,
        scenario: Scenario,
        bus: Any,
        realtime: bool = False,
        watchdog_s: float = 0.1,
        idle_timeout_s: float = 2.0,
        physics_rate_hz: float = 2000.0,
        log: Any = None,
        max_wall_s: float | None = None,
        clock: Callable[[], float] = time.perf_counter,
        sensor_params: SensorParams | None = None,
        faults: Any = None,
        lockstep_poll_s: float = 0.0,
        drive_period_s: float = DRIVE_PERIOD_S,
        drives=None,
        odrive_options: dict | None = None,
        imu_profile: str = DEFAULT_IMU,
        imu_rate_hz: float | None = None,
        imu_mount: str | None = None,
        plant_params=None,
        enable_edge: bool = False,
        jitter=None,
        rx_timestamps: bool = True,
        wheels_up: bool = False,
        stand_script=None,
        world: str = "analytic",
        host_external: bool = False,
    ) -> None:
        if not (idle_timeout_s > 0.0):
            raise ValueError(f"SimServer.idle_timeout_s: must be > 0 s, got {idle_timeout_s!r}")
        if max_wall_s is not None and not (max_wall_s > 0.0):
            raise ValueError(f"SimServer.max_wall_s: must be > 0 s or None, got {max_wall_s!r}")
        if not 0.0 <= lockstep_poll_s <= 1.0:
            raise ValueError(f"SimServer.lockstep_poll_s: must be in [0, 1] s, got {lockstep_poll_s!r}")
        self.scenario = scenario
        #: lockstep with real time's timing drawn (hal.jitter.JitterModel; twip-fw draws the same
        #: lateness, and which ticks' answers come too late: it holds those): samples at
        #: k T + lateness_k, torques act after the drawn latency
        self.jitter = jitter
        if jitter is not None and realtime:
            raise ValueError("SimServer.jitter: the lockstep jitter mode is lockstep only")
        self.lockstep_poll_s = float(lockstep_poll_s)
        #: real time: a Sync is sampled, and a command acts, at the frame's receive timestamp
        #: (python-can's, from the kernel: SO_TIMESTAMPNS on udp_multicast and socketcan), not when
        #: this process gets round to it; a device samples at the frame on its wire, and the
        #: simulator's wake-up latency (p50 ~200 us, p99 ~1 ms here) is not the robot's
        self.rx_timestamps = bool(rx_timestamps)
        self.clock = clock
        self._wall_off = time.time() - clock()
        self._measure_wall_offset()
        self.realtime = bool(realtime)
        self.watchdog_s = float(watchdog_s)
        self.idle_timeout_s = float(idle_timeout_s)
        self.physics_rate_hz = float(physics_rate_hz)
        self.log = log if log is not None else logging.getLogger("twip.sim")
        self.max_wall_s = max_wall_s
        self.codecs = codecs = make_codecs()
        # the world: sim_bus.world.make_world, as tools/inprocess builds it
        # (wheels_up: the robot on a stand, sim_bus.stand.StandWorld with stand_script, for twip bringup)
        self.plant, self.sensors = make_world(
            scenario,
            self.physics_rate_hz,
            sensor_params,
            plant_params=plant_params,
            wheels_up=wheels_up,
            stand_script=stand_script,
            world=world,  # "analytic" or "mujoco" (sim_bus.mujoco_world, docs/worlds.md)
        )
        params = self.plant.params
        self.reading = self.sensors.reading
        # nodes
        self.drv_r, self.drv_l = make_drive_nodes(drives or default_configs(), codecs, watchdog_s, odrive_options)
        self.imu = ImuNode(codecs)
        self.host = ScenarioNode(scenario, codecs, drive_period_s, enable_edge)
        #: DriveCmd and Heartbeat_HOST left to another program (twip host); the scenario node still
        #: applies the payload events
        self.host_external = bool(host_external)
        self.truth = TruthNode(params, codecs)
        twip_drives = [d.twip_node for d in (self.drv_r, self.drv_l) if d.twip_node is not None]
        #: a serial IMU (sim_bus.serial_imu) instead of ImuMotion on CAN: bytes on a pty
        self.serial_imu = None
        if is_serial(imu_profile):
            from .serial_imu import SerialImuNode

            self.serial_imu = SerialImuNode(imu_profile, imu_rate_hz, imu_mount)
        self._sim_serial = codecs["SimSerial"]
        imu_hb = ("IMU",) if self.serial_imu is None else ()
        self.heartbeat = HeartbeatNode(
            codecs, (*twip_drives, *imu_hb, "SIM", *(() if self.host_external else ("HOST",)))
        )
        #: drives with a heartbeat of their own (an ODrive's), sent on the wall clock too
        self._own_hb = tuple(d for d in (self.drv_r, self.drv_l) if d.twip_node is None)
        for d in self._own_hb:
            # before the first Sync there is no sim clock: the heartbeat shows the state now (the one
            # a crash left, and what the firmware's device wait does to it); _on_sync sets lockstep's
            d.wall_heartbeat = True
        #: frame ID -> the drive node it is for
        self._routes = {i: self.drv_r for i in self.drv_r.read_ids}
        self._routes.update({i: self.drv_l for i in self.drv_l.read_ids})
        self._sync = codecs["Sync"]
        self._sync.require_fields(*SYNC_FIELDS)
        self._hb_fw = codecs["Heartbeat_FW"]
        self._id_sync = self._sync.frame_id
        self._id_hb_fw = self._hb_fw.frame_id
        # the bus, with our own TX IDs dropped on receive
        twip_only = set()
        for side, d in (("R", self.drv_r), ("L", self.drv_l)):
            if d.twip_node is None:  # the twip drive node's frames that no drive of this bus sends
                twip_only |= {n for n in SIM_TX_NAMES if tuple(codecs[n].senders[:1]) == (f"DRV_{side}",)}
        if self.serial_imu is not None:
            twip_only |= {"ImuMotion", "ImuAccel", "Heartbeat_IMU"}
        if self.host_external:  # another program's frames: read (the lockstep gate), not own echoes
            twip_only |= {"DriveCmd", "Heartbeat_HOST"}
        tx_ids = [codecs[n].frame_id for n in SIM_TX_NAMES if n not in twip_only]
        tx_ids.append(self._sim_serial.frame_id)
        tx_ids += [*self.drv_r.tx_ids, *self.drv_l.tx_ids]
        # the simulator reads Sync, the drive commands and the firmware's heartbeat, nothing else
        read = {self._id_sync, *self._routes, self._id_hb_fw}
        #: lockstep with an external host: the answers on the DriveCmd grid wait for its DriveCmd
        #: (module docstring); armed until the host times out or stops, re-armed by its DriveCmd
        self._id_drive = codecs["DriveCmd"].frame_id
        self._id_hb_host = codecs["Heartbeat_HOST"].frame_id
        self._gate_wanted = self.host_external and not self.realtime
        self._gate_armed = self._gate_wanted
        self._gate_every = max(1, round(drive_period_s / (DEFAULT_PERIOD_US * 1e-6)))
        self._gate_drive_s = float(drive_period_s)
        self._gate_tick = -1  # the tick whose answer waits, or -1
        self._gate_deadline = math.inf
        if self._gate_wanted:
            read |= {self._id_drive, self._id_hb_host}
        ignored = [m.frame_id for m in codecs if m.frame_id not in read and m.frame_id not in tx_ids]
        if not isinstance(bus, NodeBus):
            bus = NodeBus(bus, tx_ids, ignored, read_ids=read)
        else:
            bus.add_tx_ids(tx_ids)
            bus.add_ignored_ids(ignored)
            bus.set_read_ids(read)  # socketcan: the kernel's accept list
        self.bus = bus
        self.stats = SimStats()
        self._stop_reason = ""
        self._tx_fail_run = 0
        self._next_status = math.inf
        self._reset_clock()
        # --- fault injection hook (sim_bus/faults.py): None without faults (no behaviour change) ---
        self.faults = None
        if faults:
            aliases = {}
            for d in self._own_hb:
                aliases.update(d.fault_aliases())
            self.faults = FaultInjector(
                faults,
                seed=scenario.seed,
                codecs=codecs,
                out=self._bus_send,
                sensors=self.sensors,
                aliases=aliases,
                drives=(self.drv_r, self.drv_l),  # drive-error
            )
            if self.faults.extra_tx_ids:
                bus.add_tx_ids(self.faults.extra_tx_ids)
            if self.serial_imu is not None:  # the serial IMU's bytes play ImuMotion's role
                self.serial_imu.fault = (self.faults, codecs["ImuMotion"].frame_id)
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
        self._rt_h = 1.0 / self.physics_rate_hz
        self._last_sync_wall = 0.0
        self._phys_t = 0.0  # the jitter mode's physics time (the last sample's), in s
        self._jit_prev_tick = -1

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
            sent = self.bus.send(msg)  # a NodeBus returns False for a frame the kernel refused
        except Exception as exc:  # noqa: BLE001 - a transient TX failure must not kill the run
            sent = exc
        if sent is not True and sent is not None:
            self.stats.tx_errors += 1
            self._tx_fail_run += 1
            if self._tx_fail_run == 1:
                why = "refused by the kernel (transmit queue full)" if sent is False else sent
                self.log.warning("send of 0x%X failed: %s", msg.arbitration_id, why)
            if self._tx_fail_run > 100 and isinstance(sent, Exception):
                raise sent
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
        if not self.host_external:
            self.host.send_drive(send, self._t_s)
        self.drv_r.answer(send, r, tick, self._t_s)
        self.drv_l.answer(send, r, tick, self._t_s)
        si = self.serial_imu
        if si is None:
            self.imu.send_motion(send, r, tick)
            self.imu.send_accel(send, r, tick)
        else:
            si.answer(r, plant.psi_rad, self._t_s)
            if not self.realtime:  # lockstep: the bytes of this answer, so the firmware waits for them
                send(self._sim_serial.encode(si.written, tick & 0xFFFF))
        if tick % STATUS_EVERY_TICKS == 0:  # MotorStatus is decimated (its DBC cycle time)
            self.drv_r.send_status(send, plant.tau_r_applied_nm)
            self.drv_l.send_status(send, plant.tau_l_applied_nm)
        self.truth.send_truth(send, plant, tick, self._sim_us)
        if self.faults is not None:  # fault injection hook: delayed frames due now, after the answer
            self.faults.end_answer(tick)

    # -- physics ------------------------------------------------------------------------------
    def _apply_torques(self) -> None:
        if self.faults is not None:  # fault injection hook: driver-dead
            self.plant.command_torque(*self.faults.torques(self.drv_r.torque_nm, self.drv_l.torque_nm, self._t_s))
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
            self.log.warning(
                "command watchdog tripped (R=%s L=%s) after tick %d",
                self.drv_r.tripped,
                self.drv_l.tripped,
                self._last_tick,
            )
            if self.realtime:
                self._rt_advance(now)
            self._apply_torques()
            self._next_status = now

    def _rt_advance(self, now: float, exact: bool = False) -> None:
        """Real time: advance the plant to wall time ``now``: while idle only once a physics
        substep (1/physics_rate) or more is due, and ``exact``ly at an event (a Sync: the
        devices sample at the instant it arrives; a command: its torque acts from the instant it
        arrives). Before the real-time fix (docs/realtime.md) the events too fell on the last whole substep, up to
        1/physics_rate (0.5 ms) early: a sampling jitter of its own that a robot's continuous
        physics does not have."""
        if not self._started:
            return
        h = self._rt_h
        dt = (now - self._rt_t0) - self._t_s
        if dt < (1e-6 if exact else h):
            return
        if dt > 1.0:  # at most 1 s of physics per call; the rest is skipped
            skipped = dt - 1.0
            self._rt_t0 += skipped
            self.stats.lag_skipped_s += skipped
            dt = 1.0
        self.plant.advance(dt)
        self._t_s += dt
        self._sim_us = int(round(self._t_s * 1e6))
        self.host.update(self.plant, self._t_s)

    def _event_time(self, msg, now: float) -> float:
        """Real time: when ``msg`` arrived, on this server's clock: its receive timestamp (wall
        clock, mapped by the offset measured at each heartbeat) where it is plausible (not in the
        future, at most RX_MAX_AGE_S old), else ``now``."""
        st = self.stats
        ts = msg.timestamp
        if self.rx_timestamps and ts > 0.0:
            t = ts - self._wall_off
            late = now - t
            if -RX_FUTURE_S <= late <= RX_MAX_AGE_S:
                st.rx_stamped += 1
                if late > 0.0:
                    late_us = late * 1e6
                    st.rx_delay_sum_us += late_us
                    if late_us > st.rx_delay_max_us:
                        st.rx_delay_max_us = late_us
                    return t
                return now
        st.rx_unstamped += 1
        return now

    def _measure_wall_offset(self) -> None:
        """The wall clock (receive timestamps) minus this server's clock: the wall clock read
        between two reads of the latter, the tightest of a few tries, and kept only when the two
        reads are close (a preemption in between would shift every event time by its length, and
        frames stamped "earlier" than the physics would stop it). Measured again at each heartbeat:
        NTP may slew the wall clock."""
        clock = self.clock
        best, off = math.inf, self._wall_off
        for _ in range(5):
            a = clock()
            w = time.time()
            b = clock()
            if b - a < best:
                best, off = b - a, w - 0.5 * (a + b)
        if best < WALL_OFFSET_MAX_SPREAD_S:
            self._wall_off = off

    def _lockstep_clock(self, steps: int, period_us: int, physics: bool) -> None:
        """Lockstep: the scenario's clock ``steps`` periods on (t_k = k dt as tools/inprocess
        computes it: bit-identical event and command times; a new period starts a new segment),
        the host updated at each; ``physics``: the plant advanced a period at each (plain
        lockstep; the jitter mode advances it itself, to the drawn sample times)."""
        plant, host = self.plant, self.host
        if period_us != self._period_us:
            self._seg_t0 = self._t_s
            self._seg_n = 0
            self._period_us = period_us
        dt = period_us * 1e-6
        for _ in range(steps):
            if physics:
                plant.advance(dt)
                self._sim_us += period_us
            self._seg_n += 1
            self._t_s = self._seg_t0 + self._seg_n * dt
            host.update(plant, self._t_s)
        if steps == 0:
            host.update(plant, self._t_s)

    def _jitter_advance(self, tick: int, steps: int, period_us: int) -> None:
        """Lockstep with real time's timing (hal.jitter): the scenario's clock stays k T (so its
        commands and events fall on the same ticks), the physics runs to the drawn sample time
        k T + lateness_k; the previous tick's commands (taken, not yet applied) act from that
        tick's sample + its drawn latency (capped at this sample)."""
        plant, jit = self.plant, self.jitter
        self._lockstep_clock(steps, period_us, physics=False)
        dt = period_us * 1e-6
        target = self._t_s + jit.lateness_s(tick, dt)
        acts = self._phys_t + jit.latency_s(self._jit_prev_tick) if self._jit_prev_tick >= 0 else self._phys_t
        if acts > target:
            acts = target
        if acts - self._phys_t > 1e-9:
            plant.advance(acts - self._phys_t)
            self._phys_t = acts
        self._apply_torques()
        if target - self._phys_t > 1e-9:
            plant.advance(target - self._phys_t)
            self._phys_t = target
        self._jit_prev_tick = tick
        self._sim_us = int(round(self._phys_t * 1e6))

    def _on_sync(self, tick: int, period_us: int, now: float, t_rx: float | None = None) -> None:
        """``now``: the handling time; ``t_rx``: the Sync's arrival (real time: the devices
        sample then; default ``now``)."""
        st = self.stats
        if t_rx is None:
            t_rx = now
        if period_us <= 0:
            st.bad_other += 1
            period_us = self._period_us
        if not self._started:
            self._started = True
            self.heartbeat.state = STATE_OPERATIONAL
            for d in self._own_hb:
                d.wall_heartbeat = self.realtime  # lockstep: the state changes at sim-clock instants only
            self._period_us = period_us
            self._rt_t0 = t_rx
            self._gate_every = max(1, round(self._gate_drive_s / (period_us * 1e-6)))
            steps = 0
        elif tick == self._last_tick:
            st.repeats += 1
            self._last_sync_wall = now
            if tick == self._gate_tick:
                return  # its answer waits for the host's DriveCmd (it comes once)
            if self.realtime:
                self._rt_advance(t_rx, exact=True)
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
            self._rt_advance(t_rx, exact=True)
            if steps == 0:
                host.update(plant, 0.0)
        elif self.jitter is not None:
            self._jitter_advance(tick, steps, period_us)
        else:
            self._apply_torques()
            self._lockstep_clock(steps, period_us, physics=True)
        if self.faults is not None:  # fault injection hook: sensor faults
            self.faults.before_sample(self._t_s)
        self.sensors.sample(plant)
        st.ticks += 1
        st.last_tick = tick
        if self._gate_armed and tick % self._gate_every == 0:
            self._gate_tick = tick  # answered when the host's DriveCmd comes (_take), or at the deadline
            self._gate_deadline = now + HOST_GATE_S
            return
        self._answer(tick)

    def _gate_release(self, timed_out: bool) -> None:
        """Answer the Sync that waited for the external host's DriveCmd."""
        tick = self._gate_tick
        self._gate_tick = -1
        self._gate_deadline = math.inf
        if timed_out:
            self.stats.host_gate_timeouts += 1
            if self.stats.host_gate_timeouts <= 3:
                self.log.warning(
                    "Sync %d: no DriveCmd from the external host within %g s: answered without it "
                    "(the run is not deterministic from here; no more waiting until its next DriveCmd)",
                    tick,
                    HOST_GATE_S,
                )
            self._gate_armed = False  # until the host's next DriveCmd
        else:
            self.stats.host_gated += 1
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
                    if realtime:
                        self._measure_wall_offset()
                    self.heartbeat.send_all(self._send)
                    for d in self._own_hb:
                        d.wall_tick(self._send, self._started)
                    if self.serial_imu is not None and not self._started and realtime:
                        # real time: the sensor streams before the firmware ticks; lockstep: its
                        # first bytes come with Sync(0) (pyserial flushes what came before its
                        # open, and the SimSerial count must be all the firmware can read)
                        self.serial_imu.wall_tick(self.reading, self.plant.psi_rad)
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
                if now >= self._gate_deadline:
                    self._gate_release(timed_out=True)
                if self._gate_deadline < wake:
                    wake = self._gate_deadline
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
                    if realtime:  # idle: physics a little behind the wall clock, so that the
                        # next frame's arrival (its event time) is still ahead of it
                        self._rt_advance(clock() - RT_IDLE_LAG_S)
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
            tick, period_us = self._sync.decode(data)  # SYNC_FIELDS
            now = self.clock()
            self._poll_watchdogs(now)  # a trip due before this Sync acts before it
            self._on_sync(tick, period_us, now, self._event_time(msg, now) if self.realtime else now)
        elif aid in self._routes:
            drv = self._routes[aid]
            now = self.clock()
            if self.realtime:  # the torque acts from the command's arrival
                self._rt_advance(self._event_time(msg, now), exact=True)
            if drv.on_frame(aid, data, self._drv_now(now)) and self.jitter is None:
                # (the jitter mode applies a tick's commands at their drawn latency, _on_sync)
                self._apply_torques()
            if drv.replies:  # a drive that answers every frame (CubeMars MIT): its state now
                drv.send_reply(self._send, self.reading, self.plant)
        elif aid == self._id_hb_fw:
            if len(data) == 8 and data[0] == STATE_STOPPED:
                return "fw-stopped"
        elif aid == self._id_drive:
            if self._gate_wanted:
                self._gate_armed = True
                if self._gate_tick >= 0:
                    self._gate_release(timed_out=False)
        elif aid == self._id_hb_host:
            if self._gate_wanted and len(data) >= 1 and data[0] == STATE_STOPPED:
                self._gate_armed = False  # twip host ended: no DriveCmd to wait for
                if self._gate_tick >= 0:
                    self._gate_release(timed_out=False)
        return ""

    def _finish(self, t_start: float, reason: str) -> None:
        st = self.stats
        st.exit_reason = reason
        if self.serial_imu is not None:
            st.serial_imu = {
                "profile": self.serial_imu.profile,
                "samples": self.serial_imu.samples,
                "bytes": self.serial_imu.written,
                "not_taken": self.serial_imu.full,
            }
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
