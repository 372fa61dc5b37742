"""Performance figures of the firmware, the simulator and the bus runs (``twip bench``).

Nothing here asserts a speed: every function measures and returns plain dicts (JSON-ready).
Sections (each a function, run in this order by :func:`run_all`):

* ``step``: :meth:`Controller.step` per mode, each call timed with ``time.perf_counter_ns``; the
  clock's own cost (median of back-to-back reads, ``timer_overhead_ns``) is subtracted from every
  sample; a batched run (one clock read around the whole loop, minus the empty loop) gives the
  mean without any per-call timer. Inputs: those of the recorded closed loop (below).
* ``tick``: the firmware's full tick compute, bus system calls excluded: :class:`FirmwareLoop`'s
  own methods (``Sync`` encode, ``_dispatch`` of DriveCmd, MotorFb_R, MotorFb_L, ImuMotion:
  decode from bytes, E2E check, ``_control``: watchdogs, plausibility, safety, state estimate,
  control step, ``_send_commands``: two E2E-protected commands, every ``status_every`` ticks
  ``_send_status``: six frames) on a bus whose ``send`` does nothing (:class:`FastTick`). The
  frames are pre-encoded (DriveCmd in every tick: the worst case; on the bus it comes at 50 Hz and
  on change): :func:`record_feedback` runs the closed loop (plant, the simulator's own
  node encoders, this firmware) in lockstep without a bus and keeps the bytes, so the alive
  counters advance as on the bus and a replay from tick 0 reproduces the recorded torques exactly
  (checked). Then the same tick done the obvious way (:class:`NaiveTick`: the same FirmwareLoop
  code with every compiled codec swapped for cantools ``decode_message`` / ``encode_message`` and
  a new ``can.Message`` per sent frame, and numpy arrays for M, C, G, B and B~ built every tick with
  ``np.linalg.solve`` / ``inv`` / ``pinv``), in the same run; it sends byte-identical frames
  (checked); the ratio of the medians is ``tick_speedup``, both timed in alternating blocks.
* ``alloc``: ``sys.getallocatedblocks()`` and tracemalloc across the full ticks, gc enabled, gc
  collections counted with ``gc.callbacks``.
* ``plant``: :meth:`Plant.advance` (RK4 substeps at 2 kHz) inside a closed loop, substeps per s,
  compiled and as plain Python.
* ``lockstep``: real-time factor of ``ramp-climb`` (simulated s per wall s) per transport: direct
  calls in one process, python-can ``virtual`` (FirmwareLoop and SimServer threads; also with the
  process pinned to one CPU),
  ``udp_multicast`` across processes (``tools.cmd_run.run_over_bus`` without its logger) with
  the programs' defaults (blocking waits), with the PM QoS request (``--cpu-dma-latency-us 0``),
  with every lockstep speed option (that, ``--lockstep-poll-us`` and a CPU each), and with
  ``twip run``'s bus logger as a third process; socketcan ``vcan0`` where it is up. The bus cases'
  ``rtf`` is over the firmware loop's own wall time (as for ``virtual``); ``rtf_process`` also
  counts the programs' start-up.
* ``realtime``: the wall-clock loop at 500 Hz and 1 kHz over udp_multicast across processes
  (lateness, period jitter, overruns, missed feedback from twip-fw's status; the Sync period as
  the bus logger saw it), with a baseline of the machine itself: ``time.sleep(0.001)`` wake-up
  lateness over the same duration. Extra twip-fw options (``rt_options``) run each case again.
"""
from __future__ import annotations

import gc
import math
import os
import platform
import shlex
import sys
import tempfile
import threading
import time
import tracemalloc
import uuid
from array import array
from dataclasses import replace
from typing import Any, Callable, Sequence

import can
import numpy as np

from firmware_py import safety as S
from firmware_py.compensation import ConventionalCompensation, ModulatedCompensation
from firmware_py.controller import Controller
from firmware_py.loop import FirmwareLoop
from firmware_py.observer import AuxNdob
from firmware_py.params import MODES, ControllerParams, RobotParams
from hal.codec import CodecSet, MessageCodec
from hal.devices import MotorDriver

__all__ = [
    "SECTIONS", "machine", "timer_overhead_ns", "bench_step", "NullBus", "Recording", "record_feedback", "FastTick",
    "NaiveTick", "CantoolsCodec", "verify_naive", "bench_tick", "bench_alloc", "bench_plant", "bench_lockstep", "sleep_baseline",
    "bench_realtime", "run_all", "format_report",
]

SECTIONS = ("step", "tick", "alloc", "plant", "lockstep", "realtime")
SCENARIO = "ramp-climb"
MODE = "ndob-pitchref"
FRAME_CYCLE = 1024  # pre-encoded ticks: a multiple of 16 (alive counter) and 256 (8-bit tick tag)
_pc = time.perf_counter_ns


# --------------------------------------------------------------------------------------------------
# helpers


def _read_cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine() -> dict:
    """What the figures were measured on."""
    import cantools

    try:
        allowed = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        allowed = None
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = None
    return {
        "nproc": os.cpu_count(), "cpus_allowed": allowed, "cpu_model": _read_cpu_model(),
        "python": platform.python_version(), "implementation": platform.python_implementation(),
        "platform": platform.platform(), "kernel": platform.release(),
        "numpy": np.__version__, "cantools": cantools.__version__, "python_can": can.__version__,
        "gc_threshold": list(gc.get_threshold()), "loadavg": load,
    }


def _dist_us(ns: Any, overhead_ns: float = 0.0) -> dict:
    """median / p99 / p99.9 / max / mean in us of samples in ns, ``overhead_ns`` subtracted."""
    a = np.frombuffer(ns, dtype=np.int64).astype(np.float64) if isinstance(ns, array) else np.asarray(ns, float)
    if a.size == 0:
        return {"n": 0, "median": None, "p99": None, "p999": None, "max": None, "mean": None}
    a = np.maximum(a - overhead_ns, 0.0) / 1000.0
    p50, p99, p999 = np.percentile(a, [50, 99, 99.9])
    return {"n": int(a.size), "median": round(float(p50), 3), "p99": round(float(p99), 3),
            "p999": round(float(p999), 3), "max": round(float(a.max()), 3), "mean": round(float(a.mean()), 3)}


def _samples(n: int) -> array:
    return array("q", bytes(8 * n))


def timer_overhead_ns(n: int = 200_000) -> dict:
    """Cost of one ``perf_counter_ns`` reading: back-to-back pairs (median, min, p99) in ns."""
    out = _samples(n)
    pc = _pc
    for i in range(n):
        t0 = pc()
        t1 = pc()
        out[i] = t1 - t0
    a = np.frombuffer(out, dtype=np.int64)
    return {"median": float(np.median(a)), "min": int(a.min()), "p99": float(np.percentile(a, 99)), "n": n}


# --------------------------------------------------------------------------------------------------
# controller step


def _step_inputs(n: int, dt: float = 0.002) -> list:
    """Smooth sensor inputs (pitch, rates, wheel angles, references) for ``n`` steps."""
    out = []
    for k in range(n):
        t = k * dt
        out.append((0.05 * math.sin(t), 0.05 * math.cos(t), 0.01 * math.sin(0.3 * t),
                    3.0 * t + 0.2 * math.sin(2.0 * t), 3.0 * t + 0.001, 0.5, 0.1))
    return out


