"""The recorded closed-loop feedback and the firmware tick that replays it, shared by the ``step``,
``tick`` and ``alloc`` benchmarks.

:func:`record_feedback` runs the closed loop (plant, the simulator's own node encoders, this
firmware) in lockstep without a bus and keeps the bytes (:class:`Recording`), so the alive counters
advance as on the bus and a replay from tick 0 reproduces the recorded torques exactly.
:class:`FastTick` is the firmware's full tick compute, bus system calls excluded:
:class:`FirmwareLoop`'s own methods on a bus whose ``send`` does nothing (:class:`NullBus`)."""

from __future__ import annotations

import time
from array import array
from typing import Any

import can

from firmware_py import safety as S
from firmware_py.controller import Controller
from firmware_py.loop import FirmwareLoop
from firmware_py.params import ControllerParams
from hal.codec import CodecSet

from .common import MODE, _pc

FRAME_CYCLE = 1024  # pre-encoded ticks: a multiple of 16 (alive counter) and 256 (8-bit tick tag)


class NullBus:
    """A bus whose ``send`` does nothing and that never receives: no system calls."""

    __slots__ = ()

    def send(self, msg, timeout=None) -> None:
        pass

    def recv(self, timeout=None):
        return None


class RecordingBus:
    """A bus that keeps a copy of every frame sent (verification only, not timed)."""

    def __init__(self) -> None:
        self.sent: list = []

    def send(self, msg, timeout=None) -> None:
        self.sent.append((msg.arbitration_id, bytes(msg.data)))

    def recv(self, timeout=None):
        return None


HEARTBEAT_NODES = ("DRV_R", "DRV_L", "IMU", "HOST")
FEEDBACK = ("DriveCmd", "MotorFb_R", "MotorFb_L", "ImuMotion")  # the order the simulator answers a Sync


def bench_scenario(duration_s: float):
    """A long lockstep drive for the recorded feedback: flat ground, forward, turn, stop, back,
    a 3 kg weight put on ahead of the axle at 20 s and taken off at 60 s, repeated (net zero travel
    per 40 s cycle)."""
    from sim_bus.scenarios import Command, PayloadEvent, Scenario

    cycle = (
        (0.0, 1.0, 0.0),
        (8.0, 1.0, 0.4),
        (12.0, 0.0, 0.0),
        (16.0, -1.0, 0.0),
        (24.0, -1.0, -0.4),
        (28.0, 0.0, 0.0),
        (32.0, 0.5, 0.0),
        (36.0, -0.5, 0.0),
    )
    cmds = []
    t0 = 0.0
    while t0 < duration_s:
        cmds += [Command(t0 + t, v, y) for t, v, y in cycle if t0 + t < duration_s]
        t0 += 40.0
    events = (PayloadEvent(20.0, 3.0, forward_m=0.08, height_m=0.25), PayloadEvent(60.0, 0.0))
    return Scenario(
        name="bench-drive",
        figure="-",
        description="twip bench: recorded closed-loop feedback",
        duration_s=float(duration_s),
        terrain=((0.0, 0.0),),
        commands=tuple(cmds),
        payload_events=events,
    )


class Recording:
    """The feedback frames the firmware received in a closed-loop lockstep run: per tick k the
    data of ``FEEDBACK`` (DriveCmd, MotorFb_R, MotorFb_L, ImuMotion: 4 x 8 bytes of ``blob`` at
    32 k), as the simulator's own nodes encoded them (E2E alive counters and tick tags advance as
    on the bus), and the torques the firmware commanded (``torques[2k]``, ``torques[2k + 1]``).
    A replay from tick 0 into a fresh firmware of the same mode reproduces those torques exactly.
    ``inputs[7k:7k + 7]``: the controller's inputs of tick k (pitch, pitch rate, yaw rate, wheel
    angles R/L, v_ref, yaw-rate ref) as the firmware decoded them."""

    __slots__ = ("ids", "blob", "torques", "inputs", "n", "mode", "rate_hz", "scenario", "wall_s")

    def __init__(self, ids, blob, torques, inputs, n, mode, rate_hz, scenario, wall_s) -> None:
        self.ids, self.blob, self.torques, self.inputs, self.n = ids, blob, torques, inputs, n
        self.mode, self.rate_hz, self.scenario, self.wall_s = mode, rate_hz, scenario, wall_s

    def step_inputs(self, n: int) -> list:
        """The controller inputs of ticks 0..n-1 as tuples (for :func:`bench_step`)."""
        if n > self.n:
            raise ValueError(f"{n} steps beyond the recording ({self.n} ticks)")
        x = self.inputs
        return [tuple(x[7 * k : 7 * k + 7]) for k in range(n)]


