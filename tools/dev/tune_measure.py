"""Live tuning's measurements (docs/tune.md "Rules in the firmware"): a developer script, prints figures.

    python -m tools.dev.tune_measure storm [--ticks 100000]   # the request storm, in process, real time
    python -m tools.dev.tune_measure poles                    # the per-change bound on the linear model

``storm``: whole firmware ticks (FirmwareLoop.step with frames given, as the benchmark's in-process
path) on the wall clock at 500 Hz, a request served between ticks as FirmwareLoop.run does (only
with more than half a period left), twice: without requests, then with a set of kp_vel_nms_per_m
every 100 ms and, for 1 s in the middle, a flood of 50 requests per tick. Prints the heap blocks
left behind, overruns, lateness p50/p99/max, the answers and the drops. Nothing is asserted: the
machine's load decides the timing figures.

``poles``: for each gain of the longitudinal loop (firmware_py/design.py's model: u = -K x with
K = -[ki_vel, kp_vel, kp_pitch, kd_pitch]), the closed-loop poles of the nominal model, continuous
and sampled at 500 Hz, after a single change of +-STEP_FRACTION from the defaults: the largest real
part and the largest |z|.
"""

from __future__ import annotations

import argparse
import array
import gc
import math
import sys
import time

import can


def _loop():
    from firmware_py.controller import Controller
    from firmware_py.loop import FirmwareLoop
    from firmware_py.params import ControllerParams
    from hal.codec import CodecSet

    codecs = CodecSet.from_dbc()

    class CountingBus:
        def __init__(self) -> None:
            self.sent = 0
            self.answers = 0
            self.ans_id = codecs["ParamAns"].frame_id

        def send(self, msg, timeout=None):
            self.sent += 1
            if msg.arbitration_id == self.ans_id:
                self.answers += 1
            return True

        def recv(self, timeout=None):
            return None

    bus = CountingBus()
    loop = FirmwareLoop(bus, Controller(ControllerParams()), codecs)
    loop.safety.boot_done()
    loop.safety.devices_seen()
    loop.hb_seen.update({n: 1e18 for n in loop.hb_seen})
    return loop, bus, codecs


