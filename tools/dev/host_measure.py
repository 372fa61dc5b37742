"""Measurements of twip host against the simulator (docs/host.md), read from the bus log.

``python -m tools.dev.host_measure deadman RUN_DIR``: a run of ``twip run ... --plan FILE --host
external`` whose plan releases the dead-man: distance and time to stop, pitch, states.
``python -m tools.dev.host_measure estop-keyboard OUT_DIR [--presses 20]``: twip-sim, twip-fw (real
time) and twip host --input keyboard in a tmux session, E-stops typed with ``tmux send-keys``;
latency from each key to the first zero-torque MotorCmd, in ticks.
``python -m tools.dev.host_measure kill OUT_DIR``: SIGKILL of twip host while it drives a plan at
1.5 m/s, then a second twip host started while the firmware runs (no torque change until it
enables).
``python -m tools.dev.host_measure drive OUT_DIR --minutes 10``: a real-time plan drive; the
firmware's E2E counters of the host's frames and the DriveCmd cycle's jitter from the recorder's
timestamps.

A developer's tool (timing and behaviour figures for the docs), not a test: nothing asserts on
wall-clock speed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from hal.bus import unique_udp_channel
from hal.codec import CodecSet
from hal.dbc import default_database

C = CodecSet(default_database())
ID = {m.name: C[m.name].frame_id for m in default_database().messages}
_LINE = re.compile(r"\((\d+\.\d+)\) \S+ ([0-9A-F]+)#([0-9A-F]*)")
PERIOD_S = 0.002  # the control tick at 500 Hz
ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def frames(log: Path):
    """(t, id, data) of a candump -L log."""
    with open(log) as f:
        for line in f:
            m = _LINE.match(line)
            if m:
                yield float(m.group(1)), int(m.group(2), 16), bytes.fromhex(m.group(3))


def decode(name: str, data: bytes) -> tuple:
    return tuple(C[name].decode(data))


# --------------------------------------------------------------------------------------------------
# dead-man release


def deadman(run_dir: Path) -> dict:
    """From the first DriveCmd whose VelRef falls after its peak: truth distance and time to stop
    (|v| < 0.02 m/s for good), the largest |pitch| after it, the firmware states seen. Times are
    the firmware's ticks (Sync_Tick x 2 ms: lockstep or real time alike)."""
    peak = 0.0
    release_t = None
    x_rel = v_rel = None
    stop_t = stop_x = None
    max_pitch = 0.0
    states = set()
    x = v = None
    t = 0.0
    for _tw, i, d in frames(run_dir / "bus.log"):
        if i == ID["Sync"]:
            t = decode("Sync", d)[0] * PERIOD_S  # sim time (a lockstep run is not real time)
        elif i == ID["TruthPose"]:
            x, pitch = decode("TruthPose", d)[:2]
            if release_t is not None:
                max_pitch = max(max_pitch, abs(pitch))
        elif i == ID["TruthVel"]:
            v = decode("TruthVel", d)[0]
            if release_t is not None and stop_t is None and abs(v) < 0.02:
                stop_t, stop_x = t, x
            elif stop_t is not None and abs(v) >= 0.02:
                stop_t = None
        elif i == ID["FwStatus"]:
            states.add(decode("FwStatus", d)[0])
        elif i == ID["DriveCmd"]:
            vr = decode("DriveCmd", d)[5]
            if release_t is None:
                if vr > peak:
                    peak = vr
                elif vr < peak - 1e-6 and peak > 0.5:
                    release_t, x_rel, v_rel = t, x, v
    if release_t is None:
        return {"error": "no dead-man release in the log"}
    from hal.protocol import FwState

    return {
        "speed_at_release_mps": round(v_rel, 3),
        "host_ref_peak_mps": peak,
        "time_to_stop_s": None if stop_t is None else round(stop_t - release_t, 3),
        "distance_to_stop_m": None if stop_x is None else round(stop_x - x_rel, 3),
        "max_pitch_after_release_deg": round(math.degrees(max_pitch), 2),
        "states": sorted(FwState(s).name for s in states),
        "fell_or_fault": int(FwState.FAULT) in states,
    }


# --------------------------------------------------------------------------------------------------
# processes


