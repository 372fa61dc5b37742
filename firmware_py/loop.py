"""The fixed-rate firmware loop: one tick is collect, supervise, control, send (:meth:`FirmwareLoop.step`).

Two clocks drive the same tick (docs/bus-protocol.md):
- lockstep: the tick advances when the simulator's feedback for it has arrived (deterministic,
  faster than real time); an answer that does not come within ``lockstep_timeout_s`` (or that
  the simulator marks complete without it) counts as missing feedback;
- wall clock: ticks start on deadlines t0 + k/rate; feedback is awaited until a fraction of the
  period; lateness, period jitter, overruns and missed feedback are measured and reported.

One tick k (:meth:`FirmwareLoop.step`): send ``Sync(k)`` and the previous status tick's status and
telemetry, and the heartbeat when due; **collect** the tick's feedback from the bus (or take the
frames given); **supervise** (watchdogs, plausibility, the state machine:
:class:`firmware_py.supervision.Supervisor`); **control** (the controller's step, or hold the last
torques when feedback is missing); **send** the two torque commands, zero unless BALANCING (each
drive's own frame: its arming sequence once the host's enable is accepted in READY, its disarmed
hold in every other state; before the first tick :meth:`FirmwareLoop.wait_devices` holds them).

Per tick nothing is built but the python-can message objects the bus returns: devices decode into
preallocated fields, commands reuse one message per frame, histograms are fixed arrays.
"""

from __future__ import annotations

import time
from typing import Callable

from hal.codec import CodecSet
from hal.devices import HostLink, Imu, MotorDriver
from hal.e2e import E2EStatus
from hal.protocol import ControlMode, NmtState

from . import safety as S
from .controller import Controller
from .params import MODES, SafetyParams
from .paramserver import TRANSFER_BUMPLESS, ParamServer
from .predictor import Predictor
from .supervision import FB_ALL, FB_IMU, FB_L, FB_R, REFUSED_FEEDBACK_RATE, REFUSED_NONE, Supervisor
from .timing import Histogram

HB_PERIOD_S = 0.1  # heartbeat at 10 Hz (CANopen style)
WAIT_POLL_S = 0.01  # the device wait's longest read, s (the drives' disarm frames go out between reads)
TRUTH_DIST_FIELDS = ("D1", "D2", "D3", "Tick")  # the simulator's end-of-answer marker, as decoded
NMT_PREOP, NMT_OPERATIONAL, NMT_STOPPED = (int(NmtState[n]) for n in ("PRE_OPERATIONAL", "OPERATIONAL", "STOPPED"))
# E2E check results, as indices into each checker's counts
E2E_REPEATED, E2E_SOME_LOST, E2E_WRONG_SEQ, E2E_WRONG_CRC = (
    int(E2EStatus.REPEATED),
    int(E2EStatus.OK_SOME_LOST),
    int(E2EStatus.WRONG_SEQUENCE),
    int(E2EStatus.WRONG_CRC),
)
# the controller core numbers its modes as MODES does; FwStatus_Mode carries that number
for _i, _m in enumerate(MODES):
    if ControlMode[_m.upper().replace("-", "_")] != _i:
        raise ImportError(
            f"controller mode {_m!r} is {_i} in firmware_py.params.MODES but "
            f"{int(ControlMode[_m.upper().replace('-', '_')])} in the DBC (DriveCmd_Mode)"
        )
_perf = time.perf_counter


