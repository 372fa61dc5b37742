"""The host on the bus: the sender of DriveCmd and Heartbeat_HOST, and what it hears of the robot.

:class:`HostNode` owns one bus, one :class:`tools.host.logic.HostLogic` behind a lock, and two
threads:

* the **sender**, on its own clock: every DriveCmd cycle (the DBC's GenMsgCycleTime, 20 ms) it
  takes the logic's command and sends it, whether the input changed or not; an input thread
  that stalls holds the lock only for a feed, never for the cycle, so it cannot stall the
  cycle (it becomes an input loss instead). An E-stop is sent at once as well (off the
  schedule, which keeps its own time). Heartbeat_HOST goes out at its own cycle (100 ms).
  Clock ``wall``: time.monotonic, for a robot and for real-time simulation. Clock ``sync``:
  the bus's Sync frames (tick x period), for a simulator in lockstep, where sim time is not
  wall time: the cycle then comes every 20 ms of sim time, on the Sync ticks of the DriveCmd grid
  (``tick % 10 == 0`` at 500 Hz), where a lockstep simulator waits for it: deterministic runs.
  On stop, a STOPPED Heartbeat_HOST.
* the **monitor** (the receive thread): the firmware's FwStatus, FwCounters, telemetry and the
  heartbeats of every node, for the operator's view (:meth:`HostNode.snapshot`).

The DriveCmd encoding is :class:`hal.drivecmd.DriveCmdTx`, the one the simulator's scenario
commander uses.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any, Callable

from hal.codec import CodecSet
from hal.dbc import default_database
from hal.drivecmd import DRIVE_PERIOD_S, HOST_HEARTBEAT_PERIOD_S, DriveCmdTx, HostHeartbeatTx
from hal.protocol import ControlMode, Fault, FwState, NmtState

from .logic import HostCommand, HostLogic

__all__ = ["HostNode", "CLOCKS", "HEARD_NODES"]

CLOCKS = ("wall", "sync")
#: the nodes whose heartbeats the view shows present or missing
HEARD_NODES = ("FW", "DRV_R", "DRV_L", "IMU")
#: the enable edge: Enable 1 this long after the Enable 0 that precedes it (wall clock), in s; long
#: enough for a firmware tick (2 ms at 500 Hz) to see the 0, much shorter than a cycle
EDGE_GAP_S = 0.01

#: a node is missing when its heartbeat is older than this (its cycle is 100 ms), in s
HEARD_TIMEOUT_S = 0.5

_LOG = logging.getLogger("twip.host")

#: the frames the monitor reads (the view's), besides Sync on the sync clock
VIEW_NAMES = ("FwStatus", "FwCounters", "TelemRef", "TelemTorque", *(f"Heartbeat_{n}" for n in HEARD_NODES))


def read_names(clock: str) -> tuple:
    """The messages the host reads: the view's, and Sync when the sync clock follows it."""
    return (*VIEW_NAMES, "Sync") if clock == "sync" else VIEW_NAMES