class Rig:
    """twip-sim (real time, --host external), a recorder and twip-fw on a fresh udp group."""

    def __init__(self, out: Path, ticks: int, realtime: bool = True) -> None:
        from tools.buslog import BusLogger

        self.out = out
        out.mkdir(parents=True, exist_ok=True)
        self.cfg = unique_udp_channel()
        self.port = dict(self.cfg.extra)["port"]
        self.bus_args = ["--interface", "udp_multicast", "--channel", str(self.cfg.channel), "--port", str(self.port)]
        self.robot = out / "robot.toml"
        self.robot.write_text('[host]\nenable = "edge"\n')
        self.logger = BusLogger(self.cfg, out)
        self.procs: dict[str, subprocess.Popen] = {}
        self.ticks = ticks
        self.realtime = realtime

    def start(self) -> None:
        self.logger.start()
        rt = ["--realtime"] if self.realtime else []
        sim = [PY, "-m", "sim_bus.main", "flat-accel", "--host", "external", *rt, *self.bus_args]
        sim += ["--idle-timeout", "5", "--config", str(self.robot)]
        self.procs["sim"] = self._popen("sim", sim)
        self._wait_ready()
        fw = [PY, "-m", "firmware_py.main", "--controller", "ndob-pitchref", "--ticks", str(self.ticks)]
        fw += [*rt, *self.bus_args, "--config", str(self.robot), "--json"]
        if self.realtime:
            fw += ["--max-missed", "100"]
        self.procs["fw"] = self._popen("fw", fw)

    def _popen(self, name: str, argv: list) -> subprocess.Popen:
        return subprocess.Popen(
            argv,
            cwd=ROOT,
            stdout=open(self.out / f"{name}.stdout.log", "w"),  # noqa: SIM115
            stderr=open(self.out / f"{name}.stderr.log", "w"),  # noqa: SIM115
        )

    def _wait_ready(self, timeout: float = 300.0) -> None:
        end = time.monotonic() + timeout
        f = self.out / "sim.stdout.log"
        while time.monotonic() < end:
            if f.exists() and '{"ready"' in f.read_text():
                return
            time.sleep(0.1)
        raise RuntimeError("twip-sim not ready")

    def host_argv(self, *args: str) -> list:
        return [PY, "-m", "tools.cli", "host", "--config", str(self.robot), *self.bus_args, *args]

    def stop(self) -> None:
        fw = self.procs.get("fw")
        if fw is not None:
            try:
                fw.wait(timeout=self.ticks * PERIOD_S + 60)
            except subprocess.TimeoutExpired:
                fw.terminate()
        for p in self.procs.values():
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.terminate()
        time.sleep(0.3)
        self.logger.stop()


def _torque_zero_after(log: Path, times: list) -> list:
    """For each time: the first MotorCmd_R and _L both zero after it (s), and its tick."""
    out = []
    it = iter(sorted(times))
    cur = next(it, None)
    zr = zl = None
    for t, i, d in frames(log):
        if cur is None:
            break
        if t < cur:
            continue
        if i == ID["MotorCmd_R"]:
            zr = zr if zr is not None else (t if decode("MotorCmd_R", d)[3] == 0.0 else None)
        elif i == ID["MotorCmd_L"]:
            zl = zl if zl is not None else (t if decode("MotorCmd_L", d)[3] == 0.0 else None)
        if zr is not None and zl is not None:
            out.append((cur, max(zr, zl)))
            cur = next(it, None)
            zr = zl = None
    return out


def _motorcmd_fields() -> tuple:
    return tuple(C["MotorCmd_R"].signal_names)


# --------------------------------------------------------------------------------------------------
# E-stop latency, keyboard through tmux


