"""The fixed-rate firmware loop: SYNC, collect the tick's feedback, control step, commands, status.

Two clocks drive the same tick (docs/bus-protocol.md):
- lockstep: the tick advances when the simulator's feedback for it has arrived (deterministic,
  faster than real time); a missing answer within ``lockstep_timeout_s`` is a feedback fault;
- wall clock: ticks start on deadlines t0 + k/rate; feedback is awaited until a fraction of the
  period; lateness, period jitter, overruns and missed feedback are measured and reported.

Per tick nothing is built but the python-can message objects the bus returns: devices decode into
preallocated fields, commands reuse one message per frame, histograms are fixed arrays.
"""
from __future__ import annotations

import math
import time

from hal.codec import CodecSet
from hal.devices import HostLink, Imu, MotorDriver

from . import safety as S
from .controller import Controller
from .timing import Histogram

HB_PERIOD_S = 0.1  # heartbeat at 10 Hz (CANopen style)
NMT_PREOP, NMT_OPERATIONAL, NMT_STOPPED = 127, 5, 4
_perf = time.perf_counter


class FirmwareLoop:
    def __init__(self, bus, controller: Controller, codecs: CodecSet | None = None, *,
                 rate_hz: float = 500.0, realtime: bool = False, status_every: int = 5,
                 lockstep_timeout_s: float = 1.0, feedback_deadline: float = 0.75,
                 max_missed: int = 5, counts_per_rev: int = 16384) -> None:
        self.bus = bus
        self.ctrl = controller
        self.codecs = codecs = codecs or CodecSet.from_dbc()
        self.rate_hz = rate_hz
        self.period = 1.0 / rate_hz
        self.realtime = realtime
        self.status_every = max(1, int(status_every))
        self.lockstep_timeout_s = lockstep_timeout_s
        self.feedback_deadline = feedback_deadline
        self.max_missed = max_missed
        self.safety = S.SafetyStateMachine()
        self.drv_r = MotorDriver(codecs, "R", counts_per_rev)
        self.drv_l = MotorDriver(codecs, "L", counts_per_rev)
        self.imu = Imu(codecs)
        self.host = HostLink(codecs)
        c = codecs
        self.sync = c["Sync"]
        self.hb = c["Heartbeat_FW"]
        self.st_status, self.st_timing, self.st_counters = c["FwStatus"], c["FwTiming"], c["FwCounters"]
        self.tm_ref, self.tm_dist, self.tm_torque = c["TelemRef"], c["TelemDist"], c["TelemTorque"]
        self.id_fb_r, self.id_fb_l = c["MotorFb_R"].frame_id, c["MotorFb_L"].frame_id
        self.id_imu, self.id_drive = c["ImuMotion"].frame_id, c["DriveCmd"].frame_id
        self.hb_ids = {c[f"Heartbeat_{n}"].frame_id: n for n in ("DRV_R", "DRV_L", "IMU", "SIM", "HOST")}
        self.known_ids = frozenset(m.frame_id for m in c)
        own = [m.frame_id for m in c if "FW" in (m.senders or ())]
        if hasattr(bus, "add_tx_ids"):
            bus.add_tx_ids(own)
        # Counters and clocks
        self.tick = 0
        self.overruns = 0
        self.skipped_ticks = 0
        self.missed_feedback = 0
        self.consecutive_missed = 0
        self.unknown_frames = 0
        self.bad_length = 0
        self.hb_seen = {n: 0.0 for n in self.hb_ids.values()}
        self.hb_counter = 0
        self.next_hb = 0.0
        self.lateness = Histogram(5.0, 100_000.0)
        self.jitter = Histogram(5.0, 100_000.0)
        self.compute = Histogram(1.0, 20_000.0)
        self.feedback = Histogram(5.0, 100_000.0)  # Sync sent -> the tick's feedback complete
        self.torque_r = self.torque_l = 0.0
        self.t_start = 0.0
        self.wall_s = 0.0
        self.stopped = False

    # -- I/O helpers --------------------------------------------------------------------------
    def _heartbeat(self, state: int, now: float) -> None:
        if now >= self.next_hb:
            self.next_hb = now + HB_PERIOD_S
            self.hb_counter = (self.hb_counter + 1) & 0xFFFF
            self.bus.send(self.hb.encode(state, self.hb_counter))

    def _dispatch(self, msg, k8: int) -> int:
        """Route one received frame; returns the feedback bit it completes for tick k8 (0 if none)."""
        aid = msg.arbitration_id
        data = msg.data
        if msg.dlc != 8 or msg.is_extended_id:
            self.bad_length += 1
            return 0
        if aid == self.id_fb_r:
            d = self.drv_r
            return 1 if d.on_feedback(data) and d.tick8 == k8 else 0
        if aid == self.id_fb_l:
            d = self.drv_l
            return 2 if d.on_feedback(data) and d.tick8 == k8 else 0
        if aid == self.id_imu:
            m = self.imu
            return 4 if m.on_motion(data) and m.tick8 == k8 else 0
        if aid == self.id_drive:
            self.host.on_drive(data)
            return 0
        name = self.hb_ids.get(aid)
        if name is not None:
            self.hb_seen[name] = _perf()
        elif aid not in self.known_ids:
            self.unknown_frames += 1
        return 0

    def wait_devices(self, timeout_s: float = 10.0) -> bool:
        """WAIT_DEVICES: heartbeats of DRV_R, DRV_L and IMU seen, or False at the timeout."""
        self.safety.boot_done()
        t_end = _perf() + timeout_s
        need = ("DRV_R", "DRV_L", "IMU")
        while True:
            now = _perf()
            self._heartbeat(NMT_PREOP, now)
            if all(self.hb_seen[n] > 0.0 for n in need):
                self.safety.devices_seen()
                return True
            if now >= t_end:
                return False
            msg = self.bus.recv(min(0.05, max(0.0, t_end - now)))
            if msg is not None:
                self._dispatch(msg, -1)

    # -- one tick -----------------------------------------------------------------------------
    def _collect(self, k8: int, deadline: float) -> int:
        got = 0
        bus = self.bus
        while got != 7:
            remaining = deadline - _perf()
            if remaining <= 0.0:
                break
            msg = bus.recv(remaining)
            if msg is None:
                break
            got |= self._dispatch(msg, k8)
        return got

    def _control(self, got: int) -> None:
        sm = self.safety
        if got != 7:
            self.missed_feedback += 1
            self.consecutive_missed += 1
            if not self.realtime or self.consecutive_missed > self.max_missed:
                sm.trip(S.F_IMU_TIMEOUT if not got & 4 else S.F_FEEDBACK_TIMEOUT)
        else:
            self.consecutive_missed = 0
        h = self.host
        was = sm.state
        sm.host(h.enable, h.estop, h.fault_reset)
        if sm.state == S.BALANCING:
            c = self.ctrl
            if was != S.BALANCING:
                c.reset()
            if got != 7 and was == S.BALANCING:
                # lost feedback, tolerated: hold the last torques rather than step on stale data
                c.hold()
                return
            m, r, l = self.imu, self.drv_r, self.drv_l
            c.step(m.pitch_rad, m.pitch_rate_rps, m.yaw_rate_rps, r.position_rad, l.position_rad,
                   h.v_ref_mps, h.yaw_rate_ref_rps)
            if c.input_fault:
                sm.trip(S.F_NON_FINITE)
            elif c.tipped:
                sm.trip(S.F_TIP_OVER)
        if sm.state == S.BALANCING:
            self.torque_r = self.ctrl.torque_r_nm
            self.torque_l = self.ctrl.torque_l_nm
        else:
            self.torque_r = self.torque_l = 0.0

    def _send_commands(self, k: int) -> None:
        on = self.safety.state == S.BALANCING
        self.bus.send(self.drv_r.command(self.torque_r, k, on))
        self.bus.send(self.drv_l.command(self.torque_l, k, on))

    def _send_status(self, k: int) -> None:
        c, sm, bus = self.ctrl, self.safety, self.bus
        bus.send(self.st_status.encode(sm.state, sm.fault, c.mode_id, 1 if sm.state == S.BALANCING else 0,
                                       k & 0xFFFF, self.overruns & 0xFFFF, self.missed_feedback & 0xFFFF))
        lat = self.lateness
        bus.send(self.st_timing.encode(lat.percentile(50), lat.percentile(99), lat.max_seen,
                                       self.jitter.percentile(99)))
        r, l, m, h = self.drv_r, self.drv_l, self.imu, self.host
        crc = sum(x.checker.count(4) for x in (r, l, m, h))  # WRONG_CRC
        seq = sum(x.checker.count(3) for x in (r, l, m, h))  # WRONG_SEQUENCE
        rep = sum(x.checker.count(1) for x in (r, l, m, h))  # REPEATED
        lost = sum(x.checker.count(2) for x in (r, l, m, h))  # OK_SOME_LOST
        bus.send(self.st_counters.encode(crc, seq, rep, self.missed_feedback, self.bad_length + self.unknown_frames,
                                         lost, c.asin_clamp_count))
        bus.send(self.tm_ref.encode(c.theta_ref_rad, c.v_ref_mps, c.v_est_mps, c.estimator.theta_rad))
        bus.send(self.tm_dist.encode(c.d1, c.d2, c.d3, k & 0xFFFF))
        bus.send(self.tm_torque.encode(self.torque_r, self.torque_l, c.comp_r_nm, c.comp_l_nm))

    def run(self, ticks: int = 0) -> dict:
        """Tick until ``ticks`` ticks are done (0: until stopped). Returns the final status."""
        period = self.period
        period_us = int(round(period * 1e6))
        t0 = _perf()
        self.t_start = t0
        prev_start = t0
        k = 0
        sync_enc = self.sync.encode
        bus = self.bus
        try:
            while not self.stopped and (ticks <= 0 or k < ticks):
                if self.realtime:
                    sched = t0 + k * period
                    now = _perf()
                    if sched > now:
                        time.sleep(sched - now)
                    start = _perf()
                    self.lateness.add((start - sched) * 1e6)
                    late = start - sched
                    if late > period:
                        # Re-anchor instead of bursting to catch up: the ticks that could not
                        # start on time are skipped (counted), the next deadline is one period on.
                        skip = int(late / period)
                        self.skipped_ticks += skip
                        self.ctrl.hold(skip)
                        t0 += skip * period
                        sched += skip * period
                    if k:
                        self.jitter.add(abs(start - prev_start - period) * 1e6)
                    prev_start = start
                    deadline = sched + self.feedback_deadline * period
                else:
                    start = _perf()
                    deadline = start + self.lockstep_timeout_s
                self.tick = k
                try:
                    bus.send(sync_enc(k & 0xFFFFFFFF, period_us))
                    got = self._collect(k & 0xFF, deadline)
                    c0 = _perf()
                    if got == 7:
                        self.feedback.add((c0 - start) * 1e6)
                    self._control(got)
                    self._send_commands(k)
                    self.compute.add((_perf() - c0) * 1e6)
                    if k % self.status_every == 0:
                        self._send_status(k)
                except Exception:
                    # Any exception inside a tick: zero torque and FAULT, latched.
                    self.safety.trip(S.F_EXCEPTION)
                    self.torque_r = self.torque_l = 0.0
                    self._send_commands(k)
                    raise
                now = _perf()
                if self.realtime and now > t0 + (k + 1) * period:
                    self.overruns += 1
                self._heartbeat(NMT_OPERATIONAL, now)
                k += 1
        finally:
            self.wall_s = _perf() - t0
            self.tick = k
            self.shutdown_commands(k)
        return self.status()

    def shutdown_commands(self, k: int) -> None:
        """Zero torque, torque mode off, heartbeat 'stopped': the last frames a run sends."""
        try:
            self.torque_r = self.torque_l = 0.0
            self.bus.send(self.drv_r.command(0.0, k, False))
            self.bus.send(self.drv_l.command(0.0, k, False))
            self._send_status(k)
            self.next_hb = 0.0
            self._heartbeat(NMT_STOPPED, _perf())
        except Exception:  # the bus may be gone already; nothing more can be sent
            pass

    def status(self) -> dict:
        sm, c = self.safety, self.ctrl
        devs = {"drv_r": self.drv_r, "drv_l": self.drv_l, "imu": self.imu, "host": self.host}
        e2e = {name: {"rejected": d.rejected, "updates": d.updates,
                      "wrong_crc": d.checker.count(4), "wrong_sequence": d.checker.count(3),
                      "repeated": d.checker.count(1), "some_lost": d.checker.count(2)}
               for name, d in devs.items()}
        sim_s = self.tick * self.period
        return {
            "ticks": self.tick, "rate_hz": self.rate_hz, "clock": "wall" if self.realtime else "lockstep",
            "state": sm.name, "fault": S.FAULT_NAMES[sm.fault], "mode": c.mode,
            "overruns": self.overruns, "skipped_ticks": self.skipped_ticks,
            "missed_feedback": self.missed_feedback,
            "lateness_us": self.lateness.summary(), "period_jitter_us": self.jitter.summary(),
            "compute_us": self.compute.summary(), "feedback_us": self.feedback.summary(),
            "unknown_frames": self.unknown_frames, "bad_length": self.bad_length,
            "own_echo_dropped": getattr(self.bus, "own_dropped", 0),
            "asin_clamps": c.asin_clamp_count, "e2e": e2e,
            "wall_s": round(self.wall_s, 3), "rtf": round(sim_s / self.wall_s, 3) if self.wall_s > 0 else None,
        }