def storm(ticks: int, with_requests: bool) -> dict:
    from hal.e2e import E2EProtector
    from hal.param_table import by_name
    from hal.paramreq import ParamReqTx

    loop, bus, codecs = _loop()
    period = loop.period
    names = ("DriveCmd", "MotorFb_R", "MotorFb_L", "ImuMotion")
    prot = {n: E2EProtector(codecs[n]) for n in names}
    msgs = {n: can.Message(arbitration_id=codecs[n].frame_id, data=bytearray(8), is_extended_id=False) for n in names}
    frames = tuple(msgs[n] for n in names)

    def make(k: int) -> None:  # this tick's feedback, into the reused messages (nothing allocated)
        t = k * period
        c = codecs
        c["DriveCmd"].encode_into(msgs["DriveCmd"].data, 0, 0, 2, 1, 0, 0.3, 0.0, 0)
        pos = int(2000.0 * t)
        c["MotorFb_R"].encode_into(msgs["MotorFb_R"].data, 0, 0, 1, pos, 1.0, k & 0xFF)
        c["MotorFb_L"].encode_into(msgs["MotorFb_L"].data, 0, 0, 1, pos, 1.0, k & 0xFF)
        pitch = 0.01 * math.sin(t) + 1e-4 * (k % 3)
        c["ImuMotion"].encode_into(msgs["ImuMotion"].data, 0, 0, 0, pitch, 0.01 * math.cos(t), 0.0, k & 0xFF)
        for n in names:
            prot[n].protect(msgs[n].data)

    # the requests, made before the run: a set every 100 ms (kp_vel between its default and +10 %),
    # and 50 per tick for 1 s from the middle of the run
    every = int(round(0.1 / period))
    flood_from, flood_n = ticks // 2, int(round(1.0 / period))
    reqs: dict[int, tuple] = {}
    if with_requests:
        tx = ParamReqTx(codecs)
        kp = by_name("kp_vel_nms_per_m")

        def copy(m):
            return can.Message(arbitration_id=m.arbitration_id, data=bytearray(m.data), is_extended_id=False)

        for k in range(ticks):
            out = []
            if k % every == 0:
                out.append(copy(tx.set(kp.id, kp.default * (1.1 if (k // every) % 2 else 1.0))))
            if flood_from <= k < flood_from + flood_n:
                out.extend(copy(tx.get(kp.id)) for _ in range(50))
            if out:
                reqs[k] = tuple(out)
    empty: tuple = ()
    step, ps = loop.step, loop.params
    late_us = array.array("d", bytes(8 * ticks))  # no float object kept per tick
    overruns = 0
    served = 0
    gc.collect()
    warm = min(5000, ticks // 10)
    blocks0 = 0
    t0 = time.perf_counter()
    for k in range(ticks):
        if k == warm:
            gc.collect()
            blocks0 = sys.getallocatedblocks()
        make(k)
        extra = reqs.get(k, empty)
        sched = t0 + k * period
        now = time.perf_counter()
        if sched > now:
            if sched - now > 2e-4:
                time.sleep(sched - now - 2e-4)
            while time.perf_counter() < sched:
                pass
        start = time.perf_counter()
        late_us[k] = (start - sched) * 1e6
        step(k, frames=frames + extra if extra else frames)
        end = time.perf_counter()
        if end > sched + period:
            overruns += 1
        if ps.n_in != ps.n_out and sched + period - end > 0.5 * period:
            ps.serve(k)
            served += 1
    gc.collect()
    blocks1 = sys.getallocatedblocks()  # (the requests made before the run are still held)
    reqs.clear()
    lat = sorted(late_us[warm:])

    def pct(q: float) -> float:
        return lat[min(len(lat) - 1, int(q / 100.0 * len(lat)))]

    st = loop.status()
    return {
        "requests": with_requests,
        "ticks": ticks,
        "state": st["state"],
        "heap_blocks_growth": blocks1 - blocks0,
        "overruns": overruns,
        "lateness_p50_us": round(pct(50), 1),
        "lateness_p99_us": round(pct(99), 1),
        "lateness_max_us": round(lat[-1], 1),
        "served": served,
        "answers_sent": bus.answers,
        "params": {k: v for k, v in st["params"].items() if k != "last_changes"},
    }


def poles() -> list[dict]:
    import numpy as np

    from firmware_py.design import linearise, zoh
    from firmware_py.params import ControllerParams
    from firmware_py.tuning import STEP_FRACTION

    A, B = linearise()
    Ad, Bd = zoh(A, B, 500.0)
    p = ControllerParams()
    names = ("ki_vel_nm_per_m", "kp_vel_nms_per_m", "kp_pitch_nm_per_rad", "kd_pitch_nms_per_rad")
    base = [getattr(p, n) for n in names]
    out = []
    for i, n in enumerate([None, *names]):
        for f in (1.0,) if n is None else (1.0 - STEP_FRACTION, 1.0 + STEP_FRACTION):
            g = list(base)
            if n is not None:
                g[i - 1] *= f
            K = -np.array([g])
            cs = np.linalg.eigvals(A - B @ K)
            zs = np.linalg.eigvals(Ad - Bd @ K)
            out.append(
                {
                    "change": "defaults" if n is None else f"{n} x{f:g}",
                    "max_re_s": round(float(max(cs.real)), 3),
                    "max_abs_z": round(float(max(abs(zs))), 5),
                }
            )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.dev.tune_measure", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    s = sub.add_parser("storm", help="100,000 ticks with and without the request storm (real time, in process)")
    s.add_argument("--ticks", type=int, default=100_000, help="ticks per run (default 100000: 200 s at 500 Hz)")
    sub.add_parser("poles", help="closed-loop poles after a single change of each longitudinal gain")
    args = ap.parse_args(argv)
    if args.what == "poles":
        for row in poles():
            print(f"{row['change']:<28} max Re(s) {row['max_re_s']:>8.3f} rad/s   max |z| {row['max_abs_z']:.5f}")
        return 0
    if args.ticks < 1000:
        print("tune_measure: error: --ticks: at least 1000", file=sys.stderr)
        return 2
    for with_requests in (False, True):
        r = storm(args.ticks, with_requests)
        print(r, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