class _ToDrivers:
    """The firmware's bus in the recording loop: MotorCmd frames go to the simulated drivers."""

    def __init__(self, drv_r, drv_l) -> None:
        self.by_id = {drv_r.cmd_id: drv_r, drv_l.cmd_id: drv_l}

    def send(self, msg, timeout=None) -> None:
        d = self.by_id.get(msg.arbitration_id)
        if d is not None:
            d.on_cmd(msg.data, 0.0)

    def recv(self, timeout=None):
        return None


def record_feedback(ticks: int, mode: str = MODE, rate_hz: float = 500.0) -> Recording:
    """Run the closed loop in lockstep without a bus and keep the frames the firmware received.

    Per tick k, as ``SimServer`` in lockstep: torques last commanded applied, physics advanced one
    period (k > 0), the scenario updated at t_k, sensors sampled; the scenario node, both motor
    driver nodes and the IMU node encode DriveCmd, MotorFb_R/L, ImuMotion; the firmware
    (``FirmwareLoop`` methods, as :class:`FastTick` replays them) dispatches them, steps and sends
    its commands to the driver nodes."""
    from sim_bus.devices import ImuNode, MotorDriverNode, ScenarioNode, make_codecs
    from sim_bus.world import make_world

    t_start = time.perf_counter()
    sc = bench_scenario(ticks / rate_hz + 1.0)
    plant, sensors = make_world(sc)
    sim_codecs = make_codecs()
    drv_r, drv_l = MotorDriverNode("R", sim_codecs), MotorDriverNode("L", sim_codecs)
    imu, host = ImuNode(sim_codecs), ScenarioNode(sc, sim_codecs)
    blob = bytearray(32 * ticks)
    torques = array("d", bytes(16 * ticks))
    inputs = array("d", bytes(56 * ticks))
    fw = FastTick(None, mode, rate_hz, bus=_ToDrivers(drv_r, drv_l))
    lp = fw.loop
    pos = [0]

    def capture(msg) -> None:
        o = pos[0]
        blob[o : o + 8] = msg.data
        pos[0] = o + 8

    dt = 1.0 / rate_hz
    for k in range(ticks):
        if k:
            plant.command_torque(drv_r.torque_nm, drv_l.torque_nm)
            plant.advance(dt)
        host.update(plant, k * dt)
        reading = sensors.sample(plant)
        pos[0] = 32 * k
        drv_r.sync_tick = drv_l.sync_tick = k
        host.send_drive(capture, k * dt, always=True)  # every tick: the worst case of the bus's 50 Hz
        drv_r.send_feedback(capture, reading, k)
        drv_l.send_feedback(capture, reading, k)
        imu.send_motion(capture, reading, k)
        fw.load(blob, k)
        fw.tick(k)
        torques[2 * k] = lp.torque_r
        torques[2 * k + 1] = lp.torque_l
        m, r, l, h = lp.imu, lp.drv_r, lp.drv_l, lp.host
        inputs[7 * k : 7 * k + 7] = array(
            "d",
            (
                m.pitch_rad,
                m.pitch_rate_rps,
                m.yaw_rate_rps,
                r.position_rad,
                l.position_rad,
                h.v_ref_mps,
                h.yaw_rate_ref_rps,
            ),
        )
    ids = tuple(fw.codecs[n].frame_id for n in FEEDBACK)
    return Recording(
        ids, bytes(blob), torques, inputs, ticks, mode, rate_hz, sc.name, round(time.perf_counter() - t_start, 2)
    )


def heartbeat_frames(codecs: CodecSet | None = None) -> tuple:
    """One heartbeat (State 5, operational) of each device the firmware watches."""
    c = codecs or CodecSet.from_dbc()
    out = []
    for n in HEARTBEAT_NODES:
        buf = bytearray(8)
        c[f"Heartbeat_{n}"].encode_into(buf, 5, 1)
        out.append(can.Message(arbitration_id=c[f"Heartbeat_{n}"].frame_id, is_extended_id=False, data=buf, dlc=8))
    return tuple(out)