def bench_step(steps: int = 100_000, modes: Sequence[str] = MODES, overhead_ns: float | None = None,
               warmup: int = 2000, recording: "Recording | None" = None) -> dict:
    """Per mode: per-call distribution (us, clock cost subtracted) and the batched mean (us).

    Inputs: the controller inputs of a :class:`Recording` (a closed loop of its mode: the other
    modes see that loop's motion, not their own) or, without one, smooth synthetic ones."""
    if overhead_ns is None:
        overhead_ns = timer_overhead_ns(min(steps, 100_000))["median"]
    inputs = recording.step_inputs(steps + warmup) if recording is not None else _step_inputs(steps + warmup)
    warm, timed = inputs[:warmup], inputs[warmup:]
    res: dict[str, Any] = {}
    pc = _pc
    for mode in modes:
        c = Controller(ControllerParams(mode=mode))
        step = c.step
        for a in warm:
            step(*a)
        out = _samples(len(timed))
        i = 0
        for a in timed:
            t0 = pc()
            step(*a)
            t1 = pc()
            out[i] = t1 - t0
            i += 1
        d = _dist_us(out, overhead_ns)
        # batched: one clock read around the loop, minus the same loop with a no-op body
        c.reset()
        for a in warm:
            step(*a)
        t0 = pc()
        for a in timed:
            step(*a)
        t1 = pc()
        for a in timed:
            pass
        t2 = pc()
        d["batched_mean"] = round(max(0.0, (t1 - t0) - (t2 - t1)) / len(timed) / 1000.0, 3)
        d["tipped"] = c.tipped
        d["inputs"] = f"recorded closed loop ({recording.mode})" if recording is not None else "synthetic"
        res[mode] = d
    return res


# --------------------------------------------------------------------------------------------------
# full tick: the firmware's own methods on a bus that does nothing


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

    cycle = ((0.0, 1.0, 0.0), (8.0, 1.0, 0.4), (12.0, 0.0, 0.0), (16.0, -1.0, 0.0), (24.0, -1.0, -0.4),
             (28.0, 0.0, 0.0), (32.0, 0.5, 0.0), (36.0, -0.5, 0.0))
    cmds = []
    t0 = 0.0
    while t0 < duration_s:
        cmds += [Command(t0 + t, v, y) for t, v, y in cycle if t0 + t < duration_s]
        t0 += 40.0
    events = (PayloadEvent(20.0, 3.0, forward_m=0.08, height_m=0.25), PayloadEvent(60.0, 0.0))
    return Scenario(name="bench-drive", figure="-", description="twip bench: recorded closed-loop feedback",
                    duration_s=float(duration_s), terrain=((0.0, 0.0),), commands=tuple(cmds),
                    payload_events=events)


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
        return [tuple(x[7 * k:7 * k + 7]) for k in range(n)]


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
    from sim_bus.nodes import ImuNode, MotorDriverNode, ScenarioNode, make_codecs

    from .inprocess import make_world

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
        blob[o:o + 8] = msg.data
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
        inputs[7 * k:7 * k + 7] = array("d", (m.pitch_rad, m.pitch_rate_rps, m.yaw_rate_rps, r.position_rad,
                                              l.position_rad, h.v_ref_mps, h.yaw_rate_ref_rps))
    ids = tuple(fw.codecs[n].frame_id for n in FEEDBACK)
    return Recording(ids, bytes(blob), torques, inputs, ticks, mode, rate_hz, sc.name,
                     round(time.perf_counter() - t_start, 2))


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
    """The firmware's tick (``FirmwareLoop``'s own methods) on a :class:`NullBus`, fed from a
    :class:`Recording`; ``run(k0, n)`` does ticks k0 .. k0+n-1, ``timed(k0, n, out)`` also times each.

    Per tick k: ``Sync`` encoded and sent, ``_dispatch`` of DriveCmd, MotorFb_R, MotorFb_L and
    ImuMotion (E2E check, decode, range checks), ``_control`` (watchdogs, plausibility, safety,
    state estimate, controller step), ``_send_commands`` (two E2E-protected commands), every
    ``status_every`` ticks ``_send_status`` (six frames); every rate/10 ticks (10 Hz) the device
    heartbeats are dispatched too, as they come on a bus (and once before each run, untimed, so that
    a pause between runs trips no heartbeat timeout). The frames are four reusable ``can.Message``
    whose data is copied from the recording before each tick (outside the timed region).
    """

    def __init__(self, recording: Recording | None, mode: str = MODE, rate_hz: float = 500.0,
                 status_every: int = 5, bus: Any = None) -> None:
        self.rec = recording
        if recording is not None:
            mode, rate_hz = recording.mode, recording.rate_hz
        self.codecs = CodecSet.from_dbc()
        self.loop = FirmwareLoop(bus if bus is not None else NullBus(),
                                 Controller(ControllerParams(mode=mode, rate_hz=rate_hz)),
                                 self.codecs, rate_hz=rate_hz, status_every=status_every)
        self.loop.safety.boot_done()
        self.loop.safety.devices_seen()
        self.msgs = tuple(can.Message(arbitration_id=self.codecs[n].frame_id, is_extended_id=False,
                                      data=bytearray(8), dlc=8) for n in FEEDBACK)
        self.datas = tuple(m.data for m in self.msgs)
        self.heartbeats = heartbeat_frames(self.codecs)
        self.hb_every = max(1, int(round(rate_hz / 10.0)))
        self.period_us = int(round(1e6 / rate_hz))
        self._refresh()

    def _refresh(self) -> None:
        for m in self.heartbeats:
            self.loop._dispatch(m, -1)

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
        d0[:] = blob[o:o + 8]
        d1[:] = blob[o + 8:o + 16]
        d2[:] = blob[o + 16:o + 24]
        d3[:] = blob[o + 24:o + 32]

    def tick(self, k: int) -> None:
        """One tick on the frames loaded (the body of :meth:`run`, for the recorder)."""
        lp = self.loop
        m0, m1, m2, m3 = self.msgs
        lp.k16 = k & 0xFFFF
        lp.bus.send(lp.sync.encode(k & 0xFFFFFFFF, self.period_us))
        k8 = k & 0xFF
        got = lp._dispatch(m0, k8)
        got |= lp._dispatch(m1, k8)
        got |= lp._dispatch(m2, k8)
        got |= lp._dispatch(m3, k8)
        if k % self.hb_every == 0:
            for m in self.heartbeats:
                lp._dispatch(m, k8)
        lp._control(got)
        lp._send_commands(k)
        if k % lp.status_every == 0:
            lp._send_status(k)
        lp.tick = k + 1

    def run(self, k0: int, n: int) -> None:
        blob = self._need(k0, n)
        self._refresh()
        lp = self.loop
        send = lp.bus.send
        sync_enc = lp.sync.encode
        dispatch, control, commands, status = lp._dispatch, lp._control, lp._send_commands, lp._send_status
        se, pus = lp.status_every, self.period_us
        hbs, hbe = self.heartbeats, self.hb_every
        m0, m1, m2, m3 = self.msgs
        d0, d1, d2, d3 = self.datas
        for k in range(k0, k0 + n):
            o = 32 * k
            d0[:] = blob[o:o + 8]
            d1[:] = blob[o + 8:o + 16]
            d2[:] = blob[o + 16:o + 24]
            d3[:] = blob[o + 24:o + 32]
            lp.k16 = k & 0xFFFF
            send(sync_enc(k & 0xFFFFFFFF, pus))
            k8 = k & 0xFF
            got = dispatch(m0, k8)
            got |= dispatch(m1, k8)
            got |= dispatch(m2, k8)
            got |= dispatch(m3, k8)
            if k % hbe == 0:
                for m in hbs:
                    dispatch(m, k8)
            control(got)
            commands(k)
            if k % se == 0:
                status(k)
        lp.tick = k0 + n

    def timed(self, k0: int, n: int, out: array) -> None:
        blob = self._need(k0, n)
        self._refresh()
        lp = self.loop
        send = lp.bus.send
        sync_enc = lp.sync.encode
        dispatch, control, commands, status = lp._dispatch, lp._control, lp._send_commands, lp._send_status
        se, pus = lp.status_every, self.period_us
        hbs, hbe = self.heartbeats, self.hb_every
        m0, m1, m2, m3 = self.msgs
        d0, d1, d2, d3 = self.datas
        pc = _pc
        i = 0
        for k in range(k0, k0 + n):
            o = 32 * k
            d0[:] = blob[o:o + 8]
            d1[:] = blob[o + 8:o + 16]
            d2[:] = blob[o + 16:o + 24]
            d3[:] = blob[o + 24:o + 32]
            t0 = pc()
            lp.k16 = k & 0xFFFF
            send(sync_enc(k & 0xFFFFFFFF, pus))
            k8 = k & 0xFF
            got = dispatch(m0, k8)
            got |= dispatch(m1, k8)
            got |= dispatch(m2, k8)
            got |= dispatch(m3, k8)
            if k % hbe == 0:
                for m in hbs:
                    dispatch(m, k8)
            control(got)
            commands(k)
            if k % se == 0:
                status(k)
            t1 = pc()
            out[i] = t1 - t0
            i += 1
        lp.tick = k0 + n

    def check(self) -> dict:
        lp = self.loop
        devs = (lp.drv_r, lp.drv_l, lp.imu, lp.host)
        return {"state": lp.safety.name, "fault": S.FAULT_NAMES[lp.safety.fault],
                "missed_feedback": lp.missed_feedback,
                "e2e_rejected": sum(d.rejected for d in devs),
                "out_of_range": sum(getattr(d, "out_of_range", 0) for d in devs),
                "saturated": lp.ctrl.saturated, "asin_clamps": lp.ctrl.asin_clamp_count, "steps": lp.ctrl.steps}