def estop_keyboard(out: Path, presses: int) -> dict:
    if shutil.which("tmux") is None:
        return {"error": "tmux is not installed"}
    rig = Rig(out, ticks=int((presses * 3.0 + 20) / PERIOD_S))
    rig.start()
    session = f"twiphost{os.getpid()}"
    events = out / "host.events.jsonl"
    cmd = " ".join(rig.host_argv("--input", "keyboard", "--event-log", str(events))) + f" 2>{out}/host.stderr.log"
    subprocess.run(["tmux", "new-session", "-d", "-s", session, "-x", "150", "-y", "20", cmd], check=True)

    def keys(*k: str) -> None:
        subprocess.run(["tmux", "send-keys", "-t", session, *k], check=True)

    sent: list[float] = []
    try:
        time.sleep(6.0)  # the firmware's devices wait, READY
        keys("E")
        time.sleep(0.05)
        keys("y")
        time.sleep(2.0)
        for _ in range(presses):
            t = time.time()
            keys("Space")
            sent.append(t)
            time.sleep(0.06)  # released at once: the robot has fallen little (zero torque ~0.1 s)
            keys("R")
            keys("y")
            time.sleep(0.05)
            keys("E")
            keys("y")
            time.sleep(2.5)
        view = subprocess.run(["tmux", "capture-pane", "-p", "-t", session], capture_output=True, text=True).stdout
        (out / "view.txt").write_text(view)
    finally:
        subprocess.run(["tmux", "send-keys", "-t", session, "C-c"])
        time.sleep(1.0)
        subprocess.run(["tmux", "kill-session", "-t", session], capture_output=True)
        fw = rig.procs["fw"]
        fw.send_signal(signal.SIGTERM)
        rig.stop()
    host_keys = [
        json.loads(x)["t"]
        for x in events.read_text().splitlines()
        if '"key"' in x and json.loads(x).get("action") == "estop"
    ]
    pairs = _torque_zero_after(out / "bus.log", sent)
    pairs_host = _torque_zero_after(out / "bus.log", host_keys)
    lat = sorted((z - t) / PERIOD_S for t, z in pairs)
    lat_h = sorted((z - t) / PERIOD_S for t, z in pairs_host)
    return {
        "presses": presses,
        "measured": len(lat),
        "from_send_keys_ticks": {"median": _med(lat), "max": max(lat) if lat else None},
        "from_host_key_event_ticks": {"median": _med(lat_h), "max": max(lat_h) if lat_h else None},
        "host_key_events": len(host_keys),
    }


def _med(xs: list):
    if not xs:
        return None
    xs = sorted(xs)
    n = len(xs)
    return round(xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2]), 2)


# --------------------------------------------------------------------------------------------------
# E-stop latency, Foxglove through a WebSocket client


def estop_foxglove(out: Path, presses: int) -> dict:
    import asyncio

    from tools.host.wsclient import FoxgloveClient

    rig = Rig(out, ticks=int((presses * 3.0 + 20) / PERIOD_S))
    rig.start()
    host = subprocess.Popen(
        rig.host_argv(
            "--input", "foxglove", "--foxglove-port", "0", "--no-view", "--event-log", str(out / "host.events.jsonl")
        ),
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=open(out / "host.stderr.log", "w"),  # noqa: SIM115
        text=True,
    )
    url = json.loads(host.stdout.readline())["ready"]["ws"]
    sent: list[float] = []

    async def session():
        async with FoxgloveClient(url) as c:
            await asyncio.sleep(6.0)  # the firmware's devices wait, READY
            await c.call("/host/enable")
            await c.call("/host/confirm")
            await asyncio.sleep(2.0)
            for _ in range(presses):
                sent.append(time.time())
                await c.call("/host/estop")
                await asyncio.sleep(0.06)
                await c.call("/host/release")
                await c.call("/host/confirm")
                await asyncio.sleep(0.05)
                await c.call("/host/enable")
                await c.call("/host/confirm")
                await asyncio.sleep(2.5)

    try:
        asyncio.run(session())
    finally:
        host.send_signal(signal.SIGTERM)
        host.wait(timeout=10)
        rig.procs["fw"].send_signal(signal.SIGTERM)
        rig.stop()
    pairs = _torque_zero_after(out / "bus.log", sent)
    lat = sorted((z - t) / PERIOD_S for t, z in pairs)
    return {
        "presses": presses,
        "measured": len(lat),
        "from_service_call_ticks": {"median": _med(lat), "max": max(lat) if lat else None},
    }


# --------------------------------------------------------------------------------------------------
# SIGKILL of the host, restart


def _plan(path: Path, speed: float, duration: float) -> Path:
    path.write_text(f"[plan]\nduration_s = {duration}\n[[step]]\nt_s = 0.0\nspeed_mps = {speed}\n")
    return path