class FastTick:
    """The firmware's tick (:meth:`FirmwareLoop.step`, the method its ``run`` calls) on a
    :class:`NullBus`, fed from a :class:`Recording`; ``run(k0, n)`` does ticks k0 .. k0+n-1,
    ``timed(k0, n, out)`` also times each.

    Per tick k, ``step(k, frames=...)``: ``Sync`` encoded and sent (and, after it, the status and
    telemetry of the last status tick: six frames every ``status_every`` ticks), DriveCmd,
    MotorFb_R, MotorFb_L and ImuMotion taken (E2E check, decode, range checks), supervision
    (watchdogs, plausibility, safety), state estimate and controller step, two E2E-protected
    commands, the tick's feedback and compute times into their histograms; every rate/10 ticks (10
    Hz) the device heartbeats are taken too, as they come on a bus (and once before each run,
    untimed, so that a pause between runs trips no heartbeat timeout). The frames are four reusable
    ``can.Message`` whose data is copied from the recording before each tick (outside the timed
    region).
    """

    def __init__(
        self,
        recording: Recording | None,
        mode: str = MODE,
        rate_hz: float = 500.0,
        status_every: int = 5,
        bus: Any = None,
    ) -> None:
        self.rec = recording
        if recording is not None:
            mode, rate_hz = recording.mode, recording.rate_hz
        self.codecs = CodecSet.from_dbc()
        self.loop = FirmwareLoop(
            bus if bus is not None else NullBus(),
            Controller(ControllerParams(mode=mode, rate_hz=rate_hz)),
            self.codecs,
            rate_hz=rate_hz,
            status_every=status_every,
        )
        self.loop.safety.boot_done()
        self.loop.safety.devices_seen()
        self.msgs = tuple(
            can.Message(arbitration_id=self.codecs[n].frame_id, is_extended_id=False, data=bytearray(8), dlc=8)
            for n in FEEDBACK
        )
        self.datas = tuple(m.data for m in self.msgs)
        self.heartbeats = heartbeat_frames(self.codecs)
        self.msgs_hb = self.msgs + self.heartbeats  # a tick on which the heartbeats come too
        self.hb_every = max(1, int(round(rate_hz / 10.0)))
        self.period_us = int(round(1e6 / rate_hz))
        self._refresh()

    def _refresh(self) -> None:
        for m in self.heartbeats:
            self.loop.take(m, -1)

    def _need(self, k0: int, n: int) -> bytes:
        rec = self.rec
        if rec is None or k0 + n > rec.n:
            have = 0 if rec is None else rec.n
            raise ValueError(f"ticks {k0}..{k0 + n - 1} beyond the recording ({have} ticks)")
        return rec.blob

    def load(self, blob, k: int) -> None:
        """Copy tick k's frames from ``blob`` into the reusable messages."""
        o = 32 * k
        d0, d1, d2, d3 = self.datas
        d0[:] = blob[o : o + 8]
        d1[:] = blob[o + 8 : o + 16]
        d2[:] = blob[o + 16 : o + 24]
        d3[:] = blob[o + 24 : o + 32]

    def tick(self, k: int) -> None:
        """One tick on the frames loaded (the body of :meth:`run`, for the recorder)."""
        self.loop.step(k, frames=self.msgs_hb if k % self.hb_every == 0 else self.msgs)

    def run(self, k0: int, n: int) -> None:
        blob = self._need(k0, n)
        self._refresh()
        step = self.loop.step
        hbe, fr, fr_hb = self.hb_every, self.msgs, self.msgs_hb
        d0, d1, d2, d3 = self.datas
        for k in range(k0, k0 + n):
            o = 32 * k
            d0[:] = blob[o : o + 8]
            d1[:] = blob[o + 8 : o + 16]
            d2[:] = blob[o + 16 : o + 24]
            d3[:] = blob[o + 24 : o + 32]
            step(k, 0.0, fr_hb if k % hbe == 0 else fr)

    def timed(self, k0: int, n: int, out: array) -> None:
        blob = self._need(k0, n)
        self._refresh()
        step = self.loop.step
        hbe, fr, fr_hb = self.hb_every, self.msgs, self.msgs_hb
        d0, d1, d2, d3 = self.datas
        pc = _pc
        i = 0
        for k in range(k0, k0 + n):
            o = 32 * k
            d0[:] = blob[o : o + 8]
            d1[:] = blob[o + 8 : o + 16]
            d2[:] = blob[o + 16 : o + 24]
            d3[:] = blob[o + 24 : o + 32]
            frames = fr_hb if k % hbe == 0 else fr
            t0 = pc()
            step(k, 0.0, frames)
            t1 = pc()
            out[i] = t1 - t0
            i += 1

    def check(self) -> dict:
        lp = self.loop
        devs = (lp.drv_r, lp.drv_l, lp.imu, lp.host)
        return {
            "state": lp.safety.name,
            "fault": S.FAULT_NAMES[lp.safety.fault],
            "missed_feedback": lp.missed_feedback,
            "e2e_rejected": sum(d.rejected for d in devs),
            "out_of_range": sum(getattr(d, "out_of_range", 0) for d in devs),
            "saturated": lp.ctrl.saturated,
            "asin_clamps": lp.ctrl.asin_clamp_count,
            "steps": lp.ctrl.steps,
        }


def replay_torque_error(t: FastTick, n: int) -> float:
    """Largest |torque - recorded torque| (N m) over ticks 0..n-1 replayed into ``t`` (fresh)."""
    rec = t.rec
    err = 0.0
    lp = t.loop
    for k in range(n):
        t.run(k, 1)
        e = max(abs(lp.torque_r - rec.torques[2 * k]), abs(lp.torque_l - rec.torques[2 * k + 1]))
        if e > err:
            err = e
    return err