# --- the obvious way -------------------------------------------------------------------------------


class NumpyAuxNdob:
    """``firmware_py.observer.AuxNdob``'s math with numpy: M(theta), C(q, q'), G, B and Y = y M(0) as
    arrays built on every update, L w = Y M^-1 w via ``np.linalg.solve``."""

    def __init__(self, robot: RobotParams, bandwidth_radps: float, dt_s: float) -> None:
        p = robot
        self.r, self.d = p.r_wheel_m, p.d_track_m
        self.mBl = p.m_body_kg * p.l_com_m
        self.m11 = p.m_body_kg + 2.0 * p.m_wheel_kg + 2.0 * p.j_wheel_kgm2 / p.r_wheel_m ** 2
        self.m22 = p.m_body_kg * p.l_com_m ** 2 + p.i2_kgm2
        self.m33_0 = (p.i3_kgm2 + 2.0 * p.k_wheel_kgm2
                      + 0.5 * p.d_track_m ** 2 * (p.m_wheel_kg + p.j_wheel_kgm2 / p.r_wheel_m ** 2))
        self.dd = p.i3_kgm2 - p.i1_kgm2 - p.m_body_kg * p.l_com_m ** 2
        self.mBgl = p.m_body_kg * p.g_mps2 * p.l_com_m
        self.y = bandwidth_radps
        self.dt = dt_s
        self.reset()

    def reset(self) -> None:
        self.z = np.zeros(3)
        self.d1 = self.d2 = self.d3 = 0.0
        self.primed = False

    def update(self, theta, xd, thd, psid, tau_r, tau_l) -> None:
        s, c = math.sin(theta), math.cos(theta)
        mBl, dd = self.mBl, self.dd
        qd = np.array([xd, thd, psid])
        M0 = np.array([[self.m11, mBl, 0.0], [mBl, self.m22, 0.0], [0.0, 0.0, self.m33_0]])
        Y = self.y * M0
        p = Y @ qd
        if not self.primed:
            self.z = -p
            self.primed = True
        M = np.array([[self.m11, mBl * c, 0.0], [mBl * c, self.m22, 0.0], [0.0, 0.0, self.m33_0 - dd * s * s]])
        C = np.array([[0.0, -mBl * s * thd, -mBl * s * psid],
                      [0.0, 0.0, dd * s * c * psid],
                      [mBl * s * psid, -2.0 * dd * s * c * psid, 0.0]])
        G = np.array([0.0, -self.mBgl * s, 0.0])
        B = np.array([[1.0 / self.r, 1.0 / self.r], [-1.0, -1.0], [self.d / (2 * self.r), -self.d / (2 * self.r)]])
        tau = np.array([tau_r, tau_l])
        w = C @ qd + G - B @ tau - p - self.z
        self.z = self.z + self.dt * (Y @ np.linalg.solve(M, w))
        D = self.z + p
        self.d1, self.d2, self.d3 = float(D[0]), float(D[1]), float(D[2])


class NumpyModulatedCompensation(ModulatedCompensation):
    """-B~^-1 D^ with B~ built and inverted (``np.linalg.inv``) on every update."""

    def __init__(self, robot: RobotParams, *a) -> None:
        super().__init__(robot, *a)
        self.d_track = robot.d_track_m

    def update(self, d1, d2, d3) -> None:
        r, d = self.r, self.d_track
        Bt = np.array([[1.0 / r, 1.0 / r, 0.0], [-1.0, -1.0, 1.0], [d / (2 * r), -d / (2 * r), 0.0]])
        u = -(np.linalg.inv(Bt) @ np.array([d1, d2, d3]))
        self.tau_r, self.tau_l = float(u[0]), float(u[1])
        arg = float(u[2]) * self.inv_mbgl
        sm = self.sin_max
        if arg > sm:
            arg = sm
            self.clamp_count += 1
        elif arg < -sm:
            arg = -sm
            self.clamp_count += 1
        self.theta_ref_target = math.asin(arg)
        self.theta_ref = self.limiter.update(self.theta_ref_target)


class NumpyConventionalCompensation(ConventionalCompensation):
    """tau_c = -B+ D^ with B built and pseudo-inverted (``np.linalg.pinv``) on every update."""

    def __init__(self, robot: RobotParams) -> None:
        super().__init__(robot)
        self.r, self.d = robot.r_wheel_m, robot.d_track_m

    def update(self, d1, d2, d3) -> None:
        r, d = self.r, self.d
        B = np.array([[1.0 / r, 1.0 / r], [-1.0, -1.0], [d / (2 * r), -d / (2 * r)]])
        u = -(np.linalg.pinv(B) @ np.array([d1, d2, d3]))
        self.tau_r, self.tau_l = float(u[0]), float(u[1])


class CantoolsCodec:
    """A stand-in for a compiled :class:`hal.codec.MessageCodec` that does every call the obvious
    way: ``decode`` is cantools ``decode_message`` into a dict (then the values in signal order, as
    the callers index them), ``encode`` is ``encode_message`` from a dict into a new
    ``can.Message``."""

    def __init__(self, db: Any, name: str) -> None:
        m = db.get_message_by_name(name)
        self.db = db
        self.name = name
        self.frame_id = m.frame_id
        self.signal_names = tuple(s.name for s in m.signals)
        self.is_extended_id = bool(m.is_extended_frame)

    def encode(self, *values):
        data = self.db.encode_message(self.frame_id, dict(zip(self.signal_names, values)))
        return can.Message(arbitration_id=self.frame_id, is_extended_id=self.is_extended_id, data=data)

    def encode_into(self, buf, *values) -> None:
        buf[:8] = self.db.encode_message(self.frame_id, dict(zip(self.signal_names, values)))

    def decode(self, data):
        d = self.db.decode_message(self.frame_id, data, decode_choices=False)
        return [d[n] for n in self.signal_names]

    def __repr__(self) -> str:
        return f"<CantoolsCodec {self.name}>"


class _NaiveMotorDriver(MotorDriver):
    """MotorDriver whose command is a new cantools-encoded message (same fields, same E2E)."""

    __slots__ = ()

    def command(self, torque_nm: float, tick: int, enabled: bool):
        msg = self.cmd.encode(0, 0, 1 if enabled else 0, torque_nm if enabled else 0.0, tick & 0xFFFF)
        self.protector.protect(msg.data)
        return msg


def _slot_names(obj: Any) -> list:
    names = []
    for cls in type(obj).__mro__:
        sl = cls.__dict__.get("__slots__", ())
        names += [sl] if isinstance(sl, str) else list(sl)
    if hasattr(obj, "__dict__"):
        names += list(vars(obj))
    return names


def _swap_codecs(obj: Any, db: Any) -> int:
    """Replace every compiled codec held by ``obj`` with a :class:`CantoolsCodec`; the count."""
    n = 0
    for name in _slot_names(obj):
        v = getattr(obj, name, None)
        if isinstance(v, MessageCodec):
            setattr(obj, name, CantoolsCodec(db, v.name))
            n += 1
    return n