def kill_restart(out: Path) -> dict:
    rig = Rig(out, ticks=int(30.0 / PERIOD_S))
    rig.start()
    plan = _plan(out / "drive.toml", 1.5, 600.0)
    h1 = subprocess.Popen(
        rig.host_argv("--input", "plan", str(plan), "--no-view", "--event-log", str(out / "host1.events.jsonl")),
        cwd=ROOT,
        stderr=open(out / "host1.stderr.log", "w"),  # noqa: SIM115
    )
    time.sleep(12.0)  # up to speed (1.5 m/s at 0.75 m/s^2 takes 2 s) and driving
    t_kill = time.time()
    h1.send_signal(signal.SIGKILL)
    h1.wait()
    time.sleep(6.0)
    # a second host, the keyboard in a real terminal: it hears the firmware BALANCING and stays
    # silent until the operator enables (E, y)
    session = f"twiphost{os.getpid()}"
    t_h2 = time.time()
    cmd = " ".join(rig.host_argv("--input", "keyboard")) + f" 2>{out}/host2.stderr.log"
    subprocess.run(["tmux", "new-session", "-d", "-s", session, "-x", "150", "-y", "20", cmd], check=True)
    time.sleep(4.0)
    t_enable = time.time()
    subprocess.run(["tmux", "send-keys", "-t", session, "E"], check=True)
    time.sleep(0.05)
    subprocess.run(["tmux", "send-keys", "-t", session, "y"], check=True)
    time.sleep(3.0)
    subprocess.run(["tmux", "send-keys", "-t", session, "C-c"])
    time.sleep(1.0)
    subprocess.run(["tmux", "kill-session", "-t", session], capture_output=True)
    rig.procs["fw"].send_signal(signal.SIGTERM)
    rig.stop()
    return {
        "kill": kill_report(out / "bus.log", t_kill),
        "restart": restart_report(out / "bus.log", t_h2, t_enable),
    }


def kill_report(log: Path, t_kill: float) -> dict:
    """After the kill: the last DriveCmd, when the firmware's reference and the truth speed reach
    zero, the states, the largest pitch."""
    last_drive = None
    ref_zero = v_stop = None
    v_kill = None
    states = set()
    max_pitch = 0.0
    v = None
    for t, i, d in frames(log):
        if i == ID["DriveCmd"] and t <= t_kill + 0.5:
            last_drive = t
        if i == ID["TruthVel"]:
            v = decode("TruthVel", d)[0]
            if t >= t_kill and v_kill is None:
                v_kill = v
            if t >= t_kill and v_stop is None and abs(v) < 0.02:
                v_stop = t
        if t < t_kill:
            continue
        if i == ID["TelemRef"] and ref_zero is None and decode("TelemRef", d)[1] == 0.0:
            ref_zero = t
        elif i == ID["FwStatus"]:
            states.add(decode("FwStatus", d)[0])
        elif i == ID["TruthPose"]:
            max_pitch = max(max_pitch, abs(decode("TruthPose", d)[1]))
    from hal.protocol import FwState

    return {
        "speed_at_kill_mps": None if v_kill is None else round(v_kill, 3),
        "last_drivecmd_after_kill_s": None if last_drive is None else round(last_drive - t_kill, 3),
        "fw_reference_zero_after_kill_s": None if ref_zero is None else round(ref_zero - t_kill, 3),
        "stopped_after_kill_s": None if v_stop is None else round(v_stop - t_kill, 3),
        "max_pitch_deg": round(math.degrees(max_pitch), 2),
        "states": sorted(FwState(s).name for s in states),
    }


def restart_report(log: Path, t_start: float, t_enable: float) -> dict:
    """The second host, started at ``t_start``, enabled by the operator at ``t_enable``: the
    DriveCmds it sent before the enable (none: it adopts the balancing firmware silently), the
    first one after, the firmware's states, the torque commands' largest tick-to-tick step before
    the second host, while it waited and after the enable."""
    before_enable = 0
    first_after = None
    states = set()
    prev = None
    steps = {"before_start": [], "waiting": [], "after_enable": []}
    for t, i, d in frames(log):
        if t < t_start - 3.0:
            continue
        if i == ID["DriveCmd"] and t >= t_start:
            if t < t_enable:
                before_enable += 1
            elif first_after is None:
                c = decode("DriveCmd", d)
                first_after = {"after_enable_s": round(t - t_enable, 3), "Enable": c[3], "EStop": c[4]}
        elif i == ID["FwStatus"] and t >= t_start:
            states.add(decode("FwStatus", d)[0])
        elif i == ID["MotorCmd_R"]:
            tq = decode("MotorCmd_R", d)[3]
            if prev is not None:
                w = "before_start" if t < t_start else ("waiting" if t < t_enable else "after_enable")
                steps[w].append(abs(tq - prev))
            prev = tq
    from hal.protocol import FwState

    return {
        "drivecmds_before_enable": before_enable,
        "first_drivecmd_after_enable": first_after,
        "states_after_start": sorted(FwState(s).name for s in states),
        "largest_torque_step_nm": {k: round(max(v, default=0.0), 4) for k, v in steps.items()},
    }


