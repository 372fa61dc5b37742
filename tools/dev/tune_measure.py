"""Live tuning's measurements (docs/tune.md "Rules in the firmware"): a developer script, prints figures.

    python -m tools.dev.tune_measure storm [--ticks 100000]   # the request storm, in process, real time
    python -m tools.dev.tune_measure poles                    # the per-change bound on the linear model
    python -m tools.dev.tune_measure bus [--out DIR]          # a set of kp_vel while climbing, over udp

``storm``: whole firmware ticks (FirmwareLoop.step with frames given, as the benchmark's in-process
path) on the wall clock at 500 Hz, a request served between ticks as FirmwareLoop.run does (only
with more than half a period left), twice: without requests, then with a set of kp_vel_nms_per_m
every 100 ms and, for 1 s in the middle, a flood of 50 requests per tick. Prints the heap blocks
left behind, overruns, lateness p50/p99/max, the answers and the drops. Nothing is asserted: the
machine's load decides the timing figures.

``bus``: ramp-climb with the proposed controller, twip-fw and twip-sim as processes in lockstep on
udp_multicast (tools.busrun.run_over_bus, the bus logged), and a third node (a thread here) that
follows the Syncs and sends ParamReq: a GET at 5 s (the new-requester handshake, repeated once if
refused) and a SET of kp_vel_nms_per_m to +20 % where the run without it has its largest velocity
error on the ramp (the climb's worst moment for a bump: the proportional term is largest there).
Four runs: without the set, and with it under each --param-transfer (bumpless, plain, reset). From the bus log: the
answer's latency in ticks (Syncs between the request and its ParamAns), the largest tick-to-tick
change of the torque sum in the 10 ticks from the change, against the largest over the second
before it, and the difference to the run without the set; the climb's velocity RMSE before and
after the set's tick (the same split for every run).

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


class Injector:
    """A host node on the run's bus: sends ``plan`` ((tick, op, param id, value), ...) when the
    Sync of that tick is seen, and notes every ParamAns."""

    def __init__(self, cfg, plan) -> None:
        import threading

        from hal.bus import open_bus
        from hal.codec import CodecSet
        from hal.paramreq import ParamAnsRx, ParamReqTx

        codecs = CodecSet.from_dbc()
        self.bus = open_bus(cfg)
        self.tx = ParamReqTx(codecs)
        self.rx = ParamAnsRx(codecs)
        self.sync = codecs["Sync"]
        self.plan = sorted(plan)
        self.answers: list = []
        self.sent: list = []
        self.stop = False
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self) -> None:
        from hal.protocol_enums import ParamResult

        sync_id, ans_id = self.sync.frame_id, self.rx.frame_id
        i = 0
        retry = None
        while not self.stop:
            msg = self.bus.recv(0.05)
            if msg is None:
                continue
            if msg.arbitration_id == ans_id:
                a = self.rx.check(msg.data)
                self.answers.append(a)
                if a.result == ParamResult.E2E_REJECTED and retry is not None:
                    self.bus.send(self.tx.encode(*retry))  # the handshake: once more
                    retry = None
                continue
            if msg.arbitration_id != sync_id:
                continue
            k = self.sync.decode(msg.data)[0]
            while i < len(self.plan) and k >= self.plan[i][0]:
                tick, op, pid, value = self.plan[i]
                self.bus.send(self.tx.encode(op, pid, value))
                self.sent.append((k, op, pid, value))
                retry = (op, pid, value) if op == 0 else None
                i += 1

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop = True
        self.thread.join(2.0)
        self.bus.shutdown()


def _log_events(path) -> tuple[list, list, list]:
    """(Sync ticks in log order with their line index, ParamReq line indices, ParamAns line indices)."""
    syncs, reqs, answers = [], [], []
    with open(path) as f:
        for n, line in enumerate(f):
            parts = line.split()
            if len(parts) < 3 or "#" not in parts[2]:
                continue
            fid, data = parts[2].split("#", 1)
            i = int(fid, 16)
            if i == 0x010:
                syncs.append((n, int.from_bytes(bytes.fromhex(data)[:4], "little")))
            elif i == 0x320:
                reqs.append(n)
            elif i == 0x321:
                answers.append(n)
    return syncs, reqs, answers


def _tick_at(syncs, line: int) -> int:
    import bisect

    j = bisect.bisect_right([s[0] for s in syncs], line) - 1
    return syncs[j][1] if j >= 0 else -1


def bus_runs(out_root: str) -> list[dict]:
    import numpy as np

    from firmware_py.params import ControllerParams
    from hal.dbc import default_database
    from hal.param_table import by_name
    from sim_bus.scenarios import build
    from tools.busrun import resolve_bus, run_over_bus
    from tools.metrics import climbing_window

    sc = build("ramp-climb")
    rate = ControllerParams().rate_hz
    kp = by_name("kp_vel_nms_per_m")
    k_get, k_set = int(5.0 * rate), -1
    req_id = default_database().get_message_by_name("ParamReq").frame_id
    rows = []
    runs: dict = {}
    for name, transfer in (("no set", None), ("bumpless", "bumpless"), ("plain", "plain"), ("reset", "reset")):
        cfg = resolve_bus("udp")
        plan = [(k_get, 0, kp.id, 0.0)]
        if transfer is not None:
            plan.append((k_set, 1, kp.id, 1.2 * kp.default))
        else:
            k_set = -1
        with Injector(cfg, plan) as inj:
            rec, info = run_over_bus(
                sc,
                "ndob-pitchref",
                bus=cfg,
                out_dir=f"{out_root}/{name.replace(' ', '-')}",
                fw_args=["--param-transfer", transfer or "bumpless"],
                foreign_ids=(req_id,),
            )
        syncs, reqs, answers = _log_events(info["log"]["candump"])
        lat = [_tick_at(syncs, a) - _tick_at(syncs, r) for r, a in zip(reqs, answers)]
        tsum = rec["tau_r_nm"] + rec["tau_l_nm"]
        runs[name] = tsum
        t = rec["t_s"]
        # the tick the new gain first acts on: the answer's tick + 1 (served after that tick's step)
        w = climbing_window(rec, sc)
        err = rec["v_mps"] - rec["v_cmd_mps"]
        i0, i1 = w if w else (0, rec.n)
        if transfer is None:  # where the others will set: the largest velocity error on the ramp
            k_set = int(round(t[i0 + int(np.argmax(np.abs(err[i0:i1])))] * rate))
        k_change = (_tick_at(syncs, answers[-1]) + 1) if transfer is not None else k_set
        i = int(np.searchsorted(t, k_change / rate - 1e-9))
        i_split = int(np.searchsorted(t, k_set / rate - 1e-9))
        d = np.abs(np.diff(tsum))

        def rmse(a, b, err=err):
            return float(np.sqrt(np.mean(err[a:b] ** 2))) if b > a else float("nan")

        rows.append(
            {
                "run": name,
                "answers": [a.describe() for a in inj.answers],
                "latency_ticks": lat,
                "k_set": k_set,
                "k_change": k_change,
                "v_err_at_change_mps": round(float(err[i]), 4),
                "max_dT_change_nm": round(float(d[i - 1 : i + 10].max()), 4),
                "max_dT_second_before_nm": round(float(d[i - 1 - int(rate) : i - 1].max()), 4),
                "p99_dT_second_before_nm": round(float(np.percentile(d[i - 1 - int(rate) : i - 1], 99)), 4),
                "rmse_before_mps": round(rmse(i0, i_split), 5),
                "rmse_after_mps": round(rmse(i_split, i1), 5),
                "rmse_2s_after_mps": round(rmse(i_split, min(i1, i_split + int(2 * rate))), 5),
                "fw_params": (info.get("status") or {}).get("params", {}).get("results"),
            }
        )
        base = runs.get("no set")
        if base is not None and transfer is not None:
            n = min(len(base), len(tsum))
            diff = tsum[:n] - base[:n]
            rows[-1]["step_vs_no_set_nm"] = round(float(diff[i]) if i < n else float("nan"), 4)
            rows[-1]["max_abs_diff_before_change_nm"] = round(float(np.abs(diff[: i - 1]).max()), 4)
            # the first ticks on the new gain, against the run without it: the step and its spread
            rows[-1]["diff_ticks_0_to_4_nm"] = [round(float(x), 3) for x in diff[i : i + 5]]
        print(rows[-1], flush=True)
    return rows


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
    b = sub.add_parser("bus", help="a set of kp_vel while climbing, twip-fw and twip-sim over udp_multicast")
    b.add_argument("--out", default="runs/tune-measure", help="the runs' directory (default runs/tune-measure)")
    args = ap.parse_args(argv)
    if args.what == "bus":
        bus_runs(args.out)
        return 0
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