class NaiveTick(FastTick):
    """The same tick done the obvious way, same code paths and math: ``FirmwareLoop``'s methods
    and devices, with every compiled codec swapped for cantools (:class:`CantoolsCodec`: a dict
    and, when sending, a new ``can.Message`` per frame) and the controller's observer and
    compensation swapped for numpy versions building M, C, G, B and B~ as arrays every tick
    (``np.linalg.solve`` / ``inv`` / ``pinv``)."""

    def __init__(self, recording: Recording | None, mode: str = MODE, rate_hz: float = 500.0,
                 status_every: int = 5, bus: Any = None, db: Any = None) -> None:
        super().__init__(recording, mode, rate_hz, status_every, bus)
        from hal.dbc import load_database

        db = db or load_database()
        lp = self.loop
        swapped = _swap_codecs(lp, db)
        for dev in (lp.drv_r, lp.drv_l):
            dev.__class__ = _NaiveMotorDriver
        for dev in (lp.drv_r, lp.drv_l, lp.imu, lp.host):
            swapped += _swap_codecs(dev, db)
        self.swapped = swapped
        c = lp.ctrl
        p, robot = c.params, c.robot
        if isinstance(c.observer, AuxNdob):
            c.observer = NumpyAuxNdob(robot, p.observer_bandwidth_radps, p.dt_s)
        c.modulated = NumpyModulatedCompensation(robot, p.theta_ref_limit_rad, p.theta_ref_rate_limit_rps, p.dt_s)
        c.conventional = NumpyConventionalCompensation(robot)
        c.reset()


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


def verify_naive(recording: Recording, ticks: int = 3000) -> dict:
    """Both implementations replay the recording from tick 0 on recording buses: how many of the
    frames they send differ, and how far their torques are from the recorded closed loop's."""
    ticks = min(ticks, recording.n)
    fb, nb = RecordingBus(), RecordingBus()
    fast = FastTick(recording, bus=fb)
    naive = NaiveTick(recording, bus=nb)
    fast_err = replay_torque_error(fast, ticks)
    naive_err = replay_torque_error(naive, ticks)
    mism = sum(1 for x, y in zip(fb.sent, nb.sent) if x != y) + abs(len(fb.sent) - len(nb.sent))
    return {"ticks": ticks, "frames_fast": len(fb.sent), "frames_naive": len(nb.sent), "frames_differing": mism,
            "fast_vs_recorded_torque_nm": fast_err, "naive_vs_recorded_torque_nm": naive_err,
            "codecs_swapped": naive.swapped, "fast": fast.check(), "naive": naive.check()}