class FirmwareLoop:
    def __init__(
        self,
        bus,
        controller: Controller,
        codecs: CodecSet | None = None,
        *,
        rate_hz: float = 500.0,
        realtime: bool = False,
        status_every: int = 5,
        lockstep_timeout_s: float = 1.0,
        feedback_deadline: float = 0.75,
        max_missed: int | None = None,
        counts_per_rev: int = 16384,
        safety: SafetyParams | None = None,
        lockstep_poll_s: float = 0.0,
        drives=None,
        serial_imu=None,
        imu_rate_hz: float = 100.0,
        jitter=None,
        sample_times: bool = True,
        param_transfer: str = TRANSFER_BUMPLESS,
        torque_ceiling_nm: float | None = None,
    ) -> None:
        self.bus = bus
        self.ctrl = controller
        #: lockstep with real time's timing drawn (hal.jitter.JitterModel): the Sync of tick k
        #: "leaves" at k T + lateness_k, and the simulator samples then (it draws the same numbers)
        self.jitter_model = jitter
        if jitter is not None and realtime:
            raise ValueError("the lockstep jitter mode is lockstep only (real time has its own)")
        #: the estimator differences the wheel angles over the samples' own spacing (real time:
        #: the Sync send times; jitter mode: the drawn ones); False, or plain lockstep: the
        #: nominal period (--fixed-dt: the behaviour before the real-time fix, docs/realtime.md)
        self.use_sample_times = bool(sample_times) and (realtime or jitter is not None)
        self.t_sample = 0.0  # this tick's sample time (the Sync's send time), in s
        self.t_sample_prev = -1.0  # the last sample the controller stepped on (-1: none)
        self.codecs = codecs = codecs or CodecSet.from_dbc()
        self.rate_hz = rate_hz
        self.period = 1.0 / rate_hz
        self.period_us = int(round(self.period * 1e6))
        self.realtime = realtime
        self.status_every = max(1, int(status_every))
        self.lockstep_timeout_s = lockstep_timeout_s
        if not 0.0 <= lockstep_poll_s <= 1.0:
            raise ValueError(f"lockstep_poll_s must be in [0, 1] s, got {lockstep_poll_s!r}")
        #: lockstep only: busy-poll the bus this long before blocking in recv (see docs)
        self.lockstep_poll_s = float(lockstep_poll_s)
        self.feedback_deadline = feedback_deadline
        sp = safety or SafetyParams()
        if max_missed is not None:
            from dataclasses import replace

            sp = replace(sp, max_missed_ticks=max_missed)
        self.sp = sp
        #: the two drives (hal.drives: one profile per wheel; the twip drive by default)
        if drives is None:
            drives = (
                MotorDriver(codecs, "R", counts_per_rev, sp.max_wheel_rate_rps),
                MotorDriver(codecs, "L", counts_per_rev, sp.max_wheel_rate_rps),
            )
        self.drv_r, self.drv_l = drives
        #: the frames each drive reads -> 0 (right) or 1 (left)
        self.drive_of = {i: 0 for i in self.drv_r.read_ids}
        both = set(self.drive_of) & set(self.drv_l.read_ids)
        if both:
            raise ValueError(f"the two drives share the frame IDs {sorted(both)}: give them different node IDs")
        self.drive_of.update({i: 1 for i in self.drv_l.read_ids})
        #: a serial IMU (hal.serial_imu.SerialImu) instead of the CAN one: polled in the tick; its
        #: last sample is the tick's for imu_max_age_ticks (a 100 Hz sensor in a 500 Hz loop: held)
        self.serial = serial_imu
        self.imu = Imu(codecs, sp.max_pitch_rad, sp.max_rate_rps) if serial_imu is None else serial_imu
        if not imu_rate_hz > 0.0:
            raise ValueError(f"imu_rate_hz: must be > 0 Hz, got {imu_rate_hz!r}")
        #: a sample is the tick's for this many ticks (2.5 sample periods: one late sample tolerated)
        self.imu_max_age_ticks = max(1, int(2.5 * rate_hz / imu_rate_hz))
        self.imu_sample_tick = -(10**9)
        self.imu_updates_seen = 0
        self.serial_expect = 0  # lockstep: bytes the simulator says it wrote (SimSerial)
        self.serial_wait_s = 0.0  # lockstep: longest wait for the serial bytes, s
        self.id_serial = codecs["SimSerial"].frame_id
        self.sim_serial = codecs["SimSerial"]
        self.host = HostLink(codecs, sp.max_speed_mps, sp.max_yaw_rate_rps)
        self.id_marker = codecs["TruthDist"].frame_id  # the simulator's last frame of a tick's answer
        self.marker = codecs["TruthDist"]
        self.marker.require_fields(*TRUTH_DIST_FIELDS)
        self.answer_done = False
        self.k16 = -1
        self.last_cmd_r = self.last_cmd_l = 0.0
        c = codecs
        self.sync = c["Sync"]
        self.hb = c["Heartbeat_FW"]
        self.st_status, self.st_timing, self.st_counters = c["FwStatus"], c["FwTiming"], c["FwCounters"]
        #: FwCounters are rolling counters (the DBC): each is sent modulo 2^bits of its signal and a
        #: reader takes differences modulo that (a saturating counter stops showing new events)
        self.counter_masks = [(1 << s.length) - 1 for s in self.st_counters.signals]
        self.tm_ref, self.tm_dist, self.tm_torque = c["TelemRef"], c["TelemDist"], c["TelemTorque"]
        self.id_imu, self.id_drive = c["ImuMotion"].frame_id, c["DriveCmd"].frame_id
        #: live tuning (firmware_py/paramserver.py): ParamReq frames are copied in take(), served
        #: between ticks; FwParams goes out with the status at its DBC cycle time
        self.id_param = c["ParamReq"].frame_id
        self.params = ParamServer(self, c, transfer=param_transfer, torque_ceiling_nm=torque_ceiling_nm)
        cycle_ms = c["FwParams"].cycle_time or 100
        n = max(1, int(round(cycle_ms * 1e-3 * rate_hz / self.status_every)))
        self.params_every = n * self.status_every  # ticks between FwParams frames (a status tick)
        #: ImuAccel is read only for the slip detector (ControllerParams.slip_threshold_mps > 0) and
        #: only from the CAN IMU (a serial IMU's accelerations are not wired to it); -1: not read
        self.id_accel = c["ImuAccel"].frame_id if controller.slip is not None and serial_imu is None else -1
        twip_drive_ids = {
            c[n].frame_id for side in "RL" for n in (f"MotorCmd_{side}", f"MotorFb_{side}", f"MotorStatus_{side}")
        }
        # a drive of another profile has its own heartbeat (take() says so): the DBC's is not awaited
        hb_nodes = [n for n, d in (("DRV_R", self.drv_r), ("DRV_L", self.drv_l)) if isinstance(d, MotorDriver)]
        imu_hb = ("IMU",) if serial_imu is None else ()  # a serial IMU's sign of life is its samples
        self.hb_ids = {c[f"Heartbeat_{n}"].frame_id: n for n in (*hb_nodes, *imu_hb, "SIM", "HOST")}
        drive_ids = set(self.drive_of) | set(self.drv_r.tx_ids) | set(self.drv_l.tx_ids)
        self.known_ids = frozenset({m.frame_id for m in c} | drive_ids)
        own = [m.frame_id for m in c if "FW" in (m.senders or ())]
        if not isinstance(self.drv_r, MotorDriver) or not isinstance(self.drv_l, MotorDriver):
            own = [i for i in own if i not in twip_drive_ids]
        own += [*self.drv_r.tx_ids, *self.drv_l.tx_ids]
        used = {
            *self.drive_of,
            self.id_imu if serial_imu is None else self.id_serial,
            *((self.id_accel,) if self.id_accel >= 0 else ()),
            self.id_drive,
            self.id_param,
            self.id_marker,
            *self.hb_ids,
        }
        #: DBC frames the firmware never reads (the simulator's truth but its end-of-answer
        #: marker, ImuAccel, ...): a NodeBus drops them in the kernel where it can
        self.ignored_ids = frozenset(self.known_ids - used - set(own) - drive_ids)
        if hasattr(bus, "add_tx_ids"):
            bus.add_tx_ids(own)
        if hasattr(bus, "add_ignored_ids"):
            bus.add_ignored_ids(self.ignored_ids)
        #: the frames the firmware reads: on socketcan the kernel's accept list (CAN_RAW_FILTER),
        #: so a flood or another node's traffic never reaches this process
        self.read_ids = frozenset(used)
        if hasattr(bus, "set_read_ids"):
            bus.set_read_ids(self.read_ids)
        # Counters and clocks
        self.tick = 0
        self.overruns = 0
        self.skipped_ticks = 0
        self.unknown_frames = 0
        self.bad_length = 0
        self.error_frames = 0  # CAN error frames (SocketCAN reports bus errors, error-passive, bus-off)
        self.cmd_refused = 0  # ticks whose torque command (either wheel) the kernel refused
        self.refused_run = 0  # ... in a row, now
        self.hb_seen = {n: 0.0 for n in ("DRV_R", "DRV_L", "IMU", *self.hb_ids.values())}
        robot = controller.robot
        self.sup = sup = Supervisor(
            sp,
            self.drv_r,
            self.drv_l,
            self.imu,
            self.host,
            self.hb_seen,
            self.period,
            robot.r_wheel_m,
            robot.d_track_m,
            rate_hz,
        )
        self.safety = sup.safety
        self._supervise = sup.supervise
        #: ride-through (SafetyParams.ride_through_s > 0): a tick without complete feedback steps the
        #: controller on the nominal model's prediction (firmware_py/predictor.py), the observer frozen
        self.ride_through = sp.ride_through_s > 0.0
        self.predictor = Predictor(robot, self.period)
        self.status_tick = -1  # a tick whose status frames are due (sent after the next Sync)
        self.t_feedback = 0.0  # perf_counter when the last collected tick's feedback was in
        self.hb_counter = 0
        self.next_hb = 0.0
        self.lateness = Histogram(5.0, 100_000.0)
        self.jitter = Histogram(5.0, 100_000.0)
        self.compute = Histogram(1.0, 20_000.0)
        self.feedback = Histogram(5.0, 100_000.0)  # Sync sent -> the tick's feedback complete
        self.torque_r = self.torque_l = 0.0
        self.t_start = 0.0
        self.wall_s = 0.0
        self.spin_s = 0.0  # sleep-then-spin margin before each deadline, in s
        self.rt_applied: dict = {}
        self.stopped = False
        #: between ticks, every ``report_every`` ticks (0: never), ``report(k)`` is called: twip-fw
        #: --mem-report-ticks prints the process's memory there (twip soak), outside the tick
        self.report_every = 0
        self.report: Callable[[int], None] | None = None
        #: called once, between ticks, with the text of a refusal to arm (``refusal_text``): twip-fw
        #: prints it on stderr at once
        self.notice: Callable[[str], None] | None = None

    @property
    def missed_feedback(self) -> int:
        """Ticks whose feedback was not complete (the supervisor counts them)."""
        return self.sup.missed_feedback

    # -- I/O helpers --------------------------------------------------------------------------
    def _heartbeat(self, state: int, now: float) -> None:
        if now >= self.next_hb:
            self.next_hb = now + HB_PERIOD_S
            self.hb_counter = (self.hb_counter + 1) & 0xFFFF
            self.bus.send(self.hb.encode(state, self.hb_counter))

    def take(self, msg, k8: int) -> int:
        """Route one received frame; returns the Feedback bit it completes for tick ``k8`` (0 if
        none; ``k8`` -1: no tick is being collected)."""
        aid = msg.arbitration_id
        data = msg.data
        if msg.is_extended_id or msg.is_error_frame:
            if msg.is_error_frame:
                self.error_frames += 1
            else:
                self.bad_length += 1
            return 0
        # Feedback is taken only for the tick being collected: a late, delayed or replayed frame
        # of another tick is stale and counted, whatever its E2E status. A drive checks its own
        # frames' lengths (a CubeMars reply has 6 or 8 bytes).
        side = self.drive_of.get(aid)
        if side is None and msg.dlc != 8:
            self.bad_length += 1
            return 0
        if side is not None:
            d = self.drv_r if side == 0 else self.drv_l
            r = d.take(aid, data, k8)
            if r == 1:  # the tick's fresh feedback
                return FB_R if side == 0 else FB_L
            if r == 4:  # fresh feedback that is also the drive's sign of life (a reply: CubeMars)
                self.hb_seen["DRV_R" if side == 0 else "DRV_L"] = _perf()
                return (FB_R if side == 0 else FB_L) if k8 >= 0 else 0
            if r == 2:  # a status frame with the measured torque
                sup = self.sup
                if side == 0:
                    sup.drive_status(sup.tq_r, self.last_cmd_r, d.torque_meas_nm)
                else:
                    sup.drive_status(sup.tq_l, self.last_cmd_l, d.torque_meas_nm)
            elif r == 3:  # the drive's own heartbeat
                self.hb_seen["DRV_R" if side == 0 else "DRV_L"] = _perf()
            elif r == 5:  # a frame of the wrong length
                self.bad_length += 1
            return 0
        if aid == self.id_imu:
            return FB_IMU if self.imu.on_motion(data, k8) else 0
        if aid == self.id_accel:
            m = self.imu
            if m.on_accel(data):
                self.ctrl.accel_sample(m.acc_x_mps2)
            return 0
        if aid == self.id_drive:
            if self.host.on_drive(data):
                sup = self.sup  # the host is alive (Supervisor.host_seen, inline: every tick)
                sup.host_seen_tick = self.tick
                sup.host_lost = False
            return 0
        if aid == self.id_param:
            self.params.take(data)  # a copy into the request ring; served between ticks
            return 0
        if aid == self.id_serial:
            nbytes, tick16 = self.sim_serial.decode(data)
            if tick16 == self.k16:
                self.serial_expect = nbytes
            return 0
        if aid == self.id_marker:
            # Lockstep with the simulator: its answer to Sync(k) is complete; what did not come
            # with it is lost (no need to wait for the timeout).
            _d1, _d2, _d3, tick16 = self.marker.decode(data)  # TRUTH_DIST_FIELDS
            if tick16 == self.k16:
                self.answer_done = True
            return 0
        name = self.hb_ids.get(aid)
        if name is not None:
            self.hb_seen[name] = _perf()
        elif aid not in self.known_ids:
            self.unknown_frames += 1
        return 0

    def wait_devices(self, timeout_s: float = 10.0) -> bool:
        """WAIT_DEVICES: heartbeats of DRV_R, DRV_L and IMU seen, or False at the timeout.

        The drives are held disarmed meanwhile (each drive's ``wait_frame``): an ODrive that a
        killed firmware or another program left in closed loop gets IDLE as soon as its heartbeat
        shows it, a CubeMars motor zero torque and the exit frame (which also makes it answer: it
        has no heartbeat of its own)."""
        self.safety.boot_done()
        t_end = _perf() + timeout_s
        need = ("DRV_R", "DRV_L", "IMU")
        bus, drv_r, drv_l = self.bus, self.drv_r, self.drv_l
        while True:
            now = _perf()
            self._heartbeat(NMT_PREOP, now)
            m = drv_r.wait_frame(now)
            if m is not None:
                bus.send(m)
            m = drv_l.wait_frame(now)
            if m is not None:
                bus.send(m)
            if self.serial is not None:
                if self.serial.poll(now):
                    self.hb_seen["IMU"] = now  # a good sample: the serial IMU is there
                    self.imu_updates_seen = self.serial.updates
                elif not self.realtime and self.hb_seen["IMU"] == 0.0:
                    # lockstep: the simulator's serial IMU sends its first sample with Sync(0);
                    # the port is open, which is all that can be seen before
                    self.hb_seen["IMU"] = now
            if all(self.hb_seen[n] > 0.0 for n in need):
                self.safety.devices_seen()
                return True
            if now >= t_end:
                return False
            # short reads: a heartbeat that shows an armed drive is answered within WAIT_POLL_S
            msg = bus.recv(min(WAIT_POLL_S, max(0.0, t_end - now)))
            n = 64  # frames already waiting are taken at once, at most this many (a flood)
            while msg is not None:
                self.take(msg, -1)
                t = _perf()
                m = drv_r.wait_frame(t)
                if m is not None:
                    bus.send(m)
                m = drv_l.wait_frame(t)
                if m is not None:
                    bus.send(m)
                n -= 1
                msg = bus.recv(0.0) if n > 0 else None

    # -- one tick: collect, supervise, control, send ------------------------------------------
    def collect(self, k8: int, deadline: float) -> int:
        """Read the bus until tick ``k8``'s feedback is complete, the simulator's answer is
        (lockstep), or ``deadline`` (perf_counter s); returns the Feedback bits collected."""
        got = 0
        bus = self.bus
        self.answer_done = False
        lockstep = not self.realtime
        hb_timeout = self.sp.heartbeat_timeout_s
        seen = self.hb_seen
        poll_end = _perf() + self.lockstep_poll_s if lockstep else 0.0
        # with a serial IMU the CAN frames complete the drives only; in lockstep the simulator's
        # end-of-answer marker (after SimSerial) ends the wait
        need = FB_ALL if self.serial is None else (-1 if lockstep else FB_R | FB_L)
        while got != need and not self.answer_done:
            now = _perf()
            remaining = deadline - now
            if remaining <= 0.0:
                break
            if now < poll_end:
                msg = bus.recv(0.0)  # busy-poll: the CPU never idles, so no wake-up latency
                if msg is not None:
                    got |= self.take(msg, k8)
                continue
            if lockstep and remaining > 0.05:
                # a long lockstep wait keeps an eye on the devices' heartbeats: a dead simulator
                # is a heartbeat timeout, not a wait of lockstep_timeout_s per tick
                remaining = 0.05
            msg = bus.recv(remaining)
            if msg is None:
                if lockstep and now - min(seen["DRV_R"], seen["DRV_L"], seen["IMU"]) > hb_timeout:
                    break
                continue
            got |= self.take(msg, k8)
        if self.serial is not None:
            got |= self._collect_serial(deadline, lockstep)
        self.t_feedback = _perf()  # the tick's feedback is in: compute starts (run() times it)
        return got

    def _collect_serial(self, deadline: float, lockstep: bool) -> int:
        """The serial IMU's part of the tick: read what is waiting (in lockstep until the bytes the
        simulator wrote for this tick are in); FB_IMU while the last sample is recent. The
        supervisor's monitors see a sample once (``imu_new``)."""
        s = self.serial
        now = _perf()
        s.poll(now)
        if lockstep and self.answer_done:
            t0 = now
            # a pty hands written bytes over asynchronously: wait for the count SimSerial gave
            while (self.serial_expect - s.bytes_read) & 0xFFFFFFFF < 0x80000000 and s.bytes_read != self.serial_expect:
                now = _perf()
                if now >= deadline:
                    break
                time.sleep(0.0001)
                s.poll(now)
            if now - t0 > self.serial_wait_s:
                self.serial_wait_s = now - t0
        new = s.updates != self.imu_updates_seen
        self.sup.imu_new = new
        if new:
            self.imu_updates_seen = s.updates
            self.imu_sample_tick = self.tick
            self.hb_seen["IMU"] = now
        return FB_IMU if self.tick - self.imu_sample_tick <= self.imu_max_age_ticks else 0

    def decide(self, got: int) -> None:
        """Supervise and control one tick whose fresh feedback is ``got`` (Feedback bits).

        Missing feedback is tolerated for the ride-through budget (``ride_through_s``; at least
        ``max_missed_ticks``) per device: the controller steps on the prediction of the nominal
        model from the last measured tick (the observer frozen), or with ``ride_through_s`` 0 the
        last torques are held. Beyond that, or on any other fault, FAULT latches and
        :meth:`send_commands` sends zero.
        """
        sm = self.safety
        was = self._supervise(got, self.tick)
        if sm.state != S.BALANCING:
            return
        c = self.ctrl
        pr = self.predictor
        if was != S.BALANCING:  # (the supervisor has reset its monitors)
            c.reset()
            pr.reset()
        h = self.host
        if got != FB_ALL and was == S.BALANCING:
            if not (self.ride_through and pr.anchored):
                # lost feedback, tolerated: hold the last torques rather than step on stale data
                c.hold()
                return
            # ride-through: the sensors' values as the nominal model predicts them, from the last
            # measured tick with the torques commanded since (docs/safety.md "Ride-through")
            pr.predict(self.last_cmd_r, self.last_cmd_l, c.d1, c.d2, c.d3)
            # the predicted tick stands for a sample one period after the last: the next measured
            # sample is differenced over the time since this one (not since the last measured one,
            # which spanned two periods with one step and halved the velocity: the real-time wobble)
            self.t_sample_prev += self.period
            c.observer_frozen = True
            c.step(
                pr.pitch_rad,
                pr.pitch_rate_rps,
                pr.yaw_rate_rps,
                pr.wheel_r_rad,
                pr.wheel_l_rad,
                h.v_ref_mps,
                h.yaw_rate_ref_rps,
            )
            c.observer_frozen = False
        else:
            if self.use_sample_times:
                if self.t_sample_prev >= 0.0 and was == S.BALANCING:
                    c.estimator.interval_s = self.t_sample - self.t_sample_prev
                self.t_sample_prev = self.t_sample
            m, r, l = self.imu, self.drv_r, self.drv_l
            c.step(
                m.pitch_rad,
                m.pitch_rate_rps,
                m.yaw_rate_rps,
                r.position_rad,
                l.position_rad,
                h.v_ref_mps,
                h.yaw_rate_ref_rps,
            )
            self.sup.slipping = c.slipping  # the encoder check's, next tick (firmware_py/supervision.py)
            if self.ride_through:
                pr.anchor(m.pitch_rad, m.pitch_rate_rps, m.yaw_rate_rps, r.position_rad, l.position_rad, c.v_est_mps)
        if c.input_fault:
            sm.trip(S.F_NON_FINITE)
        elif c.tipped:
            sm.trip(S.F_TIP_OVER)

    def send_commands(self, k: int) -> None:
        """The two torque commands of tick ``k``: the controller's torques while BALANCING, zero
        (torque mode off) in every other state. The one place that decides it."""
        state = self.safety.state
        on = state == S.BALANCING
        # a drive that needs arming (hal.odrive, hal.cubemars) is armed once the host's enable is
        # accepted in READY (Supervisor.arm_request); in every other state it is held disarmed
        arm = on or self.sup.arm_request
        if on:
            self.torque_r = self.ctrl.torque_r_nm
            self.torque_l = self.ctrl.torque_l_nm
        else:
            self.torque_r = self.torque_l = 0.0
        self.last_cmd_r = self.torque_r
        self.last_cmd_l = self.torque_l
        # NodeBus.send returns False for a frame the kernel refused (ENOBUFS): that drive did not
        # get this tick's torque and holds its last one; a run of such ticks is a fault
        sent_r = self.bus.send(self.drv_r.command(self.torque_r, k, on, arm))
        sent_l = self.bus.send(self.drv_l.command(self.torque_l, k, on, arm))
        if sent_r is False or sent_l is False:
            self.cmd_refused += 1
            self.refused_run += 1
            if self.refused_run > self.sp.max_refused_ticks and on:
                self.safety.trip(S.F_TX_REFUSED)
        else:
            self.refused_run = 0

    def step(self, k: int, deadline: float = 0.0, frames=None) -> int:
        """One tick ``k``: Sync, collect, supervise, control, send. Returns the Feedback bits.

        ``deadline``: perf_counter time until which the bus is read for the tick's feedback.
        ``frames``: take these frames instead of reading the bus (a recorded or made-up tick:
        the benchmark and the tests). Any exception inside: FAULT, zero torque, re-raised.
        :meth:`collect` notes when the feedback was in (``t_feedback``); :meth:`run` fills the
        latency histograms from it, outside the tick.
        """
        self.tick = k
        self.k16 = k & 0xFFFF
        k8 = k & 0xFF
        try:
            if self.use_sample_times:
                jit = self.jitter_model
                self.t_sample = _perf() if jit is None else k * self.period + jit.lateness_s(k, self.period)
            self.bus.send(self.sync.encode(k & 0xFFFFFFFF, self.period_us))
            # the previous tick's status and telemetry, and the heartbeat, go out while the
            # devices prepare their answer: off the Sync -> feedback -> command path
            st = self.status_tick
            if st >= 0:
                self._send_status(st)
                self.status_tick = -1
            t = _perf()
            if t >= self.next_hb:
                self._heartbeat(NMT_OPERATIONAL, t)
            if frames is None:
                got = self.collect(k8, deadline)
                jit = self.jitter_model
                if jit is not None and jit.lost(k, self.period):  # the jitter mode: the answer came too late
                    got = 0
            else:
                got = 0
                take = self.take
                for msg in frames:
                    got |= take(msg, k8)
            self.decide(got)
            self.send_commands(k)
            if k % self.status_every == 0:
                self.status_tick = k
        except Exception:
            # Any exception inside a tick: zero torque and FAULT, latched.
            self.safety.trip(S.F_EXCEPTION)
            self.send_commands(k)
            raise
        return got

    def run(self, ticks: int = 0) -> dict:
        """Tick until ``ticks`` ticks are done (0: until stopped). Returns the final status."""
        period = self.period
        t0 = _perf()
        self.t_start = t0
        prev_start = t0
        k = 0
        step = self.step
        report = self.report
        every = self.report_every if report is not None else 0
        noticed = False
        next_report = every if every > 0 else -1
        try:
            while not self.stopped and (ticks <= 0 or k < ticks):
                if k == next_report and report is not None:
                    report(k)  # between ticks, never inside one
                    next_report += every
                if self.realtime:
                    sched = t0 + k * period
                    now = _perf()
                    if sched > now:
                        spin = self.spin_s
                        if sched - now > spin:
                            time.sleep(sched - now - spin)
                        while _perf() < sched:
                            pass
                    start = _perf()
                    self.lateness.add((start - sched) * 1e6)
                    late = start - sched
                    if late > period:
                        # Re-anchor instead of bursting to catch up: the ticks that could not
                        # start on time are skipped (counted), the next deadline is one period on.
                        skip = int(late / period)
                        self.skipped_ticks += skip
                        self.ctrl.hold(skip)
                        # the plausibility checks must know the samples are further apart too
                        self.sup.skipped(skip)
                        t0 += skip * period
                        sched += skip * period
                    if k:
                        self.jitter.add(abs(start - prev_start - period) * 1e6)
                    prev_start = start
                    deadline = sched + self.feedback_deadline * period
                else:
                    start = _perf()
                    deadline = start + self.lockstep_timeout_s
                got = step(k, deadline)
                end = _perf()
                ps = self.params
                # live tuning between ticks: one request, after the tick's torques went out; in
                # real time only while more than half a period is left before the next deadline
                if ps.n_in != ps.n_out and (not self.realtime or t0 + (k + 1) * period - end > 0.5 * period):
                    ps.serve(k)
                if self.sup.refusal and not noticed:
                    noticed = True
                    text = self.refusal_text()
                    if self.notice is not None and text is not None:
                        self.notice(text)
                if got == FB_ALL:
                    self.feedback.add((self.t_feedback - start) * 1e6)
                self.compute.add((end - self.t_feedback) * 1e6)
                if self.realtime and end > t0 + (k + 1) * period:
                    self.overruns += 1
                k += 1
        finally:
            self.wall_s = _perf() - t0
            self.tick = k
            if self.status_tick >= 0:
                try:
                    self._send_status(self.status_tick)
                except Exception:  # noqa: BLE001 - the bus may be gone; shutdown_commands tries too
                    pass
                self.status_tick = -1
            self.shutdown_commands(k)
        return self.status()

    def shutdown_commands(self, k: int) -> None:
        """Zero torque, torque mode off, heartbeat 'stopped': the last frames a run sends."""
        try:
            self.torque_r = self.torque_l = 0.0
            for d in (self.drv_r, self.drv_l):
                # a drive that must see zero torque before it leaves motor mode (CubeMars: it keeps
                # its last command across exit and enter) has a sequence; the others one frame
                for m in getattr(d, "disarm_sequence", None) or (d.disarm_now(k),):
                    self.bus.send(m)
            self._send_status(k)
            self.next_hb = 0.0
            self._heartbeat(NMT_STOPPED, _perf())
        except Exception:  # noqa: BLE001 - the bus may be gone already; nothing more can be sent
            pass

    def _send_status(self, k: int) -> None:
        c, sm, bus, sup = self.ctrl, self.safety, self.bus, self.sup
        bus.send(
            self.st_status.encode(
                sm.state,
                sm.fault,
                c.mode_id,
                1 if sm.state == S.BALANCING else 0,
                k & 0xFFFF,
                self.overruns & 0xFFFF,
                sup.missed_feedback & 0xFFFF,
            )
        )
        lat = self.lateness
        bus.send(
            self.st_timing.encode(lat.percentile(50), lat.percentile(99), lat.max_seen, self.jitter.percentile(99))
        )
        r, l, m, h = self.drv_r, self.drv_l, self.imu, self.host
        # E2E status counts (index = E2EStatus), summed without generators: nothing allocated here
        cr, cl, cm, ch = r.checker.counts, l.checker.counts, m.checker.counts, h.checker.counts
        i = E2E_WRONG_CRC
        crc = cr[i] + cl[i] + cm[i] + ch[i]
        i = E2E_WRONG_SEQ
        seq = cr[i] + cl[i] + cm[i] + ch[i] + r.stale + l.stale + m.stale  # and stale ticks
        i = E2E_REPEATED
        rep = cr[i] + cl[i] + cm[i] + ch[i]
        i = E2E_SOME_LOST
        lost = cr[i] + cl[i] + cm[i] + ch[i]
        bad = self.bad_length + self.unknown_frames + r.out_of_range + l.out_of_range + m.out_of_range + h.out_of_range
        timeouts = sup.missed_feedback + sup.host_timeouts + sup.heartbeat_timeouts
        cm = self.counter_masks
        bus.send(
            self.st_counters.encode(
                crc & cm[0],
                seq & cm[1],
                rep & cm[2],
                timeouts & cm[3],
                bad & cm[4],
                lost & cm[5],
                c.asin_clamp_count & cm[6],
            )
        )
        bus.send(self.tm_ref.encode(c.theta_ref_rad, c.v_ref_mps, c.v_est_mps, c.estimator.theta_rad))
        bus.send(self.tm_dist.encode(c.d1, c.d2, c.d3, k & 0xFFFF))
        bus.send(self.tm_torque.encode(self.torque_r, self.torque_l, c.comp_r_nm, c.comp_l_nm))
        if k % self.params_every == 0:
            bus.send(self.params.status_frame())

    def refusal_text(self) -> str | None:
        """Why the firmware refused to arm (FAULT BAD_CONFIG), in one line naming the figures and
        the key to change; None when it did not."""
        sup = self.sup
        if sup.refusal == REFUSED_NONE:
            return None
        d = self.drv_r if sup.refusal_side == 0 else self.drv_l
        side = "RL"[sup.refusal_side]
        if sup.refusal == REFUSED_FEEDBACK_RATE:
            got_ms = sup.refusal_ticks * 1e3 / self.rate_hz
            need_ms = 1e3 / self.rate_hz
            return (
                f"refused to arm: drive {side} ({d.describe()}) sends its feedback every {got_ms:g} ms "
                f"({sup.refusal_ticks} ticks); the {self.rate_hz:g} Hz loop needs it every tick ({need_ms:g} ms): "
                f"set {d.rate_hint(need_ms)}"
            )
        return f"refused to arm: drive {side} ({d.describe()}): {d.refusal_text()}"

    def status(self) -> dict:
        sm, c = self.safety, self.ctrl
        devs = {"drv_r": self.drv_r, "drv_l": self.drv_l, "imu": self.imu, "host": self.host}
        e2e = {
            name: {
                "rejected": d.rejected,
                "updates": d.updates,
                "stale": getattr(d, "stale", 0),
                "wrong_crc": d.checker.count(4),
                "wrong_sequence": d.checker.count(3),
                "repeated": d.checker.count(1),
                "some_lost": d.checker.count(2),
            }
            for name, d in devs.items()
        }
        sim_s = self.tick * self.period
        return {
            "ticks": self.tick,
            "rate_hz": self.rate_hz,
            "clock": "wall" if self.realtime else "lockstep",
            "sample_times": self.use_sample_times,
            "lockstep_jitter": None if self.jitter_model is None else self.jitter_model.spec(),
            "state": sm.name,
            "fault": S.FAULT_NAMES[sm.fault],
            "mode": c.mode,
            "overruns": self.overruns,
            "skipped_ticks": self.skipped_ticks,
            "missed_feedback": self.sup.missed_feedback,
            # ticks stepped on the model's prediction (feedback missing), in how many gaps, the
            # longest gap bridged; the budget (ride_through_s; 0: the torques held instead)
            "ride_through": {
                "budget_s": self.sp.ride_through_s,
                "budget_ticks": self.sup.max_missed,
                "gaps": self.predictor.gaps,
                "predicted_ticks": self.predictor.ticks,
                "longest_ticks": self.predictor.longest_ticks,
                "longest_s": round(self.predictor.longest_ticks * self.period, 6),
            },
            "lateness_us": self.lateness.summary(),
            "period_jitter_us": self.jitter.summary(),
            "compute_us": self.compute.summary(),
            "feedback_us": self.feedback.summary(),
            "unknown_frames": self.unknown_frames,
            "bad_length": self.bad_length,
            "out_of_range": {n: d.out_of_range for n, d in devs.items()},
            "host_timeouts": self.sup.host_timeouts,
            "heartbeat_timeouts": self.sup.heartbeat_timeouts,
            "plausibility": {
                "imu_jumps": self.sup.imu_monitor.jump_count,
                "imu_stuck": self.sup.imu_monitor.stuck_count,
                "encoder_mismatch": self.sup.enc_monitor.mismatch_count,
                "driver_low_torque": int(self.sup.tq_r.implausible) + int(self.sup.tq_l.implausible),
            },
            "own_echo_dropped": getattr(self.bus, "own_dropped", 0),
            # frames sent per ID (a NodeBus counts them): what the run's record is checked against
            "tx_frames": self.bus.tx_report() if hasattr(self.bus, "tx_report") else None,
            "kernel_filter": getattr(self.bus, "kernel_filter_state", "none"),
            # frames the kernel refused to send (ENOBUFS), per ID, and the ticks with a refused torque
            "tx_refused": self.bus.refused_report() if hasattr(self.bus, "refused_report") else None,
            "cmd_refused_ticks": self.cmd_refused,
            # the kernel's drop counter of this socket: receive-queue overflows (socketcan, whose
            # CAN_RAW_FILTER is not counted), on udp with the BPF filter also every frame the filter
            # dropped by design ("filtered+overflow"); and CAN error frames received
            "rx_dropped_in_kernel": self.bus.kernel_drops() if hasattr(self.bus, "kernel_drops") else None,
            "rx_dropped_in_kernel_counts": "filtered+overflow"
            if str(getattr(self.bus, "kernel_filter_state", "")).startswith("bpf")
            else "overflow",
            "error_frames": self.error_frames,
            "asin_clamps": c.asin_clamp_count,
            # why the firmware would not arm (FAULT BAD_CONFIG), or None
            "refusal": self.refusal_text(),
            # the slip hold (ControllerParams.slip_threshold_mps; None: off): ImuAccel frames read and
            # rejected, slip episodes and time declared, ticks the encoder check skipped for slip
            "slip_hold": None
            if c.slip is None
            else {
                "imu_accel_frames": self.imu.accel_updates if self.id_accel >= 0 else 0,
                "imu_accel_rejected": self.imu.accel_rejected if self.id_accel >= 0 else 0,
                "episodes": c.slip.events,
                "declared_s": round(c.slip.ticks * c.params.dt_s, 3),
                "encoder_check_skipped_ticks": self.sup.slip_skipped_ticks,
            },
            "e2e": e2e,
            # live tuning: sets applied, refusals, requests dropped (ring full), the last changes
            "params": self.params.status(),
            "rt": self.rt_applied,
            "wall_s": round(self.wall_s, 3),
            "rtf": round(sim_s / self.wall_s, 3) if self.wall_s > 0 else None,
        }