class HostNode:
    """DriveCmd + Heartbeat_HOST on ``bus`` from ``logic``; ``polls``: callables ``(node, now_s)``
    run at each cycle before the command is taken (the plan input)."""

    def __init__(
        self,
        bus: Any,
        logic: HostLogic,
        clock: str = "wall",
        period_s: float = DRIVE_PERIOD_S,
        on_sent: Callable[[HostCommand, float], None] | None = None,
    ) -> None:
        if clock not in CLOCKS:
            raise ValueError(f"clock: one of {', '.join(CLOCKS)}, got {clock!r}")
        self.bus = bus
        self.logic = logic
        self.lock = threading.Lock()
        self.clock = clock
        self.period_s = float(period_s)
        self.codecs = CodecSet(default_database())
        self._drive = DriveCmdTx(self.codecs)
        self._hb = HostHeartbeatTx(self.codecs)
        self.mode = int(ControlMode.PID)
        self.polls: list[Callable[[HostNode, float], None]] = []
        self.on_sent = on_sent
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._threads: list[threading.Thread] = []
        # what the sender did
        self.sent = 0
        self.send_errors = 0
        self.last_cmd: HostCommand | None = None
        self.cycle_times: list[float] = []  # send times (s, the clock's), the last 3000
        self.cycle_late_max_s = 0.0  # wall clock: the latest a cycle went out after its schedule, in s
        # what the monitor heard (the view's data), written by the monitor thread only
        self.heard: dict[str, float] = {}
        self.fw: dict[str, Any] = {}
        self.sync_t_s: float | None = None
        self.sync_period_s = 0.002
        self._sync_tick0: int | None = None
        self._sync_now: tuple[int, float] | None = None  # the last Sync: (its tick, sync_t_s)
        self._sync_cond = threading.Condition()
        self.rx_frames = 0
        self.t0 = time.monotonic()

    # -- time ----------------------------------------------------------------------------
    def now(self) -> float:
        """The host's time in s: since start (wall), or sim time from the Sync frames (sync)."""
        if self.clock == "sync":
            return self.sync_t_s if self.sync_t_s is not None else 0.0
        return time.monotonic() - self.t0

    def firmware_up(self) -> bool:
        """The firmware runs: its Syncs (sync clock), or a fresh FwStatus READY or BALANCING (wall)."""
        if self.clock == "sync":
            return self.sync_t_s is not None
        fw = self.fw
        t = fw.get("status_t")
        return (
            t is not None
            and time.monotonic() - t < HEARD_TIMEOUT_S
            and fw.get("state") in (int(FwState.READY), int(FwState.BALANCING))
        )

    # -- for the inputs ------------------------------------------------------------------
    def feed(self, speed_mps: float, yaw_rate_rps: float, deadman: bool) -> None:
        with self.lock:
            self.logic.feed(self.now(), speed_mps, yaw_rate_rps, deadman)

    def act(self, what: str) -> None:
        """An operator's action by name: estop, release, enable, confirm, disable, reset."""
        now = self.now()
        with self.lock:
            lg = self.logic
            if what == "estop":
                lg.estop()
            elif what == "release":
                lg.request_release(now)
            elif what == "enable":
                lg.request_enable(now)
            elif what == "enable_now":
                lg.enable_now()
            elif what == "confirm":
                lg.confirm(now)
            elif what == "disable":
                lg.disable()
            elif what == "reset":
                lg.fault_reset()
            else:
                raise ValueError(f"unknown host action {what!r}")
        if what == "estop":
            self._wake.set()  # out at once, not at the next cycle

    # -- the cycle -----------------------------------------------------------------------
    def cycle(self, now_s: float) -> HostCommand:
        """One DriveCmd: polls, the logic's command, encode, send."""
        for p in self.polls:
            p(self, now_s)
        with self.lock:
            cmd = self.logic.step(now_s)
        self.last_cmd = cmd
        if not cmd.send:
            return cmd
        msg = self._drive.encode(self.mode, cmd.enable, cmd.estop, cmd.v_ref_mps, cmd.yaw_rate_ref_rps, cmd.fault_reset)
        self._send(msg)
        self.cycle_times.append(now_s)
        del self.cycle_times[:-3000]
        if self.on_sent is not None:
            self.on_sent(cmd, now_s)
        return cmd

    def edge_due(self, cmd: HostCommand) -> bool:
        """An Enable 1 waits for this Enable 0 to be seen: the next cycle comes early (the edge)."""
        lg = self.logic
        return lg.enabled and not lg.estopped and not cmd.enable

    def heartbeat(self) -> None:
        self._send(self._hb.encode(int(NmtState.OPERATIONAL)))

    def _send(self, msg: Any) -> None:
        try:
            self.bus.send(msg)
            self.sent += 1
        except Exception as e:  # noqa: BLE001 - a transient TX failure must not end the host
            self.send_errors += 1
            if self.send_errors == 1:
                _LOG.warning("send of 0x%X failed: %s", msg.arbitration_id, e)

    def _sender_wall(self) -> None:
        period = self.period_s
        nxt = time.monotonic()
        next_hb = nxt
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= nxt:
                if now - nxt > self.cycle_late_max_s:
                    self.cycle_late_max_s = now - nxt
                cmd = self.cycle(now - self.t0)
                nxt += period
                if now - nxt > period:  # a stall of more than a cycle: restart the schedule from now
                    nxt = now + period
                if self.edge_due(cmd):
                    nxt = now + EDGE_GAP_S
            if now >= next_hb:
                self.heartbeat()
                next_hb += HOST_HEARTBEAT_PERIOD_S
                if now - next_hb > HOST_HEARTBEAT_PERIOD_S:
                    next_hb = now + HOST_HEARTBEAT_PERIOD_S
            wait = min(nxt, next_hb) - time.monotonic()
            if wait > 0 and self._wake.wait(wait):
                self._wake.clear()
                if self.logic.estopped:
                    self.cycle(time.monotonic() - self.t0)  # the E-stop, at once

    def _sender_sync(self) -> None:
        """The sync clock: a DriveCmd on the Sync ticks of the DriveCmd grid, ``tick % every == 0``
        in the Sync's own (absolute) tick numbers, ``every`` the cycle in ticks (10 at 500 Hz): the
        grid on which a lockstep twip-sim --host external waits for this DriveCmd before it
        answers the Sync (sim_bus/server.py), so the firmware has it in that very tick however
        late this process runs. The enable edge's 1 comes at the next grid tick (10 ticks after
        the 0, which the firmware has seen by then); an E-stop goes at once, off the grid."""
        mask = 0xFFFFFFFF
        next_tick: int | None = None
        next_hb = 0.0
        while not self._stop.is_set():
            with self._sync_cond:
                self._sync_cond.wait(0.05)
            if self._wake.is_set():
                self._wake.clear()
                if self.logic.estopped:
                    self.cycle(self.now())
            sync = self._sync_now
            if sync is None:
                continue
            tick, t = sync
            every = max(1, round(self.period_s / self.sync_period_s))
            if next_tick is None or ((tick - next_tick) & mask) < 0x80000000:
                self.cycle(t)
                next_tick = ((tick // every + 1) * every) & mask
            if t >= next_hb - 1e-9:
                self.heartbeat()
                next_hb = t + HOST_HEARTBEAT_PERIOD_S

    # -- the monitor ---------------------------------------------------------------------
    def _monitor(self) -> None:
        c = self.codecs
        ids = {
            c["Sync"].frame_id: "Sync",
            c["FwStatus"].frame_id: "FwStatus",
            c["FwCounters"].frame_id: "FwCounters",
            c["TelemRef"].frame_id: "TelemRef",
            c["TelemTorque"].frame_id: "TelemTorque",
        }
        hb = {c[f"Heartbeat_{n}"].frame_id: n for n in HEARD_NODES}
        decoders = {i: c[n] for i, n in ids.items()}
        fw = self.fw
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.05)
            except Exception as e:  # noqa: BLE001 - a bus gone away: say it, keep the sender going
                _LOG.warning("receive failed: %s", e)
                time.sleep(0.1)
                continue
            if msg is None:
                continue
            self.rx_frames += 1
            i = msg.arbitration_id
            name = ids.get(i)
            if name is None:
                node = hb.get(i)
                if node is not None:
                    self.heard[node] = time.monotonic()
                continue
            try:
                vals = decoders[i].decode(msg.data)
            except Exception:  # noqa: BLE001 - a malformed frame is not the operator's problem
                continue
            if name == "Sync":
                tick, period_us = vals[0], vals[1]
                if self._sync_tick0 is None:
                    self._sync_tick0 = tick
                self.sync_period_s = max(period_us, 1) * 1e-6
                self.sync_t_s = ((tick - self._sync_tick0) & 0xFFFFFFFF) * self.sync_period_s
                self._sync_now = (tick, self.sync_t_s)  # one object: the sender reads both at once
                if self.clock == "sync":
                    with self._sync_cond:
                        self._sync_cond.notify()
            elif name == "FwStatus":
                state, fault, mode, enabled, _tick, overruns, missed = vals
                fw.update(state=state, fault=fault, mode=mode, enabled=enabled, overruns=overruns, missed_fb=missed)
                fw["status_t"] = time.monotonic()
            elif name == "FwCounters":
                fw.update(crc_errors=vals[0], seq_errors=vals[1], repeated=vals[2], timeouts=vals[3])
            elif name == "TelemRef":
                fw.update(theta_ref=vals[0], vel_ref=vals[1], vel_est=vals[2], pitch=vals[3])
            elif name == "TelemTorque":
                fw.update(torque_r=vals[0], torque_l=vals[1])

    # -- the view's data -----------------------------------------------------------------
    def snapshot(self) -> dict:
        """What the operator sees, by the DBC's names (plain values: the view and Foxglove)."""
        now = time.monotonic()
        fw = dict(self.fw)
        lg = self.logic
        cmd = self.last_cmd
        state = fw.get("state")
        fault = fw.get("fault")
        fresh = fw.get("status_t") is not None and now - fw["status_t"] < HEARD_TIMEOUT_S
        return {
            "state": FwState(state).name if state is not None and state in FwState._value2member_map_ else "?",
            "fault": Fault(fault).name if fault is not None and fault in Fault._value2member_map_ else "?",
            "status_fresh": fresh,
            "nodes": {n: (n in self.heard and now - self.heard[n] < HEARD_TIMEOUT_S) for n in HEARD_NODES},
            "cmd": {
                "enable": bool(cmd and cmd.enable),
                "estop": bool(cmd and cmd.estop),
                "fault_reset": bool(cmd and cmd.fault_reset),
                "v_ref_mps": cmd.v_ref_mps if cmd else 0.0,
                "yaw_rate_ref_rps": cmd.yaw_rate_ref_rps if cmd else 0.0,
            },
            "host": {
                "estop_latched": lg.estopped,
                "enabled": lg.enabled,
                "deadman": lg.inp.deadman,
                "input_lost": lg.input_lost,
                "pending": lg.pending,
                "events": list(lg.events[-3:]),
                "sent": self.sent,
            },
            "measured": {
                "vel_est_mps": fw.get("vel_est", math.nan),
                "vel_ref_fw_mps": fw.get("vel_ref", math.nan),
                "pitch_rad": fw.get("pitch", math.nan),
                "torque_r_nm": fw.get("torque_r", math.nan),
                "torque_l_nm": fw.get("torque_l", math.nan),
            },
            "loop": {k: fw.get(k) for k in ("overruns", "missed_fb", "crc_errors", "seq_errors", "timeouts")},
        }

    # -- life ----------------------------------------------------------------------------
    def start(self, listen_s: float = 0.3) -> None:
        """Start the threads. First ``listen_s`` of listening: a firmware heard BALANCING is
        adopted (:meth:`HostLogic.adopt`: nothing sent until the operator enables)."""
        sender = self._sender_sync if self.clock == "sync" else self._sender_wall
        mon = threading.Thread(target=self._monitor, name="host-monitor", daemon=True)
        mon.start()
        self._threads.append(mon)
        end = time.monotonic() + listen_s
        while time.monotonic() < end and "state" not in self.fw:
            time.sleep(0.01)
        if self.fw.get("state") == int(FwState.BALANCING):
            with self.lock:
                self.logic.adopt()
        t = threading.Thread(target=sender, name="host-sender", daemon=True)
        t.start()
        self._threads.append(t)

    def stop(self) -> None:
        """Stop the threads (the firmware's host timeout takes over when DriveCmd stops)."""
        self._stop.set()
        self._wake.set()
        with self._sync_cond:
            self._sync_cond.notify_all()
        for t in self._threads:
            t.join(1.0)
        # CANopen's word for a node that ends: Heartbeat_HOST STOPPED (a lockstep simulator stops
        # waiting for this host's DriveCmd; the firmware's host timeout is what stops the robot)
        self._send(self._hb.encode(int(NmtState.STOPPED)))