def bench_tick(recording: Recording, ticks: int = 100_000, naive_ticks: int = 20_000,
               overhead_ns: float | None = None, warmup: int = 2000, verify_ticks: int = 3000,
               rounds: int = 10) -> dict:
    """Full tick compute, fast and naive, replaying ``recording``; per-tick distributions in us
    (clock cost subtracted), their ratio, and the replay checks.

    The two are timed in ``rounds`` alternating blocks (fast ticks/rounds, then naive
    naive_ticks/rounds, again), each continuing the recording where it stopped, so that both see
    the same moments of a machine whose speed drifts; ``tick_speedup_rounds`` gives the ratio of
    the medians block by block (min, median, max)."""
    if overhead_ns is None:
        overhead_ns = timer_overhead_ns(min(ticks, 100_000))["median"]
    rounds = max(1, min(int(rounds), ticks, naive_ticks))
    fast = FastTick(recording)
    naive = NaiveTick(recording)
    runs = []
    for t, n in ((fast, ticks), (naive, naive_ticks)):
        t.run(0, warmup)
        runs.append((t, n, _samples(n), [n * r // rounds for r in range(rounds + 1)]))
    per_round = []
    for r in range(rounds):
        med = []
        for t, n, out, cut in runs:
            a, b = cut[r], cut[r + 1]
            view = memoryview(out)[a:b]
            t.timed(warmup + a, b - a, view)
            med.append(float(np.median(np.frombuffer(view, dtype=np.int64))))
        per_round.append(med[1] / med[0] if med[0] else float("nan"))

    def dist(t: FastTick, n: int, out) -> dict:
        a = np.frombuffer(out, dtype=np.int64)
        st = np.arange(warmup, warmup + n) % t.loop.status_every == 0
        d = _dist_us(out, overhead_ns)
        d["status_tick_median"] = _dist_us(a[st], overhead_ns)["median"]
        d["plain_tick_median"] = _dist_us(a[~st], overhead_ns)["median"]
        return d

    tick = dist(fast, ticks, runs[0][2])
    ntick = dist(naive, naive_ticks, runs[1][2])
    check = {"fast": fast.check(), "naive": naive.check(), "verify": verify_naive(recording, verify_ticks)}
    speed = (ntick["median"] / tick["median"]) if tick["median"] else None
    speed_mean = (ntick["mean"] / tick["mean"]) if tick["mean"] else None
    pr = np.asarray(per_round)
    return {"mode": recording.mode, "tick_us": tick, "naive_tick_us": ntick,
            "tick_speedup": None if speed is None else round(speed, 2),
            "tick_speedup_mean": None if speed_mean is None else round(speed_mean, 2),
            "tick_speedup_rounds": {"rounds": rounds, "min": round(float(pr.min()), 2),
                                    "median": round(float(np.median(pr)), 2), "max": round(float(pr.max()), 2)},
            "tick_check": check}


# --------------------------------------------------------------------------------------------------
# allocation


class _GcCounter:
    def __init__(self) -> None:
        self.counts = [0, 0, 0]

    def __call__(self, phase, info) -> None:
        if phase == "start":
            self.counts[info["generation"]] += 1


def _blocks_across(run: Callable[[], None]) -> tuple[int, list, int]:
    """(allocated-block growth across ``run()``, gc collections per generation during it, objects
    a full collection found unreachable right after it).

    ``sys.getallocatedblocks()`` counts the interpreter's free lists (tuples, floats, frames...) as
    allocated, so a free list whose high-water mark rises by one during the run would read as
    growth. A full collection empties them; one is done just before and just after the run (outside
    the counted window: the gc callback is attached only around ``run()``), so what remains is
    objects still alive. Cyclic garbage the run left behind would be freed by the second collection
    and is reported as the third value instead."""
    cnt = _GcCounter()
    gc.collect()
    b0 = sys.getallocatedblocks()
    b1 = sys.getallocatedblocks()
    before = sys.getallocatedblocks()
    gc.callbacks.append(cnt)
    try:
        run()
    finally:
        gc.callbacks.remove(cnt)
    unreachable = gc.collect()
    after = sys.getallocatedblocks()
    return after - before - (b1 - b0), cnt.counts, unreachable


#: the allocation run starts past this tick, so that the measured window sees no counter's first
#: values (an int counter that passes 256 leaves CPython's small-int cache: one heap block, once);
#: the first pass through the 16-bit Tick fields' range is measured and reported apart
ALLOC_START_TICK = 1 << 16


def alloc_ticks_needed(ticks: int, warmup: int = 5000, start_tick: int = ALLOC_START_TICK) -> int:
    """Recorded ticks :func:`bench_alloc` needs."""
    return start_tick + 2 * warmup + ticks


def bench_alloc(recording: Recording, ticks: int = 100_000, naive_ticks: int = 20_000, top: int = 5,
                warmup: int = 5000, start_tick: int = ALLOC_START_TICK) -> dict:
    """Heap blocks (``sys.getallocatedblocks``) and traced memory (tracemalloc) across ``ticks``
    full ticks with gc enabled, from tick ``start_tick + 2 * warmup`` on; gc collections
    counted with ``gc.callbacks``. ``first_pass``: the same across ticks ``warmup`` ..
    ``start_tick + warmup`` (start-up: every counter's first values). Needs
    :func:`alloc_ticks_needed` recorded ticks (and ``naive_ticks + 2 * warmup``)."""
    if not gc.isenabled():
        gc.enable()
    fast = FastTick(recording)
    fast.run(0, warmup)
    gc.collect()
    k_first = warmup
    first_growth, first_counts, _ = _blocks_across(lambda: fast.run(k_first, start_tick))
    k_warm = k_first + start_tick
    gc.collect()
    fast.run(k_warm, warmup)  # refill the interpreter's free lists that gc.collect() emptied
    k_meas = k_warm + warmup
    growth, counts, garbage = _blocks_across(lambda: fast.run(k_meas, ticks))
    state = fast.check()
    # tracemalloc, a fresh firmware: growth of everything traced, and of the project's own lines
    fast = FastTick(recording)
    fast.run(0, k_meas)
    tracemalloc.start(1)
    try:
        fast.run(k_meas, warmup)
        gc.collect()  # empty the free lists at both snapshots, as _blocks_across does
        s0 = tracemalloc.take_snapshot()
        fast.run(k_meas + warmup, ticks - warmup)
        gc.collect()
        s1 = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    ignore = [tracemalloc.Filter(False, tracemalloc.__file__),
              tracemalloc.Filter(False, "<frozen importlib._bootstrap>")]
    diff = s1.filter_traces(ignore).compare_to(s0.filter_traces(ignore), "lineno")
    total = sum(d.size_diff for d in diff)
    proj = [d for d in diff if any(p in d.traceback[0].filename for p in ("firmware_py", "hal"))]
    proj_growth = sum(d.size_diff for d in proj)
    tops = [{"where": f"{os.path.relpath(d.traceback[0].filename)}:{d.traceback[0].lineno}",
             "size_diff_b": d.size_diff, "count_diff": d.count_diff}
            for d in sorted(diff, key=lambda d: -d.size_diff)[:top] if d.size_diff > 0]
    # the obvious way, for contrast
    naive = NaiveTick(recording)
    nw = min(warmup, 2000)
    naive.run(0, nw)
    gc.collect()
    naive.run(nw, nw)
    ngrowth, ncounts, _ = _blocks_across(lambda: naive.run(2 * nw, naive_ticks))
    return {"ticks": ticks, "from_tick": k_meas, "heap_growth_blocks": int(growth),
            "gc_collections": int(sum(counts)), "gc_collections_by_generation": counts,
            "gc_unreachable_after": int(garbage),
            "first_pass": {"from_tick": k_first, "ticks": start_tick, "heap_growth_blocks": int(first_growth),
                           "gc_collections": int(sum(first_counts))},
            "tracemalloc_growth_b": int(total), "tracemalloc_growth_project_b": int(proj_growth),
            "tracemalloc_top": tops,
            "naive": {"ticks": naive_ticks, "heap_growth_blocks": int(ngrowth),
                      "gc_collections": int(sum(ncounts)), "gc_collections_by_generation": ncounts},
            "state": state["state"], "fault": state["fault"]}


# --------------------------------------------------------------------------------------------------
# plant


def _plant_loop(control_ticks: int, physics_rate_hz: float, jit: bool) -> dict:
    from sim_bus.scenarios import build

    from .inprocess import make_world

    sc = build(SCENARIO)
    params = ControllerParams(mode=MODE)
    ctrl = Controller(params)
    plant, sensors = make_world(sc, physics_rate_hz, jit=jit)
    dt = params.dt_s
    v = sc.commands[0].v_ref_mps
    sub = max(1, int(round(dt * physics_rate_hz)))
    pc = _pc
    spent = 0
    n = 0
    for _ in range(control_ticks):
        m = sensors.sample(plant)
        ctrl.step(m.imu_pitch_rad, m.imu_pitch_rate_rps, m.imu_yaw_rate_rps, m.enc_r_rad, m.enc_l_rad, v, 0.0)
        plant.command_torque(ctrl.torque_r_nm, ctrl.torque_l_nm)
        t0 = pc()
        plant.advance(dt)
        spent += pc() - t0
        n += 1
        if abs(plant.theta_rad) > params.tip_over_rad:
            break
    steps = n * sub
    return {"substeps": steps, "substep_hz": physics_rate_hz, "wall_s": round(spent / 1e9, 4),
            "plant_steps_per_s": round(steps / (spent / 1e9)) if spent else None,
            "advance_us_per_control_period": round(spent / n / 1000.0, 2) if n else None,
            "fell": abs(plant.theta_rad) > params.tip_over_rad}


def bench_plant(control_ticks: int = 11_000, physics_rate_hz: float = 2000.0) -> dict:
    """Plant.advance substeps per second inside the closed loop of ``ramp-climb`` (only the
    advance calls are timed), with the compiled kernel and, in the same run, with the same kernel
    as plain Python (``Plant(jit=False)``)."""
    from sim_bus import kernel

    out = _plant_loop(control_ticks, physics_rate_hz, jit=kernel.JIT)
    out["kernel"] = kernel.JIT_STATUS
    plain = _plant_loop(control_ticks, physics_rate_hz, jit=False)
    out["plain_python"] = plain
    if kernel.JIT and out["plant_steps_per_s"] and plain["plant_steps_per_s"]:
        out["jit_speedup"] = round(out["plant_steps_per_s"] / plain["plant_steps_per_s"], 1)
    else:
        out["jit_speedup"] = None
    return out


# --------------------------------------------------------------------------------------------------
# lockstep real-time factor per transport


def _scenario(duration_s: float | None):
    from sim_bus.scenarios import build

    sc = build(SCENARIO)
    return sc if duration_s is None else replace(sc, duration_s=float(duration_s))


def rtf_inprocess(sc, mode: str = MODE) -> dict:
    from . import inprocess

    t0 = time.perf_counter()
    rec = inprocess.run(sc, mode)
    wall = time.perf_counter() - t0
    sim_s = rec.n * ControllerParams().dt_s
    return {"rtf": round(sim_s / wall, 2), "sim_s": sim_s, "wall_s": round(wall, 3), "fell": bool(rec.fell)}


def rtf_virtual(sc, mode: str = MODE, cpu: int | None = None) -> dict:
    """python-can's virtual bus, the simulator in a thread of this process. ``cpu``: pin this
    thread, and so the simulator's thread it starts, to that CPU for the run (restored after)."""
    old_affinity = None
    if cpu is not None:
        old_affinity = os.sched_getaffinity(0)  # on Linux: this thread's; new threads inherit it
        os.sched_setaffinity(0, {cpu})
    try:
        r = _rtf_virtual(sc, mode)
    finally:
        if old_affinity is not None:
            os.sched_setaffinity(0, old_affinity)
    r["cpu"] = cpu
    return r


def _rtf_virtual(sc, mode: str) -> dict:
    from hal.bus import NodeBus
    from sim_bus.nodes import SimServer

    ch = f"twip-bench-{uuid.uuid4().hex}"
    sim_bus_ = NodeBus(can.Bus(interface="virtual", channel=ch))
    fw_bus = NodeBus(can.Bus(interface="virtual", channel=ch))
    server = SimServer(sc, sim_bus_, idle_timeout_s=2.0)
    th = threading.Thread(target=server.run, daemon=True, name="twip-bench-sim")
    th.start()
    try:
        params = ControllerParams(mode=mode)
        loop = FirmwareLoop(fw_bus, Controller(params), lockstep_timeout_s=2.0)
        if not loop.wait_devices(5.0):
            return {"error": "no heartbeats from the simulator thread"}
        ticks = int(round(sc.duration_s * params.rate_hz))
        st = loop.run(ticks)
        th.join(10)
    finally:
        server.request_stop("bench done")
        th.join(5)
        sim_bus_.shutdown()
        fw_bus.shutdown()
    return {"rtf": st["rtf"], "sim_s": st["ticks"] * loop.period, "wall_s": st["wall_s"], "state": st["state"],
            "missed_feedback": st["missed_feedback"]}


#: busy-poll budget of the ``_poll`` lockstep cases (twip-fw and twip-sim ``--lockstep-poll-us``)
POLL_US = 1000


def rtf_bus(sc, bus: str, mode: str = MODE, out_dir: str | None = None, record: bool = False,
            poll_us: float = 0.0, cpus: tuple[int, int] | None = None, qos_us: int | None = None) -> dict:
    """twip-sim and twip-fw as processes on ``bus``. ``record``: with the bus logger of ``twip run``
    as a third process; ``poll_us``: both busy-poll that long before blocking; ``cpus``: (the
    simulator's CPU, the firmware's CPU), each pinned with ``--cpu``; ``qos_us``: twip-fw holds
    ``--cpu-dma-latency-us qos_us``. ``rtf`` is None unless both processes ended cleanly."""
    from .cmd_run import RunError, run_over_bus, speed_args

    sim_extra, fw_extra = speed_args(poll_us, None if cpus is None else f"{cpus[0]},{cpus[1]}", qos_us)
    with tempfile.TemporaryDirectory(prefix="twip-bench-") as tmp:
        try:
            _, info = run_over_bus(sc, mode, bus=bus, out_dir=out_dir or tmp, record=record,
                                   fw_args=fw_extra, sim_args=sim_extra)
        except RunError as e:
            return {"error": str(e)}
    st = info.get("status") or {}
    errors = info.get("errors") or []
    rt = st.get("rt") or {}
    # rtf as for the virtual bus: simulated time over the firmware loop's own wall time (its
    # status), from the first Sync to the last tick; rtf_process adds the programs' start-up
    # (interpreter, imports, DBC, waiting for the heartbeats), a fixed cost of about half a second
    out = {"rtf": None if errors else st.get("rtf"), "sim_s": info.get("sim_s"), "wall_s": st.get("wall_s"),
           "rtf_process": None if errors else info.get("rtf"), "process_wall_s": info.get("fw_wall_s"),
           "state": st.get("state"), "missed_feedback": st.get("missed_feedback"),
           "recorder": bool(record), "lockstep_poll_us": poll_us, "cpus": list(cpus) if cpus else None,
           "cpu_dma_latency_us": rt.get("cpu_dma_latency_us") if qos_us is not None else None,
           "kernel_filter": st.get("kernel_filter"), "errors": errors}
    if errors:
        out["error"] = "; ".join(errors)
    if record:
        out["frames"] = info.get("frames")
    return out


def split_cpus() -> tuple[int, int] | None:
    """Two different CPUs this process may use (the simulator's, the firmware's), or None."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None
    return (cpus[0], cpus[1]) if len(cpus) >= 2 else None


#: lockstep over a bus, each case: (transport, keyword arguments of rtf_bus, what it is)
BUS_CASES = {
    "udp_multicast": ("udp", {}, "twip-sim + twip-fw processes, defaults (blocking waits)"),
    "udp_multicast_one_cpu": ("udp", {"cpus": "same"}, "blocking, both pinned to one CPU (no root needed)"),
    "udp_multicast_qos": ("udp", {"qos_us": 0}, "blocking, twip-fw --cpu-dma-latency-us 0 (idle CPUs poll)"),
    "udp_multicast_poll": ("udp", {"poll_us": POLL_US, "cpus": "split", "qos_us": 0},
                           f"both --lockstep-poll-us {POLL_US}, pinned to two CPUs (--cpu), "
                           "--cpu-dma-latency-us 0"),
    "udp_multicast_recorded": ("udp", {"record": True}, "defaults, with twip run's bus logger (3 processes)"),
    "socketcan": ("socketcan", {}, "vcan0, defaults (blocking waits)"),
    "socketcan_poll": ("socketcan", {"poll_us": POLL_US, "cpus": "split", "qos_us": 0},
                       "vcan0, as udp_multicast_poll"),
}
#: the in-process cases: direct calls; python-can's virtual bus with the simulator in a thread, on
#: whatever CPUs the scheduler picks and with the process pinned to one CPU
INPROCESS_CASES = {
    "inprocess": "direct calls, one process",
    "virtual": "python-can virtual bus, sim in a thread",
    "virtual_one_cpu": "the same, pinned to one CPU (the GIL runs one thread at a time: a second CPU "
                       "only adds a cross-CPU wake-up to every handoff)",
}
LOCKSTEP_CASES = (*INPROCESS_CASES, *BUS_CASES)


#: runs per lockstep case; the best is reported (as timeit does: a shared machine's noise only
#: ever slows a run down), every run's rtf in ``rtf_runs``. ``virtual`` (slow, no claim) runs once
LOCKSTEP_REPEATS = {"inprocess": 5, "virtual": 1, "virtual_one_cpu": 1}
BUS_REPEATS = 3


def _best_of(n: int, run: Callable[[], dict]) -> dict:
    """``run()`` ``n`` times; the result with the highest rtf, with ``rtf_runs`` (every rtf)."""
    results = [run() for _ in range(max(1, n))]
    ok = [r for r in results if r.get("rtf") is not None]
    best = dict(max(ok, key=lambda r: r["rtf"]) if ok else results[-1])
    best["rtf_runs"] = [r.get("rtf") for r in results]
    return best


def bench_lockstep(duration_s: float | None = None, transports: Sequence[str] = LOCKSTEP_CASES,
                   mode: str = MODE, progress: Callable[[str], None] | None = None,
                   repeats: int | None = None, bus_repeats: int = BUS_REPEATS) -> dict:
    """Lockstep real-time factor of ``ramp-climb`` (``duration_s``: its first seconds; None: all).

    ``inprocess``: direct calls, one process. ``virtual``: python-can's virtual bus, simulator in a
    thread; ``virtual_one_cpu`` the same pinned to one CPU. The bus cases (:data:`BUS_CASES`) run twip-sim and twip-fw as processes: with their
    defaults, with the PM QoS request, with every lockstep speed option, with the bus logger; the
    socketcan ones on vcan0 where it exists. Each case runs :data:`LOCKSTEP_REPEATS` times, a bus
    case ``bus_repeats`` times (``repeats``: that many for every case), and reports its best run."""
    from hal.bus import vcan_available

    sc = _scenario(duration_s)
    out: dict[str, Any] = {"scenario": sc.name, "duration_s": sc.duration_s, "mode": mode}
    for t in transports:
        if progress:
            progress(f"lockstep {t}")
        n = repeats if repeats is not None else LOCKSTEP_REPEATS.get(t, bus_repeats)
        try:
            if t == "inprocess":
                out[t] = _best_of(n, lambda: rtf_inprocess(sc, mode))
            elif t == "virtual":
                out[t] = _best_of(n, lambda: rtf_virtual(sc, mode))
            elif t == "virtual_one_cpu":
                c = split_cpus()
                out[t] = _best_of(n, lambda: rtf_virtual(sc, mode, cpu=c[1] if c else None))
            elif t in BUS_CASES:
                bus, kw, _ = BUS_CASES[t]
                if bus == "socketcan":
                    ok, why = vcan_available("vcan0")
                    if not ok:
                        out[t] = {"skipped": why}
                        continue
                kw = dict(kw)
                if kw.get("cpus") == "split":
                    kw["cpus"] = split_cpus()
                elif kw.get("cpus") == "same":
                    c = split_cpus()
                    kw["cpus"] = (c[1], c[1]) if c else None
                out[t] = _best_of(n, lambda: rtf_bus(sc, bus, mode, **kw))
            else:
                raise ValueError(f"unknown transport {t!r}")
        except Exception as e:  # noqa: BLE001 - one failed transport must not lose the others
            out[t] = {"error": f"{type(e).__name__}: {e}"}
    return out


# --------------------------------------------------------------------------------------------------
# real time


def sleep_baseline(duration_s: float, sleep_s: float = 0.001) -> dict:
    """``time.sleep(sleep_s)`` wake-up lateness (us) over ``duration_s``: what the OS gives a
    process here, without any bus or loop."""
    cap = int(duration_s / sleep_s) + 10
    out = _samples(cap)
    pc = _pc
    want = int(sleep_s * 1e9)
    end = pc() + int(duration_s * 1e9)
    n = 0
    sleep = time.sleep
    while n < cap:
        t0 = pc()
        if t0 >= end:
            break
        sleep(sleep_s)
        out[n] = pc() - t0 - want
        n += 1
    a = np.frombuffer(out, dtype=np.int64)[:n]
    d = _dist_us(a)
    d.update({"sleep_us": sleep_s * 1e6, "duration_s": duration_s,
              "over_1ms": int((a > 1_000_000).sum()), "over_10ms": int((a > 10_000_000).sum())})
    return d


def _sync_periods(log_path: str) -> dict:
    """Sync-to-Sync intervals (us) as the bus logger received them."""
    ts = []
    try:
        for m in can.LogReader(log_path):
            if m.arbitration_id == 0x010 and not m.is_extended_id:
                ts.append(m.timestamp)
    except Exception as e:  # noqa: BLE001
        return {"error": str(e)}
    if len(ts) < 2:
        return {"n": 0}
    d = np.diff(np.asarray(ts)) * 1e6
    p50, p99, p999 = np.percentile(d, [50, 99, 99.9])
    return {"n": int(d.size), "min": round(float(d.min()), 1), "p50": round(float(p50), 1),
            "p99": round(float(p99), 1), "p999": round(float(p999), 1), "max": round(float(d.max()), 1)}


def _fault_onset(log_path: str) -> dict:
    """From the firmware's FwStatus frames in the log: the first status tick in FAULT, its fault
    code and the missed-feedback count then (what led to it, before the robot fell)."""
    codecs = CodecSet.from_dbc()
    st = codecs["FwStatus"]
    names = st.signal_names
    i_state, i_fault, i_tick, i_missed = (names.index(f"FwStatus_{n}") for n in ("State", "Fault", "Tick", "MissedFb"))
    last = None
    try:
        for m in can.LogReader(log_path):
            if m.arbitration_id != st.frame_id or m.is_extended_id or len(m.data) != 8:
                continue
            v = st.decode(m.data)
            if v[i_state] == S.FAULT:
                code = int(v[i_fault])
                return {"fault_at_tick": int(v[i_tick]), "fault": S.FAULT_NAMES[code] if code < len(S.FAULT_NAMES)
                        else code, "missed_feedback_before": int(v[i_missed])}
            last = v
    except Exception as e:  # noqa: BLE001
        return {"error": str(e)}
    return {"fault_at_tick": None, "missed_feedback_before": None if last is None else int(last[i_missed])}


def bench_realtime(rate_hz: float, duration_s: float, fw_args: Sequence[str] = (), mode: str = MODE,
                   max_missed: int = 25) -> dict:
    """One wall-clock run over udp_multicast across processes at ``rate_hz`` for ``duration_s``."""
    from .cmd_run import RunError, run_over_bus

    sc = _scenario(duration_s)
    # 1 kHz does not fit a 1 Mbit/s CAN bus (twip busload); over udp_multicast it is measured anyway
    budget = ("--bus-limit", "0") if rate_hz > 500.0 else ()
    args = ("--max-missed", str(max_missed), *budget, *fw_args)
    res: dict[str, Any] = {"rate_hz": rate_hz, "duration_s": duration_s, "fw_args": list(args)}
    with tempfile.TemporaryDirectory(prefix="twip-bench-rt-") as tmp:
        try:
            _, info = run_over_bus(sc, mode, bus="udp", realtime=True, rate_hz=rate_hz, out_dir=tmp,
                                   fw_args=args)
        except RunError as e:
            info = e.info
            res["error"] = str(e)
        st = info.get("status") or {}
        log = (info.get("log") or {}).get("candump")
        res["sync_period_us"] = _sync_periods(log) if log and os.path.exists(log) else {"n": 0}
        res["fault_onset"] = _fault_onset(log) if log and os.path.exists(log) else {}
    res.update({
        "ticks": st.get("ticks"), "state": st.get("state"), "fault": st.get("fault"),
        "lateness_us": st.get("lateness_us"), "period_jitter_us": st.get("period_jitter_us"),
        "compute_us": st.get("compute_us"), "feedback_us": st.get("feedback_us"),
        "overruns": st.get("overruns"), "skipped_ticks": st.get("skipped_ticks"),
        "missed_feedback": st.get("missed_feedback"), "rtf": info.get("rtf") if st else None,
        "rt_applied": st.get("rt"), "errors": info.get("errors") or [], "missing": info.get("missing"),
    })
    if not st:
        tail = (info.get("stderr_tail") or {}).get("fw")
        if tail:
            res["fw_stderr"] = tail
    return res


# --------------------------------------------------------------------------------------------------
# everything


def run_all(quick: bool = False, rt_options: str | Sequence[str] = "", sections: Sequence[str] = SECTIONS,
            progress: Callable[[str], None] | None = None, realtime_s: float | None = None,
            rates: Sequence[float] = (500.0, 1000.0)) -> dict:
    """Every section in ``sections``; ``quick``: smaller counts and shorter runs."""
    bad = [s for s in sections if s not in SECTIONS]
    if bad:
        raise ValueError(f"sections: unknown {', '.join(bad)}; choose from {', '.join(SECTIONS)}")
    say = progress or (lambda msg: None)
    extra = shlex.split(rt_options) if isinstance(rt_options, str) else list(rt_options)
    n_step = 20_000 if quick else 100_000
    n_tick = 20_000 if quick else 100_000
    n_naive = 4_000 if quick else 20_000
    t_start = time.perf_counter()
    res: dict[str, Any] = {"quick": bool(quick), "machine": machine()}
    ov = timer_overhead_ns(100_000 if not quick else 20_000)
    res["timer_overhead_ns"] = ov
    rec = None
    if "step" in sections or "tick" in sections or "alloc" in sections:
        n_rec = max(n_tick, n_step) + 10_000
        if "alloc" in sections:
            n_rec = max(n_rec, alloc_ticks_needed(n_tick))
        say(f"recording {n_rec} ticks of closed-loop feedback")
        rec = record_feedback(n_rec)
        res["recording"] = {"ticks": rec.n, "scenario": rec.scenario, "mode": rec.mode, "rate_hz": rec.rate_hz,
                            "wall_s": rec.wall_s}
    if "step" in sections:
        say(f"controller step: {n_step} steps per mode")
        res["step_us"] = bench_step(n_step, overhead_ns=ov["median"], recording=rec)
    if "tick" in sections:
        say(f"full tick: {n_tick} ticks, naive {n_naive}")
        r = bench_tick(rec, n_tick, n_naive, overhead_ns=ov["median"])
        res.update(r)
    if "alloc" in sections:
        say(f"allocation across {n_tick} ticks")
        a = bench_alloc(rec, n_tick, n_naive)
        res["alloc"] = a
        res["heap_growth_blocks"] = a["heap_growth_blocks"]
        res["gc_collections"] = a["gc_collections"]
    if "plant" in sections:
        say("plant steps")
        p = bench_plant(2_000 if quick else 11_000)
        res["plant"] = p
        res["plant_steps_per_s"] = p["plant_steps_per_s"]
    if "lockstep" in sections:
        res["lockstep_rtf"] = bench_lockstep(4.0 if quick else None, progress=say, bus_repeats=1 if quick else BUS_REPEATS)
    if "realtime" in sections:
        dur = float(realtime_s if realtime_s is not None else (3.0 if quick else 20.0))
        say(f"baseline: time.sleep(0.001) for {dur:g} s")
        rt: dict[str, Any] = {"duration_s": dur, "transport": "udp_multicast",
                              "baseline_sleep_1ms_us": sleep_baseline(dur), "rt_options": extra, "cases": []}
        for rate in rates:
            for opts in ([(), extra] if extra else [()]):
                say(f"realtime {rate:g} Hz for {dur:g} s" + (f" with {' '.join(opts)}" if opts else ""))
                case = bench_realtime(rate, dur, opts)
                case["options"] = " ".join(opts)
                rt["cases"].append(case)
        res["realtime"] = rt
    res["wall_s"] = round(time.perf_counter() - t_start, 1)
    try:
        res["loadavg_end"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        res["loadavg_end"] = None
    return res


# --------------------------------------------------------------------------------------------------
# report


def _f(v, fmt: str = "g") -> str:
    if v is None:
        return "-"
    return format(v, fmt) if isinstance(v, (int, float)) else str(v)


def format_report(r: dict) -> str:
    m = r.get("machine", {})
    L = [f"machine: {m.get('cpu_model')}, {m.get('nproc')} CPUs ({m.get('cpus_allowed')} allowed), "
         f"Python {m.get('python')} ({m.get('implementation')}), {m.get('kernel')}"
         + (" [--quick]" if r.get("quick") else "")]
    ov = r.get("timer_overhead_ns")
    if ov:
        L.append(f"perf_counter_ns cost: median {ov['median']:.0f} ns (subtracted from every timed sample)")
    if "step_us" in r:
        L += ["", "controller step (us)        median     p99   p99.9     max    mean  batched mean"]
        for mode, d in r["step_us"].items():
            L.append(f"  {mode:<24} {_f(d['median'], '7.2f')} {_f(d['p99'], '7.2f')} {_f(d['p999'], '7.2f')} "
                     f"{_f(d['max'], '7.1f')} {_f(d['mean'], '7.2f')}  {_f(d['batched_mean'], '7.2f')}   (n={d['n']})")
    if "tick_us" in r:
        L += ["", f"full tick compute, bus calls excluded, {r.get('mode')} (us)"
                  "   median     p99   p99.9     max    mean  status tick  plain tick"]
        for label, key in (("fast (FirmwareLoop, compiled codecs)", "tick_us"),
                           ("naive (cantools + numpy)", "naive_tick_us")):
            d = r[key]
            L.append(f"  {label:<38}{_f(d['median'], '8.2f')} {_f(d['p99'], '7.2f')} {_f(d['p999'], '7.2f')} "
                     f"{_f(d['max'], '7.1f')} {_f(d['mean'], '7.2f')}  {_f(d['status_tick_median'], '11.2f')} "
                     f"{_f(d['plain_tick_median'], '11.2f')}   (n={d['n']})")
        tc = r["tick_check"]
        v, fc = tc.get("verify", {}), tc.get("fast", {})
        tr = r.get("tick_speedup_rounds") or {}
        rounds = (f"; block by block over {tr['rounds']} alternating blocks: {_f(tr['min'])}x to {_f(tr['max'])}x, "
                  f"median {_f(tr['median'])}x") if tr else ""
        L.append(f"  tick_speedup (naive/fast medians) {_f(r['tick_speedup'])}x (means {_f(r['tick_speedup_mean'])}x{rounds})")
        L.append(f"  replay of {_f((r.get('recording') or {}).get('ticks'))} recorded closed-loop ticks: state "
                 f"{fc.get('state')}, missed feedback {fc.get('missed_feedback')}, e2e rejected "
                 f"{fc.get('e2e_rejected')}; torque vs recorded: fast {_f(v.get('fast_vs_recorded_torque_nm'))}, "
                 f"naive {_f(v.get('naive_vs_recorded_torque_nm'))} N m; frames sent differing fast/naive: "
                 f"{v.get('frames_differing')} of {v.get('frames_fast')}")
    if "alloc" in r:
        a = r["alloc"]
        fp = a.get("first_pass") or {}
        L += ["", f"allocation across {a['ticks']} full ticks (from tick {a.get('from_tick')}), gc enabled: heap growth "
                  f"{a['heap_growth_blocks']} blocks, gc collections {a['gc_collections']} "
                  f"{a['gc_collections_by_generation']}, tracemalloc growth {a['tracemalloc_growth_b']} B "
                  f"(project lines {a['tracemalloc_growth_project_b']} B)",
              f"  first pass, ticks {fp.get('from_tick')}..{(fp.get('from_tick') or 0) + (fp.get('ticks') or 0)}: "
              f"heap growth {fp.get('heap_growth_blocks')} blocks (once: a counter passing 256 becomes a heap int), "
              f"gc collections {fp.get('gc_collections')}",
              f"  naive, {a['naive']['ticks']} ticks: heap growth {a['naive']['heap_growth_blocks']} blocks, "
              f"gc collections {a['naive']['gc_collections']} {a['naive']['gc_collections_by_generation']}"]
    if "plant" in r:
        p = r["plant"]
        pp = p.get("plain_python", {})
        L += ["", f"plant ({p.get('kernel')}): {_f(p['plant_steps_per_s'], ',')} RK4 substeps/s at {p['substep_hz']:g} Hz "
                  f"({_f(p['advance_us_per_control_period'])} us per 2 ms control period; "
                  f"real-time factor of physics alone {_f(round(p['plant_steps_per_s'] / p['substep_hz'], 1) if p['plant_steps_per_s'] else None)})",
              f"  the same kernel as plain Python: {_f(pp.get('plant_steps_per_s'), ',')} substeps/s "
              f"({_f(pp.get('advance_us_per_control_period'))} us per period); compiled is {_f(p.get('jit_speedup'))} times faster"]
    if "lockstep_rtf" in r:
        ls = r["lockstep_rtf"]
        L += ["", f"lockstep real-time factor, {ls['scenario']} {ls['duration_s']:g} s, {ls['mode']}"]
        notes = {**INPROCESS_CASES, **{t: c[2] for t, c in BUS_CASES.items()}}
        for t in LOCKSTEP_CASES:
            d = ls.get(t)
            if d is None:
                continue
            if "rtf" in d and d.get("rtf") is not None:
                bad = "" if d.get("state") in (None, "BALANCING") else f"  state {d.get('state')}!"
                if d.get("cpu_dma_latency_us") is False:
                    bad += "  (PM QoS request not permitted here)"
                if d.get("lockstep_poll_us") and d.get("cpus") is None and t.endswith("_poll"):
                    bad += "  (one CPU only: not pinned)"
                proc = f", {d['rtf_process']} with start-up" if d.get("rtf_process") else ""
                runs = d.get("rtf_runs") or []
                of = f"; best of {len(runs)}: {', '.join(_f(x) for x in runs)}" if len(runs) > 1 else ""
                L.append(f"  {t:<23} rtf {d['rtf']:>7}   ({_f(d.get('sim_s'))} s simulated in "
                         f"{_f(d.get('wall_s'))} s{proc}; {notes.get(t, '')}{of}){bad}")
            else:
                L.append(f"  {t:<23} {d.get('skipped') and 'skipped: ' + d['skipped'] or 'error: ' + str(d.get('error') or d)}")
    if "realtime" in r:
        rt = r["realtime"]
        b = rt["baseline_sleep_1ms_us"]
        L += ["", f"real time over {rt['transport']}, {rt['duration_s']:g} s per case (us: p50/p99/p99.9/max)",
              f"  baseline time.sleep(0.001) lateness   {_f(b['median'], '.0f')}/{_f(b['p99'], '.0f')}/"
              f"{_f(b['p999'], '.0f')}/{_f(b['max'], '.0f')}   (> 1 ms: {b['over_1ms']}, > 10 ms: {b['over_10ms']}"
              f" of {b['n']})"]
        for c in rt["cases"]:
            lat = c.get("lateness_us") or {}
            jit = c.get("period_jitter_us") or {}
            sp = c.get("sync_period_us") or {}
            opt = f" [{c['options']}]" if c.get("options") else ""
            fo = c.get("fault_onset") or {}
            onset = (f" (FAULT '{fo.get('fault')}' from tick {fo['fault_at_tick']}, after {fo.get('missed_feedback_before')}"
                     f" missed)" if fo.get("fault_at_tick") is not None else "")
            L.append(f"  {c['rate_hz']:g} Hz{opt}: state {c.get('state')}{onset}, ticks {c.get('ticks')}, overruns "
                     f"{c.get('overruns')}, skipped {c.get('skipped_ticks')}, missed feedback {c.get('missed_feedback')}")
            L.append(f"    lateness {_f(lat.get('p50'))}/{_f(lat.get('p99'))}/{_f(lat.get('p999'))}/{_f(lat.get('max'))}"
                     f"   period jitter {_f(jit.get('p50'))}/{_f(jit.get('p99'))}/{_f(jit.get('p999'))}/{_f(jit.get('max'))}"
                     f"   Sync period at the logger {_f(sp.get('p50'))}/{_f(sp.get('p99'))}/{_f(sp.get('p999'))}/"
                     f"{_f(sp.get('max'))}")
            if c.get("rt_applied"):
                L.append(f"    rt options applied: {c['rt_applied']}")
            for e in (c.get("errors") or [])[:2]:
                L.append(f"    error: {e}")
            if c.get("error") and not c.get("errors"):
                L.append(f"    error: {c['error']}")
    L.append("")
    L.append(f"bench wall time {r.get('wall_s')} s; load average at start {m.get('loadavg')}, at end "
             f"{r.get('loadavg_end')} (other processes share these CPUs)")
    return "\n".join(L)