# --------------------------------------------------------------------------------------------------
# a long real-time drive


def drive(out: Path, minutes: float) -> dict:
    dur = minutes * 60.0
    rig = Rig(out, ticks=int((dur + 15.0) / PERIOD_S))
    rig.start()
    plan = out / "drive.toml"
    steps = []
    t = 0.0
    i = 0
    while t < dur - 10:  # back and forth: 0.8 m/s for 8 s, stop 2 s, -0.8 m/s 8 s, turns
        sp = 0.8 if i % 2 == 0 else -0.8
        steps.append(f"[[step]]\nt_s = {t}\nspeed_mps = {sp}\nyaw_rate_rps = {0.3 if i % 3 == 0 else 0.0}\n")
        steps.append(f"[[step]]\nt_s = {t + 8.0}\nspeed_mps = 0.0\n")
        t += 10.0
        i += 1
    plan.write_text(f"[plan]\nduration_s = {dur}\n" + "".join(steps))
    h = subprocess.run(
        rig.host_argv("--input", "plan", str(plan), "--no-view", "--json"),
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    (out / "host.stdout.log").write_text(h.stdout)
    (out / "host.stderr.log").write_text(h.stderr)
    rig.stop()
    fw = {}
    for line in (out / "fw.stdout.log").read_text().splitlines():
        if line.startswith("{"):
            fw = json.loads(line)
    st = fw.get("status", fw)
    return {
        "host_rc": h.returncode,
        "e2e_host": (st.get("e2e") or {}).get("host"),
        # how the firmware ended: the drive lasted only if it is still BALANCING
        "fw_end": {k: st.get(k) for k in ("ticks", "state", "fault", "missed_feedback", "overruns", "host_timeouts")},
        **jitter(out / "bus.log"),
    }


def jitter(log: Path) -> dict:
    """The DriveCmd cycle from the recorder's timestamps: intervals' p50/p99/max and their
    deviation from the 20 ms cycle (ms)."""
    ts = [t for t, i, _d in frames(log) if i == ID["DriveCmd"]]
    iv = sorted((b - a) * 1e3 for a, b in zip(ts, ts[1:]))
    dev = sorted(abs(x - 20.0) for x in iv)

    def q(xs, p):
        return round(xs[min(len(xs) - 1, int(p * len(xs)))], 3) if xs else None

    return {
        "drivecmds": len(ts),
        "interval_ms": {"p50": q(iv, 0.5), "p99": q(iv, 0.99), "max": round(iv[-1], 3) if iv else None},
        "jitter_ms": {"p50": q(dev, 0.5), "p99": q(dev, 0.99), "max": round(dev[-1], 3) if dev else None},
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.dev.host_measure", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    s = sub.add_parser("deadman", help="dead-man release figures of a twip run directory")
    s.add_argument("run_dir", type=Path, help="the run directory (its bus.log)")
    s = sub.add_parser("estop-keyboard", help="E-stop latency through a real terminal (tmux send-keys)")
    s.add_argument("out", type=Path, help="output directory")
    s.add_argument("--presses", type=int, default=20, help="E-stop presses (default 20)")
    s = sub.add_parser("estop-foxglove", help="E-stop latency through a Foxglove WebSocket client")
    s.add_argument("out", type=Path, help="output directory")
    s.add_argument("--presses", type=int, default=20, help="E-stop presses (default 20)")
    s = sub.add_parser("kill", help="SIGKILL of twip host while driving, then a second host started")
    s.add_argument("out", type=Path, help="output directory")
    s = sub.add_parser("drive", help="a long real-time plan drive: E2E counters, DriveCmd jitter")
    s.add_argument("out", type=Path, help="output directory")
    s.add_argument("--minutes", type=float, default=10.0, help="length in minutes (default 10)")
    s = sub.add_parser("jitter", help="DriveCmd cycle jitter of a bus log")
    s.add_argument("log", type=Path, help="a candump -L log")
    a = p.parse_args(argv)
    if a.what == "deadman":
        r = deadman(a.run_dir)
    elif a.what == "estop-keyboard":
        r = estop_keyboard(a.out, a.presses)
    elif a.what == "estop-foxglove":
        r = estop_foxglove(a.out, a.presses)
    elif a.what == "kill":
        r = kill_restart(a.out)
    elif a.what == "drive":
        r = drive(a.out, a.minutes)
    else:
        r = jitter(a.log)
    print(json.dumps(r, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
